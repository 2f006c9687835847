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

mod client;
pub mod convert;
mod learner_service;
pub mod proto;
mod server;
mod stats_service;

pub use client::{ClientError, GrpcActor, GrpcClientOptions, check_health, get_stats, get_stats_async, watch_stats};
pub use learner_service::{REJECT_REASON, REJECTED_SEQ};
pub use server::{GrpcError, GrpcPublisher, GrpcServer, GrpcServerConfig, SERVICES, TlsFiles, serve};
