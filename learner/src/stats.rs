//! The run's stats, as the `Stats` service reports them: the loop's
//! counters (published by the loop as it goes) merged with the ingest's
//! books (transports, lag, rejections, actors).

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use cpl_common::transport::stats::{StatsSnapshot, StatsSource};

use crate::ingest::LearnerIngest;

/// The learner's [`StatsSource`].
pub struct LiveStats {
    run: String,
    ingest: Option<Arc<LearnerIngest>>,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    /// The loop's part of the snapshot.
    now: StatsSnapshot,
    /// (when, updates) over the last ten seconds, for updates/s.
    history: VecDeque<(Instant, u64)>,
}

impl LiveStats {
    pub fn new(run: String, ingest: Option<Arc<LearnerIngest>>) -> Arc<LiveStats> {
        Arc::new(LiveStats { run, ingest, state: Mutex::new(State::default()) })
    }

    /// The loop's latest counters: the fields of `stats` the loop knows
    /// (everything but the run name, updates/s and the ingest's books).
    pub fn set(&self, stats: StatsSnapshot) {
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
        let mut snapshot = {
            let s = self.state.lock().unwrap_or_else(|e| e.into_inner());
            let rate = match (s.history.front(), s.history.back()) {
                (Some((t0, u0)), Some((t1, u1))) if t1 > t0 => (u1 - u0) as f64 / t1.duration_since(*t0).as_secs_f64(),
                _ => 0.0,
            };
            StatsSnapshot { updates_per_sec: rate, ..s.now.clone() }
        };
        snapshot.run = self.run.clone();
        if let Some(ingest) = &self.ingest {
            snapshot.acknowledged = ingest.acknowledged();
        }
        if let Some(books) = self.ingest.as_ref().map(|i| i.books()) {
            snapshot.transports = books.transports;
            snapshot.policy_lag = books.lag;
            snapshot.rejected = books.rejected;
            snapshot.actors = books.actors;
        }
        snapshot
    }
}
