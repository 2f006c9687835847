//! Opening a run: a new one in an empty folder (or one started over), or
//! the run checkpointed there resumed, or branched, with the replay log's
//! tail waiting to be taken in first.

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use cpl_common::ObsLayout;
use cpl_common::blocking::Blocking;
use cpl_common::transport::{Arrival, LogMark};

use super::Run;
use crate::config::TrainConfig;
use crate::curriculum::Curriculum;
use crate::ingest::{IngestRules, Seen};
use crate::replay::{Batch, Replay};
use crate::replay_file;
use crate::replay_log;
use crate::run_dir::{LearnerState, Progress, RunDir};
use crate::trainer::{Trainer, UpdateStats};

/// What `train` does with a run folder that already holds a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Start {
    /// A new run; refused if the folder already holds one.
    #[default]
    New,
    /// Continue the run in the folder (from its checkpoint, or from its
    /// replay log alone if it crashed before its first checkpoint); a new
    /// run if the folder holds none.
    Resume,
    /// Continue the checkpoint in the folder as a branch of its run: every
    /// setting the new config changes is taken and logged, except those that
    /// shape the networks (refused, named). For experiments that fork one
    /// checkpoint, such as a rule or an exploration setting changed
    /// mid-run; the branch's folder keeps the new config as its own.
    Branch,
    /// Delete the run in the folder, then start a new one.
    Over,
}

impl Run {
    /// A fresh run, or the one checkpointed in `cfg.run.out_dir` when
    /// `resume` is set and a checkpoint is there. A resumed run also takes
    /// in every logged episode the checkpoint had not yet consumed.
    pub(crate) fn open(mut cfg: TrainConfig, start: Start) -> Result<Run> {
        cfg.validate()?;
        let dir = RunDir::new(&cfg.run.out_dir);
        let lock = dir.lock()?;
        let existing = dir.run_files();
        let resume = matches!(start, Start::Resume | Start::Branch);
        if !existing.is_empty() && start == Start::New {
            let names: Vec<_> = existing.iter().filter_map(|p| p.file_name()).map(|n| n.to_string_lossy()).collect();
            bail!(
                "{} already holds a run ({}): continue it with --resume, or delete it and start over with --fresh",
                dir.root.display(),
                names.join(", ")
            );
        }
        if start == Start::Over {
            for path in &existing {
                let removed = if path.is_dir() { std::fs::remove_dir_all(path) } else { std::fs::remove_file(path) };
                removed.with_context(|| format!("starting over: removing {}", path.display()))?;
            }
            if !existing.is_empty() {
                tracing::info!(folder = %dir.root.display(), files = existing.len(), "starting over: removed the old run");
            }
        }
        let lay = cfg.obs_layout();
        let hw = (cfg.env.size as usize, cfg.env.size as usize);
        let mut trainer = Trainer::new(&cfg.model, &cfg.mixer, lay, hw, cfg.train.clone())?;
        let mut curriculum = Curriculum::new(cfg.curriculum.clone());
        let mut progress = Progress::default();
        let mut replay = Replay::new(cfg.replay.capacity);
        let (mut log_consumed, mut seen) = (LogMark::default(), Seen::default());
        let ckpt = dir.checkpoint();
        let resuming = resume && ckpt.exists();
        if start == Start::Branch && !resuming {
            bail!("--branch: {} holds no checkpoint to branch from", dir.root.display());
        }
        if resuming {
            let (sidecar, bytes) = cpl_common::checkpoint::read_checkpoint(&ckpt)?;
            let state = LearnerState::of(&sidecar, &ckpt)?;
            cfg = crate::run_dir::reconcile(&state.config, cfg, &ckpt, sidecar.stage, start == Start::Branch)?;
            let mut tensors: HashMap<_, _> = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)
                .with_context(|| format!("{}: not a safetensors file", ckpt.display()))?;
            if lay != sidecar.layout() {
                // `reconcile` lets a branch through only to add the stopped entry.
                let widened = crate::trainer::add_stopped_entry(&mut tensors, sidecar.layout(), lay)
                    .with_context(|| format!("branching from {}", ckpt.display()))?;
                tracing::warn!(tensors = widened, "branching: the vector input gains the stopped entry, its weights zero");
            }
            curriculum = state.curriculum;
            curriculum.rebudget(&cfg.curriculum);
            progress = state.progress;
            dir.truncate_curve(progress.episodes)?;
            log_consumed = state.log_consumed;
            seen = state.seen;
            match replay_log::end(&dir.replay_log())? {
                // A checkpoint copied into a folder of its own (a stage
                // snapshot, a shipped model): its mark is another log's.
                None if log_consumed != LogMark::default() => {
                    tracing::info!("the checkpoint's replay-log mark is another folder's: this folder's log starts afresh");
                    log_consumed = LogMark::default();
                }
                Some(end) if log_consumed > end => {
                    bail!(
                        "{}: the checkpoint says the loop had read the replay log to segment {}, byte {}, past its end \
                         (segment {}, byte {}): the checkpoint is not this folder's log's",
                        ckpt.display(),
                        log_consumed.segment,
                        log_consumed.offset,
                        end.segment,
                        end.offset
                    );
                }
                _ => {}
            }
            // The optimizer state is that of the stage the sidecar names.
            trainer
                .restore(&tensors, sidecar.stage, progress.updates)
                .with_context(|| format!("restoring {}", ckpt.display()))?;
            if curriculum.stage() != sidecar.stage {
                // A stage snapshot (`stage{N}.safetensors`), taken at the
                // switch after the curriculum moved on: start the next
                // stage as the switch does.
                trainer.begin_stage(curriculum.stage())?;
                progress.stage_start_update = progress.updates;
            }
            let saved = dir.replay();
            if saved.exists() {
                replay = replay_file::load(&saved, cfg.replay.capacity).with_context(|| {
                    format!("resuming from {} (remove it to resume with an empty replay)", saved.display())
                })?;
            } else {
                tracing::warn!(path = %saved.display(), "no replay file beside the checkpoint: resuming with an empty replay");
            }
        } else {
            if let Some(init) = &cfg.curriculum.init_from {
                let widened = start_from(&mut trainer, init, lay, &cfg)?;
                tracing::info!(from = %init.display(), agents = cfg.env.agents, widened, "starting from a trained network");
            }
            trainer.begin_stage(curriculum.stage())?;
        }
        // A run that crashed before its first checkpoint left only its log:
        // resuming takes all of it in.
        let replay_all = resume && !resuming && dir.replay_log().exists();
        std::fs::create_dir_all(&dir.root).with_context(|| format!("creating {}", dir.root.display()))?;
        let mut run = Run {
            _lock: lock,
            rules: IngestRules::of(&cfg),
            pending: VecDeque::new(),
            replay,
            batch: Batch::default(),
            last: UpdateStats::default(),
            recent: VecDeque::new(),
            blocking: Blocking::default(),
            charged: (0, 0),
            curve: String::new(),
            started: Instant::now(),
            seconds_before: progress.seconds,
            cfg,
            dir,
            trainer,
            curriculum,
            progress,
            log_consumed,
            seen,
        };
        if let Some(broadcast) = run.dir.read_weights_version()?
            && (resuming || replay_all)
            && broadcast > run.progress.weights_version
        {
            // Weights broadcast after the checkpoint: number past them, so
            // the actors that hold them take this session's.
            tracing::info!(checkpoint = run.progress.weights_version, broadcast, "weights versions go on past the last broadcast");
            run.progress.weights_version = broadcast;
        }
        if resuming || replay_all {
            // The log's tail: acknowledged, not yet trained on. The loop
            // takes it in before any new arrival, with the updates it owes
            // in between, as if it were arriving now.
            let tail = replay_log::read_after(&run.dir.replay_log(), run.log_consumed)?;
            let via = cpl_common::transport::TransportKind::InProcess;
            run.pending = tail.into_iter().map(|(envelope, mark)| Arrival { envelope, via, logged: Some(mark) }).collect();
            tracing::info!(
                episodes = run.progress.episodes,
                updates = run.progress.updates,
                stage = run.curriculum.stage(),
                replay_episodes = run.replay.len(),
                from_log = run.pending.len(),
                "resumed"
            );
        }
        Ok(run)
    }
}

