//! The training loop: take episodes in, keep `train.updates_per_step`
//! updates per environment step, broadcast weights, switch stages,
//! checkpoint. It never asks where an episode came from ([`Acting`]
//! hides whether actors are threads, processes over shared memory or gRPC,
//! remote peers, or played in this thread in lock-step).

use std::collections::{HashMap, VecDeque};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use cpl_common::blocking::{Blocking, BlockingRule};
use cpl_common::checkpoint::{FORMAT, Sidecar, write_atomic, write_checkpoint};
use cpl_common::transport::{Arrival, LogMark, Shutdown, Weights};
use cpl_common::{AgentIndex, ObsLayout, Rng};

use crate::config::TrainConfig;
use crate::curriculum::Curriculum;
use crate::ingest::Seen;
use crate::replay::{Batch, Replay, SampleSpec};
use crate::replay_file;
use crate::replay_log;
use crate::progress;
use crate::run_dir::{LearnerState, Progress, RunDir};
use crate::sources::{Acting, Mode};
use crate::trainer::{Trainer, UpdateStats};

/// What a finished (or stopped) run reports.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    pub progress: Progress,
    pub stage: u8,
    pub finished: bool,
    pub checkpoint: PathBuf,
}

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

/// How `train` runs, besides its config.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    pub start: Start,
    /// Where the actors come from.
    pub mode: Mode,
    /// Wall-clock limit of this invocation (the config's
    /// `run.time_limit_secs` is the run's total over all sessions).
    pub session_limit: Option<Duration>,
}

/// Where a run keeps its checkpoint.
pub fn checkpoint_path(out_dir: &Path) -> PathBuf {
    RunDir::new(out_dir).checkpoint()
}

/// Where a run keeps the network it had at the end of `stage`.
pub fn stage_snapshot_path(out_dir: &Path, stage: u8) -> PathBuf {
    RunDir::new(out_dir).stage_snapshot(stage)
}

pub(crate) fn layout(cfg: &TrainConfig) -> ObsLayout {
    let env = &cfg.env;
    ObsLayout {
        fov: env.fov,
        index_width: env.agents,
        heuristic_channels: env.heuristic_channels,
        heuristic_vector: env.heuristic_vector,
        stopped_vector: env.stopped_vector,
    }
}

fn epsilon(cfg: &TrainConfig, episodes: u64) -> f32 {
    let t = &cfg.train;
    let frac = if t.epsilon_anneal_episodes == 0 {
        1.0
    } else {
        (episodes as f64 / t.epsilon_anneal_episodes as f64).min(1.0)
    };
    (t.epsilon_start + (t.epsilon - t.epsilon_start) * frac) as f32
}

/// The run in progress: everything the loop mutates.
pub(crate) struct Run {
    /// The folder is this run's while it is open.
    _lock: crate::run_dir::RunLock,
    pub(crate) cfg: TrainConfig,
    pub(crate) dir: RunDir,
    trainer: Trainer,
    pub(crate) curriculum: Curriculum,
    replay: Replay,
    pub(crate) progress: Progress,
    /// How far the loop has read the replay log.
    log_consumed: LogMark,
    /// Accepted sequence numbers per actor incarnation, of the episodes
    /// taken in (what a checkpoint records).
    pub(crate) seen: Seen,
    /// Logged episodes a resume found after the checkpoint's log mark, in
    /// log order: taken in before anything new (see [`Run::next_pending`]).
    pending: VecDeque<Arrival>,
    batch: Batch,
    last: UpdateStats,
    /// The latest episodes of the stage: success, length, CA.
    recent: VecDeque<(bool, usize, usize)>,
    /// Scratch of `train.blocking_penalty`, and the (step, agent) rewards
    /// it charged and the episodes it looked at in this invocation.
    blocking: Blocking,
    charged: (u64, u64),
    curve: String,
    started: Instant,
    seconds_before: f64,
}

impl Run {
    fn agents(&self) -> usize {
        if self.curriculum.stage() == 1 { 1 } else { self.cfg.env.agents }
    }

    fn weights(&mut self) -> Result<Weights> {
        self.progress.weights_version = self.progress.updates.max(self.progress.weights_version + 1);
        // On disk before any actor can hold it (see RunDir::weights_version).
        let version = self.progress.weights_version.to_string();
        write_atomic(&self.dir.weights_version(), version.as_bytes())?;
        Ok(Weights {
            version: self.progress.weights_version,
            stage: self.curriculum.stage(),
            agents: self.agents(),
            epsilon: epsilon(&self.cfg, self.progress.episodes),
            safetensors: Arc::new(self.trainer.agent_safetensors()?),
        })
    }

    /// The next logged episode a resume has yet to take in. They come
    /// before any new arrival, so the log mark only moves forward.
    pub(crate) fn next_pending(&mut self) -> Option<Arrival> {
        self.pending.pop_front()
    }

    /// What the ingest must treat as seen: what was taken in and what is
    /// pending, so a resend of either is a duplicate.
    pub(crate) fn seen_with_pending(&self) -> Seen {
        let mut seen = self.seen.clone();
        for a in &self.pending {
            seen.entry(a.envelope.origin.incarnation).or_default().insert(a.envelope.origin.seq);
        }
        seen
    }

    /// Takes an arrival in; true if the stage changed.
    pub(crate) fn arrive(&mut self, a: Arrival) -> Result<bool> {
        if let Some(mark) = a.logged {
            self.log_consumed = self.log_consumed.max(mark);
        }
        let o = a.envelope.origin;
        let seen = self.seen.entry(o.incarnation).or_default();
        if seen.contains(o.seq) {
            return Ok(false);
        }
        seen.insert(o.seq);
        self.accept(a.envelope.episode)
    }

