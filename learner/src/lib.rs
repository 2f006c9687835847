//! The cpl learner: replay, losses, the trainer and the curriculum.
//!
//! # Layout
//!
//! - [`config`]: the training config (TOML), validated.
//! - [`replay`]: compact episodes, sampled as sequences and re-rendered.
//! - [`replay_file`]: the replay on disk beside a checkpoint.
//! - [`losses`]: Eq. 1/2 and Eq. 5 as tensor code.
//! - [`trainer`]: online and target networks, the mixer, Adam, one update.
//! - [`curriculum`]: the three stages and when to switch.
//! - [`transport`]: the learner's link and the in-process channel.
//! - [`train`]: the loop: actors, limiter, checkpoints, learning curve.

pub mod config;
pub mod curriculum;
pub mod losses;
pub mod replay;
pub mod replay_file;
pub mod train;
pub mod trainer;
pub mod transport;