/// Loads the agent network of the checkpoint at `init` into `trainer`, its
/// one-hot index widened to `lay`'s (`curriculum.init_from`); returns how
/// many tensors were widened.
fn start_from(trainer: &mut Trainer, init: &Path, lay: ObsLayout, cfg: &TrainConfig) -> Result<usize> {
    let what = || format!("curriculum.init_from = {}", init.display());
    let (sidecar, bytes) = cpl_common::checkpoint::read_checkpoint(init).with_context(what)?;
    let from = sidecar.layout();
    if from.index_width > lay.index_width || (ObsLayout { index_width: lay.index_width, ..from }) != lay {
        bail!(
            "{}: the network was trained for {from:?}, this config's input is {lay:?}; only the agent index may \
             differ, and only by widening ({} agents cannot start from a network of {})",
            what(),
            lay.index_width,
            from.index_width
        );
    }
    if sidecar.model != cfg.model {
        bail!("{}: its model section differs from this config's [model] ({:?} against {:?})", what(), sidecar.model, cfg.model);
    }
    let mut tensors: HashMap<_, _> = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu)
        .with_context(|| format!("{}: not a safetensors file", what()))?;
    tensors.retain(|k, _| k.starts_with(&format!("{}.", crate::trainer::AGENT)));
    let widened = crate::trainer::widen_index(&mut tensors, from, lay).with_context(what)?;
    trainer.start_from(&tensors).with_context(what)?;
    Ok(widened)
}
