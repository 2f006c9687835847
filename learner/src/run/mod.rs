//! The run in progress, everything the loop mutates: its intake (the
//! stage filter, the blocking penalty, hindsight copies, stage switches),
//! its updates and the weights it broadcasts. Opening or resuming it is
//! `open`, writing its checkpoint `checkpoint`; the loop that drives it is
//! [`crate::train`], and no episode reaches it without passing the
//! ingest's gate ([`IngestRules::judge`]).

mod checkpoint;
mod open;
#[cfg(test)]
pub(crate) mod tests;

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use cpl_common::AgentIndex;
use cpl_common::Rng;
use cpl_common::blocking::{Blocking, BlockingRule};
use cpl_common::checkpoint::write_atomic;
use cpl_common::transport::{Arrival, LogMark, Weights};

pub use checkpoint::{checkpoint_path, stage_snapshot_path};
pub use open::Start;

use crate::config::TrainConfig;
use crate::curriculum::Curriculum;
use crate::ingest::{IngestRules, Judging, Seen};
use crate::replay::{Batch, Replay, SampleSpec};
use crate::run_dir::{CurveRow, Progress, RunDir};
use crate::sources::ActingStart;
use crate::trainer::{Trainer, UpdateStats};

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
    /// The gate's rules, for the log's tail (see [`Run::next_pending`]).
    rules: IngestRules,
    pub(crate) curriculum: Curriculum,
    replay: Replay,
    pub(crate) progress: Progress,
    /// How far the loop has read the replay log.
    pub(crate) log_consumed: LogMark,
    /// Accepted sequence numbers per actor incarnation, of the episodes
    /// taken in (what a checkpoint records).
    pub(crate) seen: Seen,
    /// Logged episodes a resume found after the checkpoint's log mark, in
    /// log order: taken in before anything new (see [`Run::next_pending`]).
    pending: VecDeque<Arrival>,
    batch: Batch,
    pub(crate) last: UpdateStats,
    /// The latest episodes of the stage: success, length, CA.
    recent: VecDeque<(bool, usize, usize)>,
    /// Scratch of `train.blocking_penalty`, and the (step, agent) rewards
    /// it charged and the episodes it looked at in this invocation.
    blocking: Blocking,
    pub(crate) charged: (u64, u64),
    curve: String,
    started: Instant,
    seconds_before: f64,
}

impl Run {
    fn agents(&self) -> usize {
        if self.curriculum.stage() == 1 { 1 } else { self.cfg.env.agents }
    }

    pub(crate) fn weights(&mut self) -> Result<Weights> {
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
    /// before any new arrival, so the log mark only moves forward. Each
    /// passes the ingest's gate as it is taken back, judged as
    /// [`Judging::Logged`]: it passed the whole judge when it was accepted.
    pub(crate) fn next_pending(&mut self) -> Option<Arrival> {
        while let Some(a) = self.pending.pop_front() {
            let Some(refused) = self.rules.judge(&a.envelope.episode, self.progress.weights_version, Judging::Logged, |_| {})
            else {
                return Some(a);
            };
            // Read all the same: the log mark moves past it.
            if let Some(mark) = a.logged {
                self.log_consumed = self.log_consumed.max(mark);
            }
            tracing::warn!(verdict = ?refused, "dropping an invalid episode from the replay log");
        }
        None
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

    /// Takes in an arrival that passed the gate (the ingest's judge and
    /// its deduplication, the lock-step judge, or [`Run::next_pending`]'s);
    /// true if the stage changed.
    pub(crate) fn arrive(&mut self, a: Arrival) -> Result<bool> {
        if let Some(mark) = a.logged {
            self.log_consumed = self.log_consumed.max(mark);
        }
        let o = a.envelope.origin;
        self.seen.entry(o.incarnation).or_default().insert(o.seq);
        self.accept(a.envelope.episode)
    }

    /// Takes a judged episode in; true if the stage changed.
    pub(crate) fn accept(&mut self, mut ep: cpl_common::episode::Episode) -> Result<bool> {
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
    pub(crate) fn stage_progress(&self) -> (u8, u64, u64) {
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
        let row = CurveRow {
            episodes: self.progress.episodes,
            stage: self.curriculum.stage(),
            updates: self.progress.updates,
            env_steps: self.progress.env_steps,
            success_rate: self.success_rate(),
            mean_len: self.recent_mean(|r| r.1),
            loss: self.last.loss,
            q_mean: self.last.q_mean,
            seconds: self.seconds(),
            collisions: self.recent_mean(|r| r.2),
        };
        self.curve.push_str(&row.line());
    }

    pub(crate) fn seconds(&self) -> f64 {
        self.seconds_before + self.started.elapsed().as_secs_f64()
    }

    /// Updates the loop owes to keep `updates_per_step` updates per step.
    pub(crate) fn owed(&self) -> bool {
        self.replay.steps() >= self.cfg.replay.warmup_steps
            && (self.progress.updates as f64) < self.cfg.train.updates_per_step * self.progress.env_steps as f64
    }

    pub(crate) fn update(&mut self) -> Result<()> {
        let stage = self.curriculum.stage();
        let spec = SampleSpec {
            batch: if stage == 1 { self.cfg.replay.batch } else { self.cfg.replay.team_batch },
            burn_in: self.cfg.replay.burn_in,
            seq_len: self.cfg.replay.seq_len,
            index: if stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot },
            layout: self.cfg.obs_layout(),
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

    /// What the acting side starts from.
    pub(crate) fn acting_start(&self) -> ActingStart<'_> {
        ActingStart {
            cfg: &self.cfg,
            episodes: self.progress.episodes,
            seen: self.seen_with_pending(),
            acknowledged: self.progress.acknowledged,
            log_dir: self.dir.replay_log(),
            stats: self.loop_stats(),
        }
    }
}
