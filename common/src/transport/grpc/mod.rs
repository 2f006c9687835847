//! The gRPC transport (tonic): actors on any host reach the learner through
//! one port, which also serves the run's statistics, health and reflection.
//!
//! The wire format is `proto/cpl.proto` (package `cpl.v1`), the protocol's
//! documentation. The generated types stay in [`proto`] and [`convert`];
//! the learner uses [`serve`] (with its [`Ingest`](crate::transport::Ingest)
//! and [`StatsSource`](crate::transport::stats::StatsSource)) and the actor
//! [`GrpcActor`], which speak only the domain types.
//!
//! Delivery is at least once, deduplicated by the learner: the actor keeps
//! every episode in its [`Spool`](crate::transport::spool::Spool) until the
//! learner acknowledged it (after the replay log's fsync), and resends the
//! unacknowledged ones after a reconnect.
//!
//! Both ends run their own tokio runtime on a background thread and offer
//! blocking calls: call them from plain threads, not from inside a runtime.
//!
//! # Wiring
//!
//! ```ignore
//! // Learner:
//! let server = grpc::serve(GrpcServerConfig::new(addr), ingest, stats, shutdown.clone())?;
//! let mut publisher = server.publisher(); // a WeightsPublisher
//! // ... training; publisher.publish(weights) after each broadcast point ...
//! server.wait()?; // returns once `shutdown` triggered and the server stopped
//!
//! // Actor:
//! let mut link = GrpcActor::connect("http://learner:50051", join, GrpcClientOptions::default(), shutdown)?;
//! let spec = &link.reply().spec;
//! let weights = link.latest(None)?; // WeightsSource: waits for the first broadcast
//! link.send(episode)?;              // EpisodeSink: waits while the spool is full
//! link.playing(version);            // goes out with the next heartbeat
//! ```

mod client;
pub mod convert;
mod incoming;
mod learner_service;
pub mod proto;
mod server;
mod stats_service;

pub use client::{ClientError, GrpcActor, GrpcClientOptions, check_health, get_stats, get_stats_async, watch_stats};
pub use incoming::ConnectionLimits;
pub use learner_service::{REJECT_REASON, REJECTED_SEQ};
pub use server::{GrpcError, GrpcPublisher, GrpcServer, GrpcServerConfig, SERVICES, TlsFiles, serve};