    /// Takes an episode in; true if the stage changed.
    pub(crate) fn accept(&mut self, mut ep: cpl_common::episode::Episode) -> Result<bool> {
        if let Err(e) = ep.validate() {
            tracing::warn!(error = %e, "dropping an invalid episode");
            return Ok(false);
        }
        let stage = self.curriculum.stage();
        // Stage 3 takes over stage 2's data; anything else from an older
        // stage (one agent instead of k) is of no use now.
        let usable = ep.stage == stage || (stage == 3 && ep.stage == 2 && ep.num_agents() == self.cfg.env.agents);
        if !usable {
            return Ok(false);
        }
        self.progress.episodes += 1;
        self.progress.env_steps += ep.len() as u64;
        self.recent.push_back((ep.success, ep.len(), ep.blocked_moves()));
        if self.recent.len() > self.cfg.curriculum.success_window {
            self.recent.pop_front();
        }
        let (ep_stage, success) = (ep.stage, ep.success);
        let t = &self.cfg.train;
        // A lone agent blocks no one: stage 1 is neither charged nor counted.
        if t.blocking_penalty > 0.0 && ep.goals.len() > 1 {
            let rule = BlockingRule { slack: t.blocking_slack, reach: (self.cfg.env.fov / 2) as u32 };
            let n = ep.charge_blocking(t.blocking_penalty as f32, rule, &mut self.blocking);
            self.charged = (self.charged.0 + n as u64, self.charged.1 + 1);
        }
        let relabelled = if self.cfg.train.hindsight { ep.hindsight() } else { None };
        self.replay.push(ep)?;
        // A copy is derived data: one the replay refuses (it cannot, if
        // `Episode::hindsight` is right) costs the copy, not the run.
        if let Some(copy) = relabelled
            && let Err(e) = self.replay.push(copy)
        {
            tracing::warn!(error = %e, "dropping a hindsight copy the replay refused");
        }
        if self.progress.episodes.is_multiple_of(50) {
            self.log_curve();
        }
        let was_finished = self.curriculum.finished();
        let next = self.curriculum.on_episode(ep_stage, success);
        if next.is_some() || (!was_finished && self.curriculum.finished()) {
            // Keep each stage's final network, the last stage's too, for
            // evaluation beside the run's checkpoint (the weights do not
            // change at the switch).
            let snapshot = self.dir.stage_snapshot(stage);
            self.save(&snapshot, stage)?;
            let then = next.map_or("the curriculum is finished".to_string(), |n| format!("stage {n} begins"));
            tracing::info!(stage, episodes = self.progress.episodes, snapshot = %snapshot.display(), "stage ended: {then}");
        }
        let Some(next) = next else { return Ok(false) };
        if next == 2 {
            // Stage 1's one-agent episodes cannot feed k-agent batches.
            self.replay.clear();
        }
        self.trainer.begin_stage(next)?;
        self.progress.stage_start_update = self.progress.updates;
        self.recent.clear();
        Ok(true)
    }

    /// The current stage, its episodes so far and its budget.
    fn stage_progress(&self) -> (u8, u64, u64) {
        let stage = self.curriculum.stage();
        (stage, self.curriculum.stage_episodes(), self.cfg.curriculum.budget(stage))
    }

    pub(crate) fn success_rate(&self) -> f64 {
        self.recent_mean(|r| usize::from(r.0))
    }

    /// The mean over the recent episodes of `f`.
    fn recent_mean(&self, f: impl Fn(&(bool, usize, usize)) -> usize) -> f64 {
        if self.recent.is_empty() {
            0.0
        } else {
            self.recent.iter().map(|r| f(r) as f64).sum::<f64>() / self.recent.len() as f64
        }
    }

    fn log_curve(&mut self) {
        let _ = writeln!(
            self.curve,
            "{},{},{},{},{:.4},{:.1},{:.5},{:.3},{:.1},{:.2}",
            self.progress.episodes,
            self.curriculum.stage(),
            self.progress.updates,
            self.progress.env_steps,
            self.success_rate(),
            self.recent_mean(|r| r.1),
            self.last.loss,
            self.last.q_mean,
            self.seconds(),
            self.recent_mean(|r| r.2),
        );
    }

    pub(crate) fn seconds(&self) -> f64 {
        self.seconds_before + self.started.elapsed().as_secs_f64()
    }

    /// Updates the loop owes to keep `updates_per_step` updates per step.
    fn owed(&self) -> bool {
        self.replay.steps() >= self.cfg.replay.warmup_steps
            && (self.progress.updates as f64) < self.cfg.train.updates_per_step * self.progress.env_steps as f64
    }

