//! The run's stats, as the `Stats` service reports them: the loop's
//! counters (published by the loop as it goes) merged with the ingest's
//! books (transports, lag, rejections, actors).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use cpl_common::transport::stats::{StatsSnapshot, StatsSource};

use crate::ingest::LearnerIngest;

/// What the training loop knows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoopStats {
    pub stage: u8,
    pub finished: bool,
    pub episodes: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub run_seconds: f64,
    pub success_rate: f64,
    pub success_window: u64,
    pub loss: f64,
    pub q_mean: f64,
    pub replay_episodes: u64,
    pub replay_bytes: u64,
    pub weights_version: u64,
}

/// The learner's [`StatsSource`].
pub struct LiveStats {
    run: String,
    ingest: Option<Arc<LearnerIngest>>,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    now: LoopStats,
    /// (when, updates) over the last ten seconds, for updates/s.
    history: VecDeque<(Instant, u64)>,
}

impl LiveStats {
    pub fn new(run: String, ingest: Option<Arc<LearnerIngest>>) -> Arc<LiveStats> {
        Arc::new(LiveStats { run, ingest, state: Mutex::new(State::default()) })
    }

    /// The loop's latest counters.
    pub fn set(&self, stats: LoopStats) {
        let now = Instant::now();
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if s.history.back().is_none_or(|(t, _)| now.duration_since(*t).as_millis() >= 200) {
            s.history.push_back((now, stats.updates));
        }
        while s.history.len() > 2 && s.history.front().is_some_and(|(t, _)| now.duration_since(*t).as_secs() > 10) {
            s.history.pop_front();
        }
        s.now = stats;
    }
}

impl StatsSource for LiveStats {
    fn snapshot(&self) -> StatsSnapshot {
        let (now, updates_per_sec) = {
            let s = self.state.lock().unwrap_or_else(|e| e.into_inner());
            let rate = match (s.history.front(), s.history.back()) {
                (Some((t0, u0)), Some((t1, u1))) if t1 > t0 => (u1 - u0) as f64 / t1.duration_since(*t0).as_secs_f64(),
                _ => 0.0,
            };
            (s.now.clone(), rate)
        };
        let books = self.ingest.as_ref().map(|i| i.books()).unwrap_or_default();
        StatsSnapshot {
            run: self.run.clone(),
            stage: now.stage,
            finished: now.finished,
            episodes: now.episodes,
            env_steps: now.env_steps,
            updates: now.updates,
            updates_per_sec,
            run_seconds: now.run_seconds,
            success_rate: now.success_rate,
            success_window: now.success_window,
            loss: now.loss,
            q_mean: now.q_mean,
            replay_episodes: now.replay_episodes,
            replay_bytes: now.replay_bytes,
            weights_version: now.weights_version,
            transports: books.transports,
            policy_lag: books.lag,
            rejected: books.rejected,
            actors: books.actors,
        }
    }
}
