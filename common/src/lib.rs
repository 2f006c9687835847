//! What the cpl actor and learner must agree on.
//!
//! # Layout
//!
//! - [`rng`]: the portable seeded generator every random choice goes through.
//! - [`grid`]: cells, obstacles, actions, shortest-path distance tables.
//! - [`world`]: MAPF instances and seeded random worlds.
//! - [`movingai`]: the `.map` / `.scen` benchmark formats, read and written.
//! - [`env`]: the environment: movement and collision rules, Table I
//!   rewards, the team reward, episode ends.
//! - [`obs`]: the agent window, goal vector and one-hot index, and the global
//!   state, rendered into caller buffers for a batch of agents.
//! - [`metrics`]: CA, CO, SR, MS, CR, TM per episode and their means.
//! - [`nets`]: the agent network, the QMIX mixer, the fast convolution op,
//!   Adam and gradient clipping.
//! - [`episode`]: the compact episode record sent from actor to learner,
//!   its recorder, and its boundary check.
//! - [`blocking`]: which arrived agents stand in another's way (PRIMAL's
//!   blocking penalty, a training option).
//! - [`codec`]: the one binary encoding of an episode (replay file, replay
//!   log, transports).
//! - [`checkpoint`]: safetensors weights plus a JSON sidecar, written
//!   atomically.
//! - [`transport`]: what crosses between actor and learner, the role
//!   traits, and the transports (in-process; iceoryx2 and gRPC behind the
//!   `shm` and `grpc` features).

pub mod blocking;
pub mod checkpoint;
pub mod codec;
pub mod env;
pub mod episode;
pub mod grid;
pub mod metrics;
pub mod movingai;
pub mod nets;
pub mod obs;
pub mod report;
pub mod rng;
pub mod transport;
pub mod world;

pub use env::{Env, Outcome, Rewards, Step, VertexRule, DEFAULT_MAX_STEPS};
pub use grid::{Action, Cell, Grid};
pub use metrics::{EpisodeMetrics, MetricMeans};
pub use obs::{AgentIndex, ObsLayout, Observer};
pub use rng::Rng;
pub use world::{Instance, WorldSpec};
