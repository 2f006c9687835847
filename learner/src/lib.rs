//! The cpl learner: replay, losses, the trainer and the curriculum.
//!
//! # Layout
//!
//! - [`cli`]: the `cpl-learner` command line.
//! - [`config`]: the training config (TOML), validated.
//! - [`replay`]: compact episodes, sampled as sequences and re-rendered.
//! - [`replay_file`]: the replay on disk beside a checkpoint.
//! - [`losses`]: Eq. 1/2 and Eq. 5 as tensor code.
//! - [`trainer`]: online and target networks, the mixer, Adam, one update.
//! - [`curriculum`]: the three stages and when to switch.
//! - [`ingest`]: the intake every transport feeds: the one gate every
//!   episode passes (checks, policy lag), dedup, the replay log, the
//!   bounded queue to the loop.
//! - [`replay_log`]: every accepted episode on disk before its ack.
//! - [`endpoints`]: the gRPC and iceoryx2 servers.
//! - [`sources`]: where the loop's episodes come from (threads, actor
//!   processes, remote actors, lock-step).
//! - [`run_dir`]: the run folder: paths, persisted state, the curve.
//! - [`stats`]: what the `Stats` service reports.
//! - [`final_eval`]: the short greedy evaluation `train` ends with.
//! - [`plot`]: learning curves as SVG (`cpl-learner plot`).
//! - [`progress`]: the progress bar at a terminal, and the log writer that keeps clear of it.
//! - `run`: the run in progress (intake, updates, weights), its opening and
//!   resume, its checkpoint.
//! - [`train`]: the loop: limiter, broadcasts, checkpoints, time limits,
//!   the banner.

pub mod cli;
pub mod config;
pub mod curriculum;
pub mod endpoints;
pub mod final_eval;
pub mod ingest;
pub mod losses;
pub mod plot;
pub mod progress;
pub mod replay;
pub mod replay_file;
pub mod replay_log;
mod run;
pub mod run_dir;
pub mod sources;
pub mod stats;
pub mod stats_cli;
pub mod train;
pub mod trainer;