    fn update(&mut self) -> Result<()> {
        let stage = self.curriculum.stage();
        let spec = SampleSpec {
            batch: if stage == 1 { self.cfg.replay.batch } else { self.cfg.replay.team_batch },
            burn_in: self.cfg.replay.burn_in,
            seq_len: self.cfg.replay.seq_len,
            index: if stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot },
            layout: layout(&self.cfg),
            progress_reward: self.cfg.train.progress_reward as f32,
            progress_in_team_reward: self.cfg.train.progress_in_team_reward,
        };
        // Drawn from the update count alone, so a resumed run samples as the
        // uninterrupted one would have.
        let mut rng = Rng::derive(self.cfg.train.seed, self.progress.updates.wrapping_add(0xC0FFEE));
        self.replay.sample(&spec, &mut rng, &mut self.batch)?;
        let warming_up = self.progress.updates - self.progress.stage_start_update < self.cfg.train.mixer_warmup_updates;
        let stats = self.trainer.update(&self.batch, stage, stage == 3 && warming_up)?;
        self.progress.updates += 1;
        if stats.skipped {
            self.progress.skipped_updates += 1;
            tracing::warn!(
                update = self.progress.updates,
                loss = stats.loss,
                skipped = self.progress.skipped_updates,
                "skipped an update whose loss or gradient was not finite; the networks are as they were"
            );
        } else {
            self.last = stats;
        }
        Ok(())
    }

    /// Writes the replay snapshot, the curve rows and the checkpoint; then
    /// the log records before `log_consumed` are redundant.
    fn checkpoint(&mut self) -> Result<PathBuf> {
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
    fn save(&mut self, path: &Path, stage: u8) -> Result<()> {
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

    /// The loop's part of the stats (the rest is the ingest's).
    pub(crate) fn loop_stats(&self) -> cpl_common::transport::stats::StatsSnapshot {
        cpl_common::transport::stats::StatsSnapshot {
            stage: self.curriculum.stage(),
            finished: self.curriculum.finished(),
            episodes: self.progress.episodes,
            env_steps: self.progress.env_steps,
            updates: self.progress.updates,
            run_seconds: self.seconds(),
            success_rate: self.success_rate(),
            success_window: self.recent.len() as u64,
            loss: self.last.loss as f64,
            q_mean: self.last.q_mean as f64,
            replay_episodes: self.replay.len() as u64,
            replay_bytes: self.replay.bytes() as u64,
            weights_version: self.progress.weights_version,
            acknowledged: self.progress.acknowledged,
            ..Default::default()
        }
    }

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
        let lay = layout(&cfg);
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

/// Trains per `cfg` until the curriculum ends, the time limit passes or
/// `shutdown` is triggered. Always leaves a checkpoint behind.
pub fn train(cfg: TrainConfig, opts: &TrainOptions, shutdown: Shutdown) -> Result<TrainSummary> {
    let mut run = Run::open(cfg, opts.start)?;
    if run.curriculum.finished() {
        tracing::info!("the run has finished its curriculum: nothing to do");
        let checkpoint = run.checkpoint()?;
        return Ok(TrainSummary { progress: run.progress.clone(), stage: run.curriculum.stage(), finished: true, checkpoint });
    }
    let mut acting = Acting::start(&run, &opts.mode, shutdown.clone())?;
    let limits = Limits::new(&run, opts.session_limit);
    tracing::info!("{}", banner(&run, opts, &limits));
    let mut last_log = Instant::now();
    let mut last_checkpoint = run.progress.updates;
    let result = (|| -> Result<()> {
        acting.publish(run.weights()?)?;
        while !run.curriculum.finished() && !shutdown.is_triggered() {
            if let Some(which) = limits.reached(&run) {
                tracing::info!("time limit reached: {which}");
                break;
            }
            acting.tick(&run)?;
            let (stage, done, budget) = run.stage_progress();
            progress::show(stage, done, budget, || {
                let left = limits.left(&run).map_or(String::new(), |s| format!("  {} left", clock(s)));
                format!("success {:.2}  updates {}{left}", run.success_rate(), run.progress.updates)
            });
            // Progress every 10 s, whether the loop is updating or collecting.
            if last_log.elapsed() >= Duration::from_secs(10) {
                last_log = Instant::now();
                tracing::info!(
                    stage,
                    stage_episodes = format!("{done}/{budget}"),
                    episodes = run.progress.episodes,
                    success = format!("{:.2}", run.success_rate()),
                    updates = run.progress.updates,
                    loss = format!("{:.4}", run.last.loss),
                    q = format!("{:.2}", run.last.q_mean),
                    updates_per_s = format!("{:.1}", run.progress.updates as f64 / run.seconds().max(1e-9)),
                    run_time = clock(run.seconds()),
                    time_left = limits.left(&run).map_or("no limit".to_string(), clock),
                    "training"
                );
                // Counted only where the penalty is on and the team has company.
                if run.charged.1 > 0 {
                    let (charged, episodes) = run.charged;
                    let per_episode = format!("{:.2}", charged as f64 / episodes as f64);
                    tracing::info!(charged, episodes, per_episode, "blocking penalty, this invocation");
                }
            }
            if run.owed() {
                run.update()?;
                if run.progress.updates % run.cfg.train.publish_every == 0 {
                    acting.publish(run.weights()?)?;
                }
                if run.progress.updates - last_checkpoint >= run.cfg.run.checkpoint_every {
                    checkpoint(&mut run, &acting)?;
                    last_checkpoint = run.progress.updates;
                }
                continue;
            }
            let next = match run.next_pending() {
                Some(a) => Some(a),
                None => acting.next_episode()?,
            };
            if let Some(arrival) = next
                && run.arrive(arrival)?
            {
                acting.publish(run.weights()?)?;
            }
        }
        Ok(())
    })();
    progress::finish();
    acting.tick(&run)?;
    let stopped = acting.stop();
    // Checkpoint even after an error: whatever was learned is kept.
    let path = checkpoint(&mut run, &acting)?;
    result?;
    stopped?;
    Ok(TrainSummary {
        progress: run.progress.clone(),
        stage: run.curriculum.stage(),
        finished: run.curriculum.finished(),
        checkpoint: path,
    })
}

/// The run's two clocks: its total over all sessions (`run.time_limit_secs`)
/// and this invocation's (`--time-limit`).
struct Limits {
    total: Option<f64>,
    session: Option<(Instant, f64)>,
}

impl Limits {
    fn new(run: &Run, session: Option<Duration>) -> Limits {
        let total = (run.cfg.run.time_limit_secs > 0).then_some(run.cfg.run.time_limit_secs as f64);
        Limits { total, session: session.map(|d| (Instant::now(), d.as_secs_f64())) }
    }

    /// Seconds until the first limit, if any.
    fn left(&self, run: &Run) -> Option<f64> {
        let total = self.total.map(|t| t - run.seconds());
        let session = self.session.map(|(t0, d)| d - t0.elapsed().as_secs_f64());
        total.into_iter().chain(session).reduce(f64::min).map(|s| s.max(0.0))
    }

    /// Which limit has passed, if one has.
    fn reached(&self, run: &Run) -> Option<String> {
        if let Some((t0, d)) = self.session
            && t0.elapsed().as_secs_f64() >= d
        {
            return Some(format!("this invocation's {d:.0} s (--time-limit)"));
        }
        match self.total {
            Some(t) if run.seconds() >= t => Some(format!("the run's total of {t:.0} s (run.time_limit_secs)")),
            _ => None,
        }
    }
}

/// `h:mm:ss`.
fn clock(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

/// What `train` says when it starts: the folder, fresh or resumed, the
/// stages' budgets and the time limits.
fn banner(run: &Run, opts: &TrainOptions, limits: &Limits) -> String {
    let c = &run.cfg.curriculum;
    let how = if run.progress.episodes > 0 || run.progress.updates > 0 {
        format!(
            "resuming the run in {} at stage {}, {} episodes, {} updates, {} of training",
            run.dir.root.display(),
            run.curriculum.stage(),
            run.progress.episodes,
            run.progress.updates,
            clock(run.seconds())
        )
    } else {
        format!("a new run in {}", run.dir.root.display())
    };
    let stages: Vec<String> = (c.start_stage..=c.last_stage)
        .map(|s| {
            let budget = c.budget(s);
            let early = if s < 3 && c.success_threshold > 0.0 {
                format!(" (or success {:.2} over {})", c.success_threshold, c.success_window)
            } else {
                String::new()
            };
            format!("stage {s}: {budget} episodes{early}")
        })
        .collect();
    let total = match limits.total {
        Some(t) => format!("the run's total {} ({} used)", clock(t), clock(run.seconds())),
        None => "no total limit".into(),
    };
    let session = opts.session_limit.map_or("no limit on this invocation".into(), |d| {
        format!("this invocation {}", clock(d.as_secs_f64()))
    });
    format!(
        "{how}\n  env: {}x{} worlds, density {}-{}, {} agents; model fc {} lstm {}; seed {}\n  {}\n  time: {session}; {total}",
        run.cfg.env.size,
        run.cfg.env.size,
        run.cfg.env.density_min,
        run.cfg.env.density_max,
        run.cfg.env.agents,
        run.cfg.model.fc,
        run.cfg.model.lstm,
        run.cfg.train.seed,
        stages.join(", "),
    )
}

fn checkpoint(run: &mut Run, acting: &Acting) -> Result<PathBuf> {
    if let Some(n) = acting.acknowledged() {
        run.progress.acknowledged = n;
    }
    let path = run.checkpoint()?;
    acting.checkpointed(run.log_consumed)?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::episode::{Episode, EpisodeRecorder};
    use cpl_common::checkpoint::read_sidecar;
    use cpl_common::transport::{Envelope, Origin};
    use cpl_common::{Action, Env, WorldSpec};

    fn config(dir: &str) -> TrainConfig {
        let mut cfg = TrainConfig::default();
        cfg.env.size = 8;
        cfg.env.agents = 3;
        cfg.env.max_steps = 12;
        cfg.replay.batch = 2;
        cfg.replay.team_batch = 2;
        cfg.replay.seq_len = 4;
        cfg.replay.burn_in = 2;
        cfg.replay.warmup_steps = 1;
        cfg.curriculum.stage1_episodes = 2;
        cfg.curriculum.stage2_episodes = 3;
        cfg.curriculum.stage3_episodes = 100;
        cfg.run.out_dir = std::env::temp_dir().join(format!("cpl-train-test-{}-{dir}", std::process::id()));
        let _ = std::fs::remove_dir_all(&cfg.run.out_dir);
        cfg
    }

    /// An episode of random legal moves, as an actor in `stage` would send.
    fn episode(stage: u8, agents: usize, seed: u64) -> Episode {
        let mut rng = Rng::new(seed);
        let spec = WorldSpec { width: 8, height: 8, density: 0.1, agents };
        let inst = spec.generate(&mut rng).unwrap();
        let mut env = Env::new(&inst, 12);
        let mut rec = EpisodeRecorder::new(&env, 1, stage);
        let mut actions = vec![Action::Stay; agents];
        while !env.is_done() {
            for (i, a) in actions.iter_mut().enumerate() {
                let legal = env.legal_actions(i);
                *a = Action::ALL[rng.below(5) as usize];
                if !legal[a.index()] {
                    *a = Action::Stay;
                }
            }
            let step = env.step(&actions);
            rec.record(&actions, &env, step.team_reward);
        }
        rec.finish(&env)
    }

    #[test]
    fn n_step_targets_reach_the_loss_in_every_stage() {
        // The loss of the first update in each stage, same batches, same
        // weights: n = 3 sums rewards the one-step target does not.
        let losses = |n_step| {
            let mut cfg = config(&format!("nstep{n_step}"));
            cfg.replay.seq_len = 6;
            cfg.train.n_step = n_step;
            let mut run = Run::open(cfg, Start::New).unwrap();
            let mut out = Vec::new();
            run.accept(episode(1, 1, 1)).unwrap();
            run.update().unwrap();
            out.push(run.last.loss);
            run.accept(episode(1, 1, 2)).unwrap();
            for seed in 4..7 {
                run.accept(episode(2, 3, seed)).unwrap();
                if run.curriculum.stage() == 2 {
                    run.update().unwrap();
                    out.push(run.last.loss);
                }
            }
            assert_eq!(run.curriculum.stage(), 3);
            run.update().unwrap();
            out.push(run.last.loss);
            out
        };
        let (one, three) = (losses(1), losses(3));
        assert_eq!(one.len(), 4);
        assert!(one.iter().chain(&three).all(|l| l.is_finite()), "{one:?} {three:?}");
        assert_ne!(one[0], three[0], "stage 1");
        assert_ne!(one[1], three[1], "stage 2");
        assert_ne!(one[3], three[3], "stage 3");
    }

    /// An update whose loss is not finite (huge but finite rewards, which
    /// only an episode that skipped the ingest's rules check could carry)
    /// changes nothing, is counted, and the run goes on; its checkpoint
    /// holds only finite numbers and resumes.
    #[test]
    fn a_non_finite_loss_skips_its_update_and_never_reaches_a_checkpoint() {
        let mut run = Run::open(config("non-finite"), Start::New).unwrap();
        let mut ep = episode(1, 1, 1);
        ep.rewards.iter_mut().for_each(|r| *r = 3e38);
        run.accept(ep).unwrap();
        let before = tensors(&run, "");
        run.update().unwrap();
        assert_eq!((run.progress.updates, run.progress.skipped_updates), (1, 1));
        assert_eq!(tensors(&run, ""), before, "the networks and Adam are as they were");
        let ckpt = run.checkpoint().unwrap();
        let cfg = run.cfg.clone();
        drop(run);
        let resumed = Run::open(cfg, Start::Resume).unwrap();
        assert_eq!(resumed.progress.skipped_updates, 1);
        assert!(tensors(&resumed, "").iter().all(|(_, v)| v.iter().all(|x| x.is_finite())), "{}", ckpt.display());
    }

    /// A run taken through its 2 stage-1 and 3 stage-2 episodes, with one
    /// stage-1 update and two in stage 2, as `set` configures it: at the
    /// start of stage 3 unless `set` ends the curriculum at stage 2.
    fn through_stage_two(name: &str, set: impl FnOnce(&mut TrainConfig)) -> Run {
        let mut cfg = config(name);
        set(&mut cfg);
        let mut run = Run::open(cfg, Start::New).unwrap();
        run.accept(episode(1, 1, 1)).unwrap();
        run.update().unwrap();
        run.accept(episode(1, 1, 2)).unwrap();
        for seed in 4..6 {
            run.accept(episode(2, 3, seed)).unwrap();
            run.update().unwrap();
        }
        run.accept(episode(2, 3, 6)).unwrap();
        run
    }

    fn at_stage_three(name: &str, set: impl FnOnce(&mut TrainConfig)) -> Run {
        let run = through_stage_two(name, set);
        assert_eq!(run.curriculum.stage(), 3);
        run
    }

    /// Deep copies of the trainer's checkpoint tensors whose name starts
    /// with `prefix`, in name order, flattened.
    fn tensors(run: &Run, prefix: &str) -> Vec<(String, Vec<f32>)> {
        let all = run.trainer.checkpoint_tensors().unwrap().into_iter();
        let mut all: Vec<_> = all.filter(|(n, _)| n.starts_with(prefix)).collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        let flat = |t: candle_core::Tensor| {
            t.to_dtype(candle_core::DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        all.into_iter().map(|(n, t)| (n, flat(t))).collect()
    }

    #[test]
    fn stage_three_can_keep_the_agents_moments_and_scale_their_rate() {
        let moments = |keep| {
            let run = at_stage_three(&format!("moments-{keep}"), |c| c.train.keep_agent_moments = keep);
            (tensors(&run, "adam/adam.m.agent."), tensors(&run, "adam/adam.t."))
        };
        // The moments stage 2 left: the same run, ending there.
        let ends_at_two = through_stage_two("moments-stage2", |c| c.curriculum.last_stage = 2);
        let stage2 = tensors(&ends_at_two, "adam/adam.m.agent.");
        let (kept, counts) = moments(true);
        assert!(stage2.iter().any(|(_, m)| m.iter().any(|&x| x != 0.0)), "stage 2 moved the moments");
        assert_eq!(kept, stage2, "kept across the switch");
        for (name, t) in &counts {
            let want = if name.starts_with("adam/adam.t.agent.") { 3 } else { 0 };
            assert_eq!(t, &[want as f32], "{name}: 3 agent updates before stage 3, none of the mixer");
        }
        let (fresh, _) = moments(false);
        assert!(fresh.iter().all(|(_, m)| m.iter().all(|&x| x == 0.0)), "the paper's switch starts Adam afresh");

        // The first stage-3 step of the agent network, at full and half rate.
        let step = |scale: f64| {
            let mut run = at_stage_three(&format!("rate-{scale}"), |c| c.train.stage3_agent_lr_scale = scale);
            let (agent0, mixer0) = (tensors(&run, "agent."), tensors(&run, "mixer."));
            run.update().unwrap();
            let delta = |a: Vec<(String, Vec<f32>)>, b: Vec<(String, Vec<f32>)>| {
                let each = a.iter().zip(&b).flat_map(|(x, y)| x.1.iter().zip(&y.1).map(|(p, q)| (p - q).abs()));
                each.fold(0f32, f32::max)
            };
            (delta(agent0, tensors(&run, "agent.")), delta(mixer0, tensors(&run, "mixer.")))
        };
        let ((agent1, mixer1), (agent_half, mixer_half)) = (step(1.0), step(0.5));
        assert!(agent1 > 0.0 && mixer1 > 0.0);
        assert!((agent_half / agent1 - 0.5).abs() < 1e-3, "agent step {agent_half} at half rate, {agent1} at full");
        assert!((mixer_half / mixer1 - 1.0).abs() < 1e-3, "the mixer's rate stays: {mixer_half} vs {mixer1}");
    }

    #[test]
    fn stage_three_settings_may_change_when_a_run_resumes_before_stage_three_and_not_after() {
        let mut run = through_stage_two("branch", |c| c.curriculum.last_stage = 2);
        run.checkpoint().unwrap();
        let dir = run.cfg.run.out_dir.clone();
        let saved_w2 = tensors(&run, "mixer.w2.weight");
        drop(run);
        let again = |set: &dyn Fn(&mut TrainConfig)| {
            let mut cfg = config("branch-unused");
            cfg.run.out_dir = dir.clone();
            set(&mut cfg);
            Run::open(cfg, Start::Resume)
        };
        let refused = again(&|c| c.train.lr = 1e-3).err().expect("train.lr shapes stages 1-2 too").to_string();
        assert!(refused.contains("train.lr"), "{refused}");
        let mut run = again(&|c| {
            c.curriculum.last_stage = 3;
            c.train.individual_td_weight = 0.5;
            c.mixer.sum_skip = true;
        })
        .unwrap();
        assert_eq!(run.cfg.train.individual_td_weight, 0.5);
        // The mixer is the one the new config makes, near 0 at its output.
        let w2 = tensors(&run, "mixer.w2.weight");
        assert_ne!(w2, saved_w2);
        let widest = w2[0].1.iter().fold(0f32, |m, x| m.max(x.abs()));
        assert!(widest <= cpl_common::nets::mixer::SKIP_INIT_SCALE as f32, "{widest}");
        // Into stage 3, where the same change is refused.
        for seed in 7..9 {
            run.accept(episode(2, 3, seed)).unwrap();
        }
        assert_eq!(run.curriculum.stage(), 3);
        run.update().unwrap();
        run.checkpoint().unwrap();
        drop(run);
        let refused = again(&|c| {
            c.curriculum.last_stage = 3;
            c.train.individual_td_weight = 1.0;
            c.mixer.sum_skip = true;
        });
        let refused = refused.err().expect("stage 3 has begun").to_string();
        assert!(refused.contains("train.individual_td_weight 0.5 -> 1"), "{refused}");
    }

    #[test]
    fn the_team_reward_can_pay_the_arrivals_and_only_stage_three_sees_it() {
        let losses = |arrivals: bool| {
            let name = format!("arrivals-{arrivals}");
            let mut run = through_stage_two(&name, |c| c.train.team_reward_arrivals = arrivals);
            let stage2 = run.last.loss;
            // Arrivals in the stage-3 batches for sure: replay holds the
            // random walks of seeds 4-6, and these.
            for seed in 7..12 {
                run.accept(episode(2, 3, seed)).unwrap();
            }
            let arrived = run.replay.iter().any(|e| e.rewards.iter().any(|&r| r > 0.0));
            assert!(arrived, "some random walk reaches a goal");
            let mut stage3 = Vec::new();
            for _ in 0..30 {
                run.update().unwrap();
                stage3.push(run.last.loss);
            }
            (stage2, stage3)
        };
        let (off, on) = (losses(false), losses(true));
        assert_eq!(off.0, on.0, "stages 1-2 train on the individual rewards either way");
        assert_ne!(off.1, on.1, "stage 3's targets pay the arrivals");
    }

    #[test]
    fn the_individual_td_term_adds_to_stage_three_loss_linearly() {
        let first_loss = |w: f64| {
            let mut run = at_stage_three(&format!("aux-{w}"), |c| c.train.individual_td_weight = w);
            run.update().unwrap();
            run.last.loss as f64
        };
        let (l0, l1, l2) = (first_loss(0.0), first_loss(1.0), first_loss(2.0));
        let individual = l1 - l0;
        assert!(individual > 1e-4, "the individual term adds a positive loss: {l0} -> {l1}");
        assert!(((l2 - l0) - 2.0 * individual).abs() < 1e-3 * l2.abs().max(1.0), "{l0} {l1} {l2}");
    }

    #[test]
    fn hindsight_stores_a_relabelled_copy_of_each_failed_one_agent_episode() {
        let failed = (1..).map(|seed| episode(1, 1, seed)).find(|e| e.hindsight().is_some()).unwrap();
        let solved = (1..).map(|seed| episode(1, 1, seed)).find(|e| e.success && !e.is_empty()).unwrap();
        for on in [false, true] {
            let mut cfg = config(&format!("hindsight-{on}"));
            cfg.train.hindsight = on;
            cfg.curriculum.stage1_episodes = 10;
            let mut run = Run::open(cfg, Start::New).unwrap();
            run.accept(failed.clone()).unwrap();
            assert_eq!(run.replay.len(), if on { 2 } else { 1 }, "hindsight {on}");
            let copy = failed.hindsight().unwrap();
            assert_eq!(run.replay.steps(), failed.len() + if on { copy.len() } else { 0 });
            run.accept(solved.clone()).unwrap();
            assert_eq!(run.replay.len(), if on { 3 } else { 2 }, "a solved episode has no copy");
            assert_eq!((run.progress.episodes, run.progress.env_steps), (2, (failed.len() + solved.len()) as u64));
        }
    }

    #[test]
    fn the_blocking_penalty_is_charged_to_stored_individual_rewards() {
        // No slack: on 8x8 worlds a path lengthened by more than 10 is rare.
        let rule = BlockingRule { slack: 0, reach: 5 };
        let counts = |e: &Episode| Blocking::default().counts(e, rule);
        let walls = (1..).map(|seed| episode(2, 3, seed)).find(|e| counts(e).iter().any(|&n| n > 0)).unwrap();
        for penalty in [0.0, 0.5] {
            let mut cfg = config(&format!("blocking-{penalty}"));
            cfg.train.blocking_penalty = penalty;
            cfg.train.blocking_slack = 0;
            let mut run = Run::open(cfg, Start::New).unwrap();
            run.accept(episode(1, 1, 1)).unwrap();
            run.accept(episode(1, 1, 2)).unwrap();
            assert_eq!(run.curriculum.stage(), 2);
            run.accept(walls.clone()).unwrap();
            let stored = run.replay.iter().last().unwrap();
            let expected: Vec<f32> =
                walls.rewards.iter().zip(counts(&walls)).map(|(r, n)| r - penalty as f32 * n as f32).collect();
            assert_eq!(stored.rewards, expected, "penalty {penalty}");
            assert_eq!(stored.team_rewards, walls.team_rewards, "the team reward is not charged");
        }
    }

    #[test]
    fn stage_hand_overs_keep_weights_and_stage_two_replay() {
        let mut run = Run::open(config("handover"), Start::New).unwrap();
        assert_eq!(run.curriculum.stage(), 1);
        assert!(!run.accept(episode(1, 1, 1)).unwrap());
        run.update().unwrap();
        let before = run.trainer.agent_safetensors().unwrap();
        assert!(run.accept(episode(1, 1, 2)).unwrap(), "second stage-1 episode ends stage 1");
        assert_eq!(run.curriculum.stage(), 2);
        assert_eq!(run.trainer.agent_safetensors().unwrap(), before, "stage 2 starts from stage 1's network");
        assert_eq!(run.replay.len(), 0, "one-agent episodes cannot feed k-agent batches");
        assert!(!run.accept(episode(1, 1, 3)).unwrap(), "late stage-1 episodes are dropped");
        assert_eq!(run.replay.len(), 0);
        for seed in 4..6 {
            assert!(!run.accept(episode(2, 3, seed)).unwrap());
        }
        run.update().unwrap();
        let before = run.trainer.agent_safetensors().unwrap();
        assert!(run.accept(episode(2, 3, 6)).unwrap(), "third stage-2 episode ends stage 2");
        assert_eq!(run.curriculum.stage(), 3);
        assert_eq!(run.replay.len(), 3, "stage 3 takes over stage 2's replay");
        assert_eq!(run.trainer.agent_safetensors().unwrap(), before, "stage 3 starts from stage 2's network");
        for stage in [1, 2] {
            let snapshot = run.dir.stage_snapshot(stage);
            assert_eq!(read_sidecar(&snapshot).unwrap().stage, stage, "stage {stage} leaves its network behind");
        }
        let snapshot = std::fs::read(run.dir.stage_snapshot(2)).unwrap();
        let saved = candle_core::safetensors::load_buffer(&snapshot, &candle_core::Device::Cpu).unwrap();
        let agent_bytes = |all: &HashMap<String, candle_core::Tensor>| {
            let mut names: Vec<_> = all.keys().filter(|n| n.starts_with("agent.")).cloned().collect();
            names.sort();
            names.iter().map(|n| all[n].flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect::<Vec<_>>()
        };
        let now: HashMap<_, _> = run.trainer.checkpoint_tensors().unwrap().into_iter().collect();
        assert_eq!(
            agent_bytes(&saved),
            agent_bytes(&now),
            "the stage-2 snapshot holds the network stage 3 starts from"
        );
        // Stage 3 trains the mixer too, on the inherited replay.
        let m0 = tensors(&run, "mixer.");
        run.update().unwrap();
        assert_ne!(tensors(&run, "mixer."), m0, "a stage-3 update moves the mixer");
        assert!(
            run.accept(episode(2, 3, 7)).is_ok() && run.replay.len() == 4,
            "stage-2 episodes still in flight are used"
        );
        // A stage snapshot resumes as a checkpoint: into stage 3, from
        // stage 2's network, with stage 2's optimizer state and a fresh one
        // for the mixer (the switch's own Adam), then it trains.
        let cfg = config("handover-resume");
        std::fs::create_dir_all(&cfg.run.out_dir).unwrap();
        for ext in ["safetensors", "json"] {
            let from = run.dir.stage_snapshot(2).with_extension(ext);
            std::fs::copy(from, checkpoint_path(&cfg.run.out_dir).with_extension(ext)).unwrap();
        }
        let mut resumed = Run::open(cfg, Start::Resume).unwrap();
        assert_eq!(resumed.curriculum.stage(), 3);
        let now: HashMap<_, _> = resumed.trainer.checkpoint_tensors().unwrap().into_iter().collect();
        assert_eq!(agent_bytes(&saved), agent_bytes(&now), "resumed from the stage-2 network");
        for seed in 8..11 {
            resumed.accept(episode(2, 3, seed)).unwrap();
        }
        resumed.update().unwrap();
    }

    #[test]
    fn the_mixer_warm_up_holds_the_agent_network_still() {
        let mut cfg = config("warmup");
        cfg.curriculum.start_stage = 3;
        cfg.train.mixer_warmup_updates = 2;
        let mut run = Run::open(cfg, Start::New).unwrap();
        for seed in 0..3 {
            run.accept(episode(3, 3, seed)).unwrap();
        }
        let agent = |run: &Run| run.trainer.agent_safetensors().unwrap();
        let mixer = |run: &Run| tensors(run, "mixer.");
        for _ in 0..2 {
            let (a0, m0) = (agent(&run), mixer(&run));
            run.update().unwrap();
            assert_eq!(agent(&run), a0, "the agent network is frozen during the warm-up");
            assert_ne!(mixer(&run), m0, "the mixer trains");
        }
        let a0 = agent(&run);
        run.update().unwrap();
        assert_ne!(agent(&run), a0, "after the warm-up both train");
    }

    #[test]
    fn lock_step_runs_repeat_exactly() {
        let run = |name: &str| {
            let mut cfg = config(name);
            cfg.run.lockstep = true;
            cfg.run.actors = 2;
            cfg.curriculum.stage3_episodes = 4;
            cfg.train.updates_per_step = 0.5;
            let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
            let bytes = std::fs::read(&summary.checkpoint).unwrap();
            (summary, bytes)
        };
        let (a, bytes_a) = run("lockstep-a");
        let (b, bytes_b) = run("lockstep-b");
        assert!(a.finished && a.stage == 3, "{a:?}");
        assert!(a.progress.updates >= 10, "the runs must train to show anything: {a:?}");
        let counters = |p: &Progress| (p.episodes, p.env_steps, p.updates, p.weights_version);
        assert_eq!(counters(&a.progress), counters(&b.progress));
        assert!(bytes_a == bytes_b, "same seed, same networks, same Adam state");
    }

    #[test]
    fn a_run_that_crashed_before_its_first_checkpoint_resumes_from_its_log_alone() {
        let mut cfg = config("log-only");
        cfg.curriculum.stage1_episodes = 10;
        let mut log = replay_log::ReplayLog::open(&RunDir::new(&cfg.run.out_dir).replay_log()).unwrap();
        let envelopes: Vec<Envelope> = (0..3)
            .map(|seq| Envelope { origin: Origin { actor: 1, incarnation: 9, seq }, episode: episode(1, 1, seq) })
            .collect();
        log.append(&envelopes.iter().collect::<Vec<_>>()).unwrap();
        drop(log);
        let refused = Run::open(cfg.clone(), Start::New).err().expect("a folder with a log holds a run").to_string();
        assert!(refused.contains("replay-log"), "{refused}");
        let mut run = Run::open(cfg, Start::Resume).unwrap();
        assert_eq!(run.progress.episodes, 0, "the log's tail waits for the loop, which pays its updates");
        let seen = run.seen_with_pending();
        assert!((0..3).all(|seq| seen[&9].contains(seq)), "a resend of a pending episode is a duplicate");
        while let Some(a) = run.next_pending() {
            run.arrive(a).unwrap();
        }
        assert_eq!(run.progress.episodes, 3, "every acknowledged episode is taken in");
        assert_eq!(run.seen, seen);
    }

    /// A checkpoint whose replay-log mark lies past this folder's log is
    /// refused, naming both (such a mark once retired the open segment); one
    /// copied into a folder with no log starts that folder's log afresh.
    #[test]
    fn a_log_mark_past_the_log_is_refused_and_a_copied_checkpoint_starts_afresh() {
        let cfg = config("mark");
        let mut run = Run::open(cfg.clone(), Start::New).unwrap();
        let mut log = replay_log::ReplayLog::open(&run.dir.replay_log()).unwrap();
        let e = Envelope { origin: Origin { actor: 1, incarnation: 4, seq: 0 }, episode: episode(1, 1, 0) };
        run.log_consumed = log.append(&[&e]).unwrap()[0];
        drop(log);
        let ckpt = run.checkpoint().unwrap();
        drop(run);
        let side = cpl_common::checkpoint::sidecar_path(&ckpt);
        let text = std::fs::read_to_string(&side).unwrap();
        let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
        json["learner"]["log_consumed"]["segment"] = 999.into();
        let weights = std::fs::read(&ckpt).unwrap();
        let sidecar: cpl_common::checkpoint::Sidecar = serde_json::from_value(json).unwrap();
        write_checkpoint(&ckpt, &weights, &sidecar).unwrap();
        let err = Run::open(cfg.clone(), Start::Resume).err().expect("refused").to_string();
        assert!(err.contains("segment 999") && err.contains("past its end (segment 1"), "{err}");
        // The same checkpoint alone in a new folder resumes, its log afresh.
        let mut fresh = cfg.clone();
        fresh.run.out_dir = cfg.run.out_dir.with_extension("copied");
        let _ = std::fs::remove_dir_all(&fresh.run.out_dir);
        write_checkpoint(&RunDir::new(&fresh.run.out_dir).checkpoint(), &weights, &sidecar).unwrap();
        let run = Run::open(fresh, Start::Resume).unwrap();
        assert_eq!(run.log_consumed, LogMark::default());
    }

    #[test]
    fn a_checkpoint_resumes_exactly() {
        let cfg = config("resume");
        let mut run = Run::open(cfg.clone(), Start::New).unwrap();
        for seed in 0..2 {
            run.accept(episode(1, 1, seed)).unwrap();
        }
        for seed in 2..4 {
            run.accept(episode(2, 3, seed)).unwrap();
        }
        for _ in 0..3 {
            run.update().unwrap();
        }
        run.checkpoint().unwrap();
        let saved = run.trainer.checkpoint_tensors().unwrap();
        let replay: Vec<_> = run.replay.iter().cloned().collect();
        let (episodes, curriculum) = (run.progress.episodes, run.curriculum.clone());
        // The folder is one open run's at a time: the resume goes on in a copy.
        let err = Run::open(cfg.clone(), Start::Resume).err().expect("a second opening is refused").to_string();
        assert!(err.contains("in use by another learner") && err.contains(&format!("pid {}", std::process::id())), "{err}");
        let mut copy = cfg.clone();
        copy.run.out_dir = cfg.run.out_dir.with_extension("copy");
        let _ = std::fs::remove_dir_all(&copy.run.out_dir);
        let status = std::process::Command::new("cp").arg("-r").arg(&cfg.run.out_dir).arg(&copy.run.out_dir).status();
        assert!(status.unwrap().success());
        let back = Run::open(copy, Start::Resume).unwrap();
        assert_eq!(back.progress.updates, 3);
        assert!(replay.len() == 2 && back.replay.iter().eq(replay.iter()), "the replay comes back, in order");
        assert_eq!(back.progress.episodes, episodes);
        assert_eq!(back.curriculum, curriculum);
        let restored = back.trainer.checkpoint_tensors().unwrap();
        assert_eq!(saved.len(), restored.len());
        let mut compared = std::collections::BTreeSet::new();
        for ((na, a), (nb, b)) in saved.iter().zip(&restored) {
            assert_eq!(na, nb);
            assert_eq!(a.dtype(), b.dtype(), "{na}");
            // Every dtype as f64 (Adam's step counter is an integer), so no
            // tensor compares as "unreadable == unreadable".
            let values = |t: &candle_core::Tensor| {
                t.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap().to_vec1::<f64>().unwrap()
            };
            assert_eq!(values(a), values(b), "{na}");
            compared.insert(format!("{:?}", a.dtype()));
        }
        assert!(compared.len() >= 2, "floats and the integer step were both compared: {compared:?}");
        // And the next update is the one the uninterrupted run makes.
        let mut back = back;
        run.update().unwrap();
        back.update().unwrap();
        let agent = |r: &Run| {
            let t = r.trainer.checkpoint_tensors().unwrap();
            t.into_iter().filter(|(n, _)| n.starts_with("agent")).map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect::<Vec<_>>()
        };
        assert_eq!(agent(&back), agent(&run), "one update after the resume, bit for bit");
        drop((run, back));
        // Without --resume the folder is refused, saying how to go on; with
        // --fresh it starts over.
        let refused = Run::open(cfg.clone(), Start::New).err().expect("a used folder is refused").to_string();
        assert!(refused.contains("already holds a run") && refused.contains("--resume") && refused.contains("--fresh"), "{refused}");
        let over = Run::open(cfg.clone(), Start::Over).unwrap();
        assert_eq!(over.progress.updates, 0);
        assert!(!over.dir.checkpoint().exists() && !over.dir.curve().exists(), "the old run's files are gone");
    }
}
