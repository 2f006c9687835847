//! Checkpoint files: a safetensors file of path-named weights plus a JSON
//! sidecar beside it (`run.safetensors` + `run.json`).
//!
//! The learner writes `agent.*` (the policy), and to resume exactly also
//! `target_agent.*`, `mixer.*`, `target_mixer.*` and `adam.*`; the sidecar
//! holds what the tensors cannot: the network shapes, the stage, counters
//! and the whole training config. Anything that acts (an actor, the
//! evaluation harness) needs only `agent.*` and the sidecar's shapes.
//! Writes are atomic: a temporary file renamed over the old one.

use std::path::{Path, PathBuf};

use crate::ObsLayout;
use crate::nets::AgentNetConfig;
use serde::{Deserialize, Serialize};

/// Bumped when the sidecar's meaning changes.
pub const FORMAT: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sidecar {
    pub format: u32,
    /// Curriculum stage the weights were trained in (1 means the one-hot
    /// agent index was all zeros).
    pub stage: u8,
    /// Agents of the stage-2/3 team; the one-hot index width.
    pub agents: usize,
    pub fov: usize,
    pub model: AgentNetConfig,
    /// The learner's own state (counters, curriculum, the config as TOML).
    pub learner: serde_json::Value,
}

impl Sidecar {
    pub fn layout(&self) -> ObsLayout {
        ObsLayout { fov: self.fov, index_width: self.agents }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a cpl checkpoint sidecar: {message}")]
    Sidecar { path: PathBuf, message: String },
}

/// `x.safetensors` -> `x.json`.
pub fn sidecar_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

pub fn read_sidecar(weights: &Path) -> Result<Sidecar, CheckpointError> {
    let path = sidecar_path(weights);
    let text = std::fs::read_to_string(&path).map_err(|source| CheckpointError::Read { path: path.clone(), source })?;
    let sidecar: Sidecar = serde_json::from_str(&text)
        .map_err(|e| CheckpointError::Sidecar { path: path.clone(), message: e.to_string() })?;
    if sidecar.format != FORMAT {
        return Err(CheckpointError::Sidecar {
            path,
            message: format!("format {} is not the supported format {FORMAT}", sidecar.format),
        });
    }
    Ok(sidecar)
}

pub fn read_weights(weights: &Path) -> Result<Vec<u8>, CheckpointError> {
    std::fs::read(weights).map_err(|source| CheckpointError::Read { path: weights.to_path_buf(), source })
}

/// Writes `bytes` to `path` through a temporary file and a rename, so a
/// reader never sees half a file and a crash leaves the old one intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let err = |source| CheckpointError::Write { path: path.to_path_buf(), source };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(err)?;
    }
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or_default()
    ));
    std::fs::write(&tmp, bytes).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// Writes a checkpoint: the weights first, then the sidecar.
pub fn write_checkpoint(weights: &Path, safetensors: &[u8], sidecar: &Sidecar) -> Result<(), CheckpointError> {
    write_atomic(weights, safetensors)?;
    let json = serde_json::to_vec_pretty(sidecar).expect("sidecar serializes");
    write_atomic(&sidecar_path(weights), &json)
}
