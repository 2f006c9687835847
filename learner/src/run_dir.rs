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
//! <out_dir>/run.lock                 who owns the folder (see RunLock)
//! <out_dir>/weights.version          the newest weights version broadcast
//! ```

use std::path::{Path, PathBuf};

use anyhow::Context;
use cpl_common::transport::LogMark;
use serde::{Deserialize, Serialize};

use cpl_common::checkpoint::{pending_sidecar_path, sidecar_path};

use crate::config::TrainConfig;
use crate::ingest::Seen;

pub const CURVE_HEADER: &str = "episodes,stage,updates,env_steps,success_rate,mean_len,loss,q_mean,seconds,collisions\n";

/// One row of the learning curve, under [`CURVE_HEADER`]: the run's
/// counters and the means over the stage's latest episodes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CurveRow {
    pub episodes: u64,
    pub stage: u8,
    pub updates: u64,
    pub env_steps: u64,
    pub success_rate: f64,
    pub mean_len: f64,
    pub loss: f32,
    pub q_mean: f32,
    pub seconds: f64,
    /// Blocked moves (CA) per episode.
    pub collisions: f64,
}

impl CurveRow {
    /// The row as a line of `curve.csv`.
    pub fn line(&self) -> String {
        format!(
            "{},{},{},{},{:.4},{:.1},{:.5},{:.3},{:.1},{:.2}\n",
            self.episodes,
            self.stage,
            self.updates,
            self.env_steps,
            self.success_rate,
            self.mean_len,
            self.loss,
            self.q_mean,
            self.seconds,
            self.collisions
        )
    }
}

/// The header before `collisions` (CA per episode) was added: a resumed
/// run's curve gets the new header, its old rows one field short.
const CURVE_HEADER_V1: &str = "episodes,stage,updates,env_steps,success_rate,mean_len,loss,q_mean,seconds\n";

