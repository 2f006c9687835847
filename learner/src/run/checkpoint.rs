//! A run's checkpoint: the replay snapshot, the curve rows, the networks
//! and Adam, and the sidecar that names their shapes and the learner's
//! state, written in that order (see `docs/design.md`, "Runs and run
//! folders").

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use cpl_common::checkpoint::{FORMAT, Sidecar, write_atomic, write_checkpoint};

use super::Run;
use crate::replay_file;
use crate::run_dir::{LearnerState, RunDir};

/// Where a run keeps its checkpoint.
pub fn checkpoint_path(out_dir: &Path) -> PathBuf {
    RunDir::new(out_dir).checkpoint()
}

/// Where a run keeps the network it had at the end of `stage`.
pub fn stage_snapshot_path(out_dir: &Path, stage: u8) -> PathBuf {
    RunDir::new(out_dir).stage_snapshot(stage)
}

impl Run {
    /// Writes the replay snapshot, the curve rows and the checkpoint; then
    /// the log records before `log_consumed` are redundant.
    pub(crate) fn checkpoint(&mut self) -> Result<PathBuf> {
        let path = self.dir.checkpoint();
        // The replay and the curve first: a checkpoint is only ever paired
        // with a replay at least as new as itself, and rows it does not
        // count are dropped on resume (`truncate_curve`).
        write_atomic(&self.dir.replay(), &replay_file::encode(&self.replay))?;
        self.dir.append_curve(&self.curve)?;
        self.curve.clear();
        self.save(&path, self.curriculum.stage())?;
        Ok(path)
    }

    /// Writes the whole learner state to `path`, its sidecar naming `stage`
    /// as the one the agent network is for.
    pub(crate) fn save(&mut self, path: &Path, stage: u8) -> Result<()> {
        self.progress.seconds = self.seconds();
        let tensors = self.trainer.checkpoint_tensors()?;
        let bytes = safetensors::serialize(tensors, None).context("serializing the checkpoint")?;
        let state = LearnerState {
            progress: self.progress.clone(),
            curriculum: self.curriculum.clone(),
            config: toml::to_string(&self.cfg).context("config to TOML")?,
            log_consumed: self.log_consumed,
            seen: self.seen.clone(),
        };
        let sidecar = Sidecar {
            format: FORMAT,
            stage,
            agents: self.cfg.env.agents,
            fov: self.cfg.env.fov,
            heuristic_channels: self.cfg.env.heuristic_channels,
            heuristic_vector: self.cfg.env.heuristic_vector,
            stopped_vector: self.cfg.env.stopped_vector,
            model: self.cfg.model.clone(),
            learner: serde_json::to_value(&state).context("learner state to JSON")?,
            weights_crc32: None,
        };
        write_checkpoint(path, &bytes, &sidecar)?;
        Ok(())
    }
}
