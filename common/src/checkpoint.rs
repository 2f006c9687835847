//! Checkpoint files: a safetensors file of path-named weights plus a JSON
//! sidecar beside it (`run.safetensors` + `run.json`).
//!
//! The learner writes `agent.*` (the policy), and to resume exactly also
//! `target_agent.*`, `mixer.*`, `target_mixer.*` and `adam.*`; the sidecar
//! holds what the tensors cannot: the network shapes, the stage, counters
//! and the whole training config. Anything that acts (an actor, the
//! evaluation harness) needs only `agent.*` and the sidecar's shapes.
//! Each file is written atomically (a temporary file renamed over the old
//! one) and the pair rolls forward: the new sidecar waits beside the old
//! one (`run.json.next`) while the weights are renamed into place, so a
//! writer killed between the two renames leaves weights that the pending
//! sidecar, not the old one, describes; [`read_checkpoint`] takes it.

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
    /// Whether the windows carry the heuristic channels (absent in
    /// checkpoints of the paper's windows).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub heuristic_channels: bool,
    /// Whether the vector input carries the heuristic at the agent's own
    /// cell (absent where it does not).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub heuristic_vector: bool,
    /// Whether the vector input says the agent's last move was stopped
    /// (absent where it does not).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub stopped_vector: bool,
    pub model: AgentNetConfig,
    /// The learner's own state (counters, curriculum, the config as TOML).
    pub learner: serde_json::Value,
    /// CRC-32 of the safetensors file, set by [`write_checkpoint`] and
    /// checked by [`read_checkpoint`] (absent in checkpoints written before
    /// it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_crc32: Option<u32>,
}

impl Sidecar {
    pub fn layout(&self) -> ObsLayout {
        ObsLayout {
            fov: self.fov,
            index_width: self.agents,
            heuristic_channels: self.heuristic_channels,
            heuristic_vector: self.heuristic_vector,
            stopped_vector: self.stopped_vector,
        }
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
    #[error(
        "{path}: the weights do not match the checksum recorded beside them (crc32 {actual:08x}, {sidecar} says \
         {recorded:08x}): the file is damaged, or is not the one that sidecar was written with"
    )]
    Checksum { path: PathBuf, sidecar: PathBuf, actual: u32, recorded: u32 },
    #[error(
        "{sidecar}: no weights_crc32, so nothing says {path} is the file it was written with; every checkpoint \
         this program writes records it (restore the field, or the sidecar the weights came with)"
    )]
    NoChecksum { path: PathBuf, sidecar: PathBuf },
    #[error("{path}: not a safetensors file: {message}")]
    Safetensors { path: PathBuf, message: String },
    #[error(
        "{path}: tensor '{tensor}' holds {bad} non-finite values (NaN or infinite) of {total}: the run that wrote \
         it diverged, or the file is damaged"
    )]
    NonFinite { path: PathBuf, tensor: String, bad: usize, total: usize },
}

/// `x.safetensors` -> `x.json`.
pub fn sidecar_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// `x.safetensors` -> `x.json.next`: the sidecar of a write in progress.
pub fn pending_sidecar_path(weights: &Path) -> PathBuf {
    weights.with_extension("json.next")
}

/// The sidecar beside `weights`, unchecked against them; [`read_checkpoint`]
/// pairs the two.
pub fn read_sidecar(weights: &Path) -> Result<Sidecar, CheckpointError> {
    read_sidecar_at(sidecar_path(weights))
}

