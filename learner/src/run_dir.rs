//! A run folder: where a run keeps its checkpoint, replay snapshot, replay
//! log, stage snapshots and learning curve, and the state that survives a
//! resume.
//!
//! ```text
//! <out_dir>/checkpoint.safetensors   networks, target networks, Adam
//! <out_dir>/checkpoint.json          sidecar: shapes, stage, LearnerState
//! <out_dir>/replay.bin               the replay at the checkpoint
//! <out_dir>/replay-log/*.log         every episode accepted (see replay_log)
//! <out_dir>/stage{N}.safetensors     the network at the end of stage N
//! <out_dir>/curve.csv                the learning curve
//! ```

use std::path::{Path, PathBuf};

use cpl_common::transport::LogMark;
use serde::{Deserialize, Serialize};

use crate::ingest::Seen;

pub const CURVE_HEADER: &str = "episodes,stage,updates,env_steps,success_rate,mean_len,loss,q_mean,seconds\n";

/// The run folder's paths.
#[derive(Clone, Debug)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> RunDir {
        RunDir { root: root.to_path_buf() }
    }

    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint.safetensors")
    }

    /// The replay, written with each checkpoint.
    pub fn replay(&self) -> PathBuf {
        self.root.join("replay.bin")
    }

    pub fn replay_log(&self) -> PathBuf {
        self.root.join("replay-log")
    }

    /// The network the run had at the end of `stage`.
    pub fn stage_snapshot(&self, stage: u8) -> PathBuf {
        self.root.join(format!("stage{stage}.safetensors"))
    }

    pub fn curve(&self) -> PathBuf {
        self.root.join("curve.csv")
    }

    /// Appends `rows` to the learning curve, writing the header first.
    pub fn append_curve(&self, rows: &str) -> anyhow::Result<()> {
        let path = self.curve();
        let mut text = std::fs::read_to_string(&path).unwrap_or_else(|_| CURVE_HEADER.to_string());
        text.push_str(rows);
        cpl_common::checkpoint::write_atomic(&path, text.as_bytes())?;
        Ok(())
    }
}

/// Counters that survive a resume.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// Episodes accepted into training (all stages).
    pub episodes: u64,
    /// Team steps in those episodes.
    pub env_steps: u64,
    pub updates: u64,
    /// The newest weights broadcast: the update count, or one past the
    /// previous broadcast when no update came between (a stage switch).
    pub weights_version: u64,
    /// Wall-clock seconds over all sessions of the run.
    pub seconds: f64,
    /// `updates` when the current stage began.
    #[serde(default)]
    pub stage_start_update: u64,
    /// Episodes the ingest acknowledged to actors, over all sessions. A
    /// learner that crashes loses this count since its last checkpoint
    /// (never the episodes, which are in the replay log), so the log holds
    /// at least this many records.
    #[serde(default)]
    pub acknowledged: u64,
}

/// The learner part of a checkpoint sidecar.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerState {
    pub progress: Progress,
    pub curriculum: crate::curriculum::Curriculum,
    /// The run's config as TOML, so a checkpoint says how it was made.
    pub config: String,
    /// How far the training loop had read the replay log: the records
    /// after this are replayed on resume.
    #[serde(default)]
    pub log_consumed: LogMark,
    /// Every actor incarnation's accepted sequence numbers, as of
    /// `log_consumed`.
    #[serde(default)]
    pub seen: Seen,
}

/// A run folder's replay log beside what its checkpoint counted.
#[derive(Debug, Serialize)]
pub struct LogReport {
    pub log: crate::replay_log::LogSummary,
    /// The checkpoint's counters, if the folder has a checkpoint.
    pub checkpoint: Option<Progress>,
}

impl LogReport {
    pub fn read(root: &Path) -> anyhow::Result<LogReport> {
        use anyhow::Context;
        let dir = RunDir::new(root);
        if !root.is_dir() {
            anyhow::bail!("{}: no such run folder", root.display());
        }
        let log = crate::replay_log::summarize(&dir.replay_log())?;
        let ckpt = dir.checkpoint();
        let checkpoint = if ckpt.exists() {
            let sidecar = cpl_common::checkpoint::read_sidecar(&ckpt)?;
            let state: LearnerState = serde_json::from_value(sidecar.learner)
                .with_context(|| format!("{}: learner state", ckpt.display()))?;
            Some(state.progress)
        } else {
            None
        };
        Ok(LogReport { log, checkpoint })
    }
}

/// `cpl-learner log`: the [`LogReport`] of `root`, as text or JSON.
pub fn print_log_summary(root: &Path, json: bool) -> anyhow::Result<()> {
    let r = LogReport::read(root)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    let l = &r.log;
    println!(
        "replay log: {} records in {} segments ({:.1} MB), {} retired in {} segments: {} in all",
        l.records,
        l.segments,
        l.bytes as f64 / 1e6,
        l.retired_records,
        l.retired_segments,
        l.total_records
    );
    println!("duplicates on disk: {}   torn bytes at segment ends: {}", l.duplicates, l.torn_bytes);
    match &r.checkpoint {
        Some(p) => println!(
            "checkpoint: {} episodes trained on, {} acknowledged to actors{}",
            p.episodes,
            p.acknowledged,
            if l.total_records >= p.acknowledged { "" } else { "  (MORE THAN THE LOG HOLDS)" }
        ),
        None => println!("checkpoint: none"),
    }
    Ok(())
}
