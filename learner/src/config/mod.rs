//! The training configuration: one TOML file, one `serde` struct per
//! concern, every field documented and defaulted (the paper's value where
//! the paper gives one), unknown fields refused, and `validate` naming the
//! allowed values when it refuses one.
//!
//! # Layout
//!
//! - `schema`: the structs, their defaults and what is derived from them.
//! - `load`: reading a file and applying `--set section.key=value`.
//! - `validate`: the bounds, each refusal naming its field.
//! - `emit`: the documented TOML `default-config` prints.

use std::path::PathBuf;

mod emit;
mod load;
mod schema;
#[cfg(test)]
mod shipped;
mod validate;

pub use schema::{
    CurriculumConfig, EnvConfig, LearnConfig, ReplayConfig, RunConfig, TrainConfig, TransportChoice, TransportConfig,
};
pub use validate::{MAX_ACTORS, MAX_SIZE};

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid config: {0}")]
    Invalid(String),
    #[error("--set {arg}: {message}")]
    Set { arg: String, message: String },
}