fn read_sidecar_at(path: PathBuf) -> Result<Sidecar, CheckpointError> {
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

/// A checkpoint's sidecar and weights, checked: the weights file first (so
/// a missing one is named, not its sidecar), the checksum the sidecar
/// recorded, a well-formed safetensors file, and every float finite.
pub fn read_checkpoint(weights: &Path) -> Result<(Sidecar, Vec<u8>), CheckpointError> {
    let bytes = read_weights(weights)?;
    let actual = crc32fast::hash(&bytes);
    let sidecar = match read_sidecar_at(pending_sidecar_path(weights)) {
        // A write stopped between its two renames: the weights are new and
        // the sidecar that goes with them is still the pending one.
        Ok(pending) if pending.weights_crc32 == Some(actual) => pending,
        _ => {
            let sidecar = read_sidecar(weights)?;
            let (path, sidecar_file) = (weights.to_path_buf(), sidecar_path(weights));
            match sidecar.weights_crc32 {
                None => return Err(CheckpointError::NoChecksum { path, sidecar: sidecar_file }),
                Some(recorded) if recorded != actual => {
                    return Err(CheckpointError::Checksum { path, sidecar: sidecar_file, actual, recorded });
                }
                Some(_) => {}
            }
            sidecar
        }
    };
    check_finite(weights, &bytes)?;
    Ok((sidecar, bytes))
}

/// Every `f32`/`f64` tensor in `bytes` (safetensors) is finite.
pub fn check_finite(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let file = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| CheckpointError::Safetensors { path: path.to_path_buf(), message: e.to_string() })?;
    let mut names = file.names();
    names.sort();
    for name in names {
        let view = file.tensor(name).expect("a listed tensor");
        let data = view.data();
        let (bad, total) = match view.dtype() {
            safetensors::Dtype::F32 => {
                let values = data.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")));
                (values.filter(|v| !v.is_finite()).count(), data.len() / 4)
            }
            safetensors::Dtype::F64 => {
                let values = data.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")));
                (values.filter(|v| !v.is_finite()).count(), data.len() / 8)
            }
            _ => (0, 0),
        };
        if bad > 0 {
            return Err(CheckpointError::NonFinite { path: path.to_path_buf(), tensor: name.to_string(), bad, total });
        }
    }
    Ok(())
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

/// Writes a checkpoint so that, wherever the writer is stopped, what is on
/// disk reads back as the old checkpoint or the new one: the new sidecar
/// (with the new weights' checksum) goes in pending first, then the weights
/// are renamed into place, then the pending sidecar over the old.
pub fn write_checkpoint(weights: &Path, safetensors: &[u8], sidecar: &Sidecar) -> Result<(), CheckpointError> {
    let sidecar = Sidecar { weights_crc32: Some(crc32fast::hash(safetensors)), ..sidecar.clone() };
    let json = serde_json::to_vec_pretty(&sidecar).expect("sidecar serializes");
    let pending = pending_sidecar_path(weights);
    write_atomic(&pending, &json)?;
    write_atomic(weights, safetensors)?;
    let target = sidecar_path(weights);
    std::fs::rename(&pending, &target).map_err(|source| CheckpointError::Write { path: target, source })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint of one f32 tensor holding `values`, in a folder of its own.
    fn checkpoint(name: &str, values: &[f32]) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("cpl-checkpoint-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![values.len()], &bytes).unwrap();
        let file = safetensors::serialize([("agent.w", view)], None).unwrap();
        let sidecar = Sidecar {
            format: FORMAT,
            stage: 1,
            agents: 1,
            fov: 3,
            heuristic_channels: name.contains("heuristic"),
            heuristic_vector: name.contains("vector"),
            stopped_vector: name.contains("stopped"),
            model: AgentNetConfig::cpu(),
            learner: serde_json::Value::Null,
            weights_crc32: None,
        };
        let path = dir.join("run.safetensors");
        write_checkpoint(&path, &file, &sidecar).unwrap();
        path
    }

    #[test]
    fn the_window_layout_reads_back_and_old_sidecars_mean_the_papers() {
        let path = checkpoint("heuristic", &[1.0]);
        let layout = read_sidecar(&path).unwrap().layout();
        assert!(layout.heuristic_channels && !layout.heuristic_vector);
        let path = checkpoint("heuristic-vector", &[1.0]);
        let layout = read_sidecar(&path).unwrap().layout();
        assert!(layout.heuristic_channels && layout.heuristic_vector && !layout.stopped_vector);
        let path = checkpoint("stopped", &[1.0]);
        let layout = read_sidecar(&path).unwrap().layout();
        assert!(!layout.heuristic_channels && layout.stopped_vector);
        let path = checkpoint("paper", &[1.0]);
        let text = std::fs::read_to_string(sidecar_path(&path)).unwrap();
        assert!(!text.contains("heuristic") && !text.contains("stopped"), "the paper's sidecars stay as they were: {text}");
        let sidecar = read_sidecar(&path).unwrap();
        assert_eq!(sidecar.layout(), ObsLayout::new(3, 1));
    }

    #[test]
    fn a_sound_checkpoint_reads_back_with_its_checksum() {
        let path = checkpoint("sound", &[1.0, -2.0]);
        let (sidecar, bytes) = read_checkpoint(&path).unwrap();
        assert_eq!(sidecar.weights_crc32, Some(crc32fast::hash(&bytes)));
    }

    #[test]
    fn damaged_weights_fail_the_checksum() {
        let path = checkpoint("damaged", &[1.0, -2.0, 3.0]);
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x5a;
        std::fs::write(&path, bytes).unwrap();
        let err = read_checkpoint(&path).unwrap_err().to_string();
        assert!(err.contains("run.safetensors") && err.contains("checksum"), "{err}");
    }

    /// A sidecar whose checksum was taken out vouches for nothing: refused,
    /// naming the field.
    #[test]
    fn a_sidecar_without_its_checksum_is_refused() {
        let path = checkpoint("no-crc", &[1.0]);
        let side = sidecar_path(&path);
        let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&side).unwrap()).unwrap();
        json.as_object_mut().unwrap().remove("weights_crc32");
        std::fs::write(&side, serde_json::to_vec(&json).unwrap()).unwrap();
        let err = read_checkpoint(&path).unwrap_err().to_string();
        assert!(err.contains("no weights_crc32") && err.contains("run.json"), "{err}");
    }

    /// A writer killed between its two renames: the weights are the new
    /// checkpoint's, the sidecar beside them still the old one's.
    #[test]
    fn a_write_stopped_between_its_renames_reads_back_as_the_new_checkpoint() {
        let old = checkpoint("interrupted", &[1.0]);
        let new = checkpoint("interrupted-new", &[2.0, 3.0]);
        std::fs::copy(sidecar_path(&new), pending_sidecar_path(&old)).unwrap();
        std::fs::copy(&new, &old).unwrap();
        let (sidecar, bytes) = read_checkpoint(&old).unwrap();
        assert_eq!(bytes, std::fs::read(&new).unwrap());
        assert_eq!(sidecar, read_sidecar(&new).unwrap());
        // The next write completes the pair and leaves nothing pending.
        write_checkpoint(&old, &bytes, &sidecar).unwrap();
        assert!(!pending_sidecar_path(&old).exists());
        assert_eq!(read_checkpoint(&old).unwrap().0, sidecar);
    }

    /// Killed before the weights' rename: the pending sidecar describes
    /// weights that never landed, and the old pair is what reads back.
    #[test]
    fn a_write_stopped_before_the_weights_landed_reads_back_as_the_old_checkpoint() {
        let old = checkpoint("early", &[1.0]);
        let new = checkpoint("early-new", &[2.0, 3.0]);
        std::fs::copy(sidecar_path(&new), pending_sidecar_path(&old)).unwrap();
        let (sidecar, bytes) = read_checkpoint(&old).unwrap();
        assert_eq!(bytes, std::fs::read(&old).unwrap());
        assert_eq!(sidecar.weights_crc32, Some(crc32fast::hash(&bytes)));
        // Damaged weights are not excused by a pending sidecar either.
        let mut damaged = bytes.clone();
        let last = damaged.len() - 1;
        damaged[last] ^= 0x5a;
        std::fs::write(&old, damaged).unwrap();
        assert!(read_checkpoint(&old).unwrap_err().to_string().contains("checksum"));
    }

    #[test]
    fn non_finite_weights_are_refused_by_tensor() {
        let path = checkpoint("nan", &[1.0, f32::NAN, f32::INFINITY]);
        let err = read_checkpoint(&path).unwrap_err().to_string();
        assert!(err.contains("'agent.w' holds 2 non-finite values") && err.contains("of 3"), "{err}");
    }

    #[test]
    fn a_missing_weights_file_is_named_not_its_sidecar() {
        let path = checkpoint("missing", &[1.0]);
        std::fs::remove_file(&path).unwrap();
        let err = read_checkpoint(&path).unwrap_err().to_string();
        assert!(err.contains("run.safetensors") && !err.contains("run.json"), "{err}");
    }
}