/// A run folder's lock ([`RunDir::lock`]), held while this lives.
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: gethostname writes at most buf.len() bytes into buf.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    if ok { String::from_utf8_lossy(&buf[..end]).into_owned() } else { "unknown".into() }
}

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

    /// Takes the folder for this process (DESIGN invariant 8): an advisory
    /// lock on `run.lock` that every opening of a run (train, serve, resume,
    /// fresh) takes before it reads or deletes anything, held until the
    /// returned value drops, and released by the kernel however the process
    /// ends. The file names the owner, so a refusal can say who it is.
    pub fn lock(&self) -> anyhow::Result<RunLock> {
        use std::io::Write as _;
        use std::os::fd::AsRawFd;
        std::fs::create_dir_all(&self.root).with_context(|| format!("creating {}", self.root.display()))?;
        let path = self.root.join("run.lock");
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: flock on a descriptor this function owns.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let owner = std::fs::read_to_string(&path).unwrap_or_default();
                let owner = owner.trim();
                anyhow::bail!(
                    "{} is in use by another learner ({}): a run folder has one owner at a time; stop that one \
                     first, or give this run another folder",
                    self.root.display(),
                    if owner.is_empty() { "its pid is not written yet" } else { owner }
                );
            }
            return Err(err).with_context(|| format!("locking {}", path.display()));
        }
        let owner = format!("pid {} on host {}", std::process::id(), hostname());
        file.set_len(0).and_then(|()| file.write_all(owner.as_bytes())).with_context(|| format!("writing {}", path.display()))?;
        Ok(RunLock { _file: file })
    }

    /// The newest weights version broadcast, written before each broadcast
    /// leaves: a resumed learner numbers its weights past it, so actors
    /// holding weights from after the last checkpoint take the new ones.
    pub fn weights_version(&self) -> PathBuf {
        self.root.join("weights.version")
    }

    /// The version [`RunDir::weights_version`] holds, if the file is there.
    pub fn read_weights_version(&self) -> anyhow::Result<Option<u64>> {
        let path = self.weights_version();
        match std::fs::read_to_string(&path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            read => {
                let text = read.with_context(|| format!("reading {}", path.display()))?;
                let v = text.trim().parse().with_context(|| format!("{}: {text:?} is no version", path.display()))?;
                Ok(Some(v))
            }
        }
    }

    /// The files of a run that are in the folder now: what `train` refuses
    /// to overwrite and `--fresh` deletes. Other files are left alone.
    pub fn run_files(&self) -> Vec<PathBuf> {
        let mut paths = vec![self.replay(), self.replay_log()];
        for weights in std::iter::once(self.checkpoint()).chain((1..=3).map(|stage| self.stage_snapshot(stage))) {
            paths.extend([sidecar_path(&weights), pending_sidecar_path(&weights), weights]);
        }
        paths.push(self.curve());
        paths.push(self.weights_version());
        paths.push(self.root.join("learner.url"));
        paths.into_iter().filter(|p| p.exists()).collect()
    }

    /// Appends `rows` to the learning curve, writing the header first. The
    /// file is rewritten whole (atomically: a kill leaves the old curve or
    /// the new, never a torn row); one that exists but cannot be read is an
    /// error, not a fresh curve over it.
    pub fn append_curve(&self, rows: &str) -> anyhow::Result<()> {
        let path = self.curve();
        let mut text = match std::fs::read_to_string(&path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => CURVE_HEADER.to_string(),
            read => read.with_context(|| format!("reading {}", path.display()))?,
        };
        if let Some(rows) = text.strip_prefix(CURVE_HEADER_V1) {
            text = format!("{CURVE_HEADER}{rows}");
        }
        text.push_str(rows);
        cpl_common::checkpoint::write_atomic(&path, text.as_bytes())?;
        Ok(())
    }

    /// Drops the curve rows past `episodes`, the checkpoint's count: a run
    /// stopped between appending its rows and writing the checkpoint that
    /// counts them writes them again as it takes the log's tail back in.
    pub fn truncate_curve(&self, episodes: u64) -> anyhow::Result<()> {
        let path = self.curve();
        let text = match std::fs::read_to_string(&path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            read => read.with_context(|| format!("reading {}", path.display()))?,
        };
        // The header's first field is no number: it stays.
        let counted = |line: &&str| {
            let first = line.split(',').next().and_then(|n| n.parse::<u64>().ok());
            first.is_none_or(|n| n <= episodes)
        };
        let kept: String = text.split_inclusive('\n').filter(counted).collect();
        if kept.len() != text.len() {
            cpl_common::checkpoint::write_atomic(&path, kept.as_bytes())?;
            tracing::info!(path = %path.display(), episodes, "dropped the curve rows the checkpoint had not counted");
        }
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
    /// Updates whose loss or gradient was not finite: skipped, the
    /// networks and Adam left as they were (counted in `updates` too, so
    /// the update-to-data ratio and the sampling stream go on).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub skipped_updates: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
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

impl LearnerState {
    /// The learner state in `sidecar`, the sidecar of the checkpoint `checkpoint`.
    pub fn of(sidecar: &cpl_common::checkpoint::Sidecar, checkpoint: &Path) -> anyhow::Result<LearnerState> {
        serde_json::from_value(sidecar.learner.clone()).with_context(|| format!("{}: learner state", checkpoint.display()))
    }
}

/// A run folder's replay log beside what its checkpoint counted.
#[derive(Debug, Serialize)]
pub struct LogReport {
    pub log: crate::replay_log::LogSummary,
    /// The checkpoint's counters, if the folder has a checkpoint: the ones
    /// a resume would load (the sidecar paired with the weights, a pending
    /// one included, checked as a resume checks it).
    pub checkpoint: Option<Progress>,
}

impl LogReport {
    pub fn read(root: &Path) -> anyhow::Result<LogReport> {
        let dir = RunDir::new(root);
        if !root.is_dir() {
            anyhow::bail!("{}: no such run folder", root.display());
        }
        let log = crate::replay_log::summarize(&dir.replay_log())?;
        let ckpt = dir.checkpoint();
        let checkpoint = if ckpt.exists() {
            let (sidecar, _) = cpl_common::checkpoint::read_checkpoint(&ckpt)?;
            Some(LearnerState::of(&sidecar, &ckpt)?.progress)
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

/// Keys a resumed run takes from the new config, saying so: how long it
/// runs, not what it learns.
const BUDGET_KEYS: [&str; 5] = [
    "curriculum.stage1_episodes",
    "curriculum.stage2_episodes",
    "curriculum.stage3_episodes",
    "curriculum.last_stage",
    "run.time_limit_secs",
];

/// Keys that shape only stage 3 (the mixer and how it trains): a run that
/// has not reached stage 3 takes them as they are now, since nothing of
/// stage 3 is in its state yet. This is how stage-3 variants branch from
/// one stage-2 checkpoint.
fn is_stage_three_key(key: &str) -> bool {
    key.starts_with("mixer.")
        || [
            "train.keep_agent_moments",
            "train.stage3_agent_lr_scale",
            "train.individual_td_weight",
            "train.team_reward_arrivals",
            "train.progress_in_team_reward",
            "train.mixer_warmup_updates",
        ]
        .contains(&key)
}

/// Keys about where and how the run is hosted, which a resumed run takes as
/// they are now.
fn is_hosting_key(key: &str) -> bool {
    key.starts_with("transport.")
        || ["run.out_dir", "run.actors", "run.checkpoint_every", "run.final_eval_worlds", "run.lockstep"].contains(&key)
}

/// Keys that set the shapes of the networks' inputs and layers: a branch
/// cannot change them, since the checkpoint's tensors would not fit, with
/// one exception: it may turn `env.stopped_vector` on (see
/// [`crate::trainer::add_stopped_entry`]).
fn is_shape_key(key: &str) -> bool {
    key.starts_with("model.")
        || key.starts_with("mixer.")
        || ["env.size", "env.agents", "env.fov", "env.heuristic_channels", "env.heuristic_vector", "env.stopped_vector"]
            .contains(&key)
}

/// The shape change a branch may make: a first layer widened by a zero column.
fn is_widening(key: &str, is: &str) -> bool {
    key == "env.stopped_vector" && is == "true"
}

fn leaves(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, String>) {
    match v {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                leaves(&key, v, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// The config a resumed run goes on with: `now`, if it differs from the
/// one the run was made with (`saved`, TOML) only in budget and hosting
/// keys, or in stage-3 keys while the checkpoint's `stage` is before 3,
/// which are applied and logged. A difference anywhere else is refused,
/// listing every differing key. A `branch` takes every difference but the
/// networks' shapes (`mixer.*` too once stage 3 has begun).
pub fn reconcile(saved: &str, now: TrainConfig, checkpoint: &Path, stage: u8, branch: bool) -> anyhow::Result<TrainConfig> {
    let saved: TrainConfig = match toml::from_str(saved) {
        Ok(c) => c,
        Err(e) => {
            tracing::warn!(checkpoint = %checkpoint.display(), error = %e, "the run's own config does not parse: not compared");
            return Ok(now);
        }
    };
    let table = |c: &TrainConfig| toml::Value::try_from(c).expect("a config is a TOML table");
    let (mut a, mut b) = (Default::default(), Default::default());
    leaves("", &table(&saved), &mut a);
    leaves("", &table(&now), &mut b);
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let (mut refused, mut applied, mut branched) = (Vec::new(), Vec::new(), Vec::new());
    for key in keys {
        let (was, is) = (a.get(key).map_or("(none)", |s| s.as_str()), b.get(key).map_or("(none)", |s| s.as_str()));
        if was == is {
            continue;
        }
        if is_hosting_key(key) {
            continue;
        }
        let change = format!("{key} {was} -> {is}");
        if BUDGET_KEYS.contains(&key.as_str()) || (stage < 3 && is_stage_three_key(key)) {
            applied.push(change);
        } else if branch && (!is_shape_key(key) || is_widening(key, is)) {
            branched.push(change);
        } else {
            refused.push(change);
        }
    }
    if branch && !refused.is_empty() {
        anyhow::bail!(
            "{}: --branch cannot change {}: they set the networks' shapes, and the checkpoint's tensors would not fit",
            checkpoint.display(),
            refused.join(", ")
        );
    }
    if !refused.is_empty() {
        anyhow::bail!(
            "{}: the config differs from the one this run was made with in {}. These shape what the run learns, so \
             a resumed run cannot change them: resume with the run's own config (`learner.config` in {}), or \
             start a new run in another folder (or here, with --fresh), or fork this one with --resume --branch in a \
             copy of its folder",
            checkpoint.display(),
            refused.join(", "),
            sidecar_path(checkpoint).display()
        );
    }
    for change in &applied {
        tracing::info!(%change, "resuming with a changed budget or stage-3 setting");
    }
    for change in &branched {
        tracing::warn!(%change, "branching: the run goes on with a changed setting");
    }
    Ok(now)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_curve_keeps_only_the_rows_its_checkpoint_counted() {
        let root = std::env::temp_dir().join(format!("cpl-run-dir-{}-curve", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let dir = RunDir::new(&root);
        dir.truncate_curve(0).unwrap();
        assert!(!dir.curve().exists(), "no curve, nothing to do");
        dir.append_curve("50,1,10,500,0.1,20.0,1.0,0.5,3.0,0.00\n100,1,20,900,0.2,18.0,1.0,0.5,6.0,0.00\n").unwrap();
        dir.truncate_curve(100).unwrap();
        let whole = std::fs::read_to_string(dir.curve()).unwrap();
        assert_eq!(whole.lines().count(), 3);
        dir.truncate_curve(99).unwrap();
        let kept = std::fs::read_to_string(dir.curve()).unwrap();
        assert_eq!(kept, format!("{CURVE_HEADER}50,1,10,500,0.1,20.0,1.0,0.5,3.0,0.00\n"));
        // A curve it cannot read is not replaced by a fresh one.
        std::fs::write(dir.curve(), [0xff, 0xfe, b'\n']).unwrap();
        let err = dir.append_curve("150,1,30,1300,0.3,16.0,1.0,0.5,9.0,0.00\n").unwrap_err();
        assert!(format!("{err:#}").contains("curve.csv"), "{err:#}");
        assert_eq!(std::fs::read(dir.curve()).unwrap(), [0xff, 0xfe, b'\n']);
    }

    /// `cpl-learner log` on a folder whose learner was killed between a
    /// checkpoint's two renames reports what a resume would load: the new
    /// weights' pending sidecar, not the stale one beside them. The two
    /// shipped checkpoints stand in for the old and the new.
    #[test]
    fn the_log_report_counts_the_checkpoint_a_resume_would_load() {
        use cpl_common::checkpoint::read_sidecar;
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        let (old, new) = (models.join("cpl-8.safetensors"), models.join("cpl-8-stage2.safetensors"));
        let root = std::env::temp_dir().join(format!("cpl-run-dir-{}-log", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dir = RunDir::new(&root);
        let counted = |weights: &Path| LearnerState::of(&read_sidecar(weights).unwrap(), weights).unwrap().progress;
        std::fs::copy(&new, dir.checkpoint()).unwrap();
        std::fs::copy(sidecar_path(&old), sidecar_path(&dir.checkpoint())).unwrap();
        std::fs::copy(sidecar_path(&new), pending_sidecar_path(&dir.checkpoint())).unwrap();
        let report = LogReport::read(&root).unwrap();
        assert_eq!(report.checkpoint.as_ref().map(|p| p.episodes), Some(counted(&new).episodes));
        assert_ne!(counted(&new).episodes, counted(&old).episodes);
        // Without the pending sidecar the pair does not match, and it says so.
        std::fs::remove_file(pending_sidecar_path(&dir.checkpoint())).unwrap();
        let err = LogReport::read(&root).unwrap_err().to_string();
        assert!(err.contains("checksum"), "{err}");
    }
}
