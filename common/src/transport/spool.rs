//! The actor's spool: episodes sent but not yet answered, kept so a
//! reconnect can send them again (DESIGN invariant 5). Bounded, so an
//! actor whose learner is away or behind stops playing instead of growing
//! a queue.

use std::collections::BTreeMap;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use super::{Envelope, LinkError, Origin, Shutdown, Verdict};
use crate::episode::Episode;

/// How long a waiting thread sleeps between looks at the shutdown signal.
const WAKE: Duration = Duration::from_millis(100);

pub struct Spool {
    capacity: usize,
    state: Mutex<State>,
    changed: Condvar,
}

struct State {
    actor: u32,
    incarnation: u64,
    next_seq: u64,
    waiting: BTreeMap<u64, Envelope>,
    /// Sequence numbers handed out but not yet in `waiting` are impossible:
    /// stamping and spooling happen under one lock.
    rejected: u64,
}

/// Counters of what the learner answered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SpoolCounts {
    pub waiting: usize,
    pub sent: u64,
    pub rejected: u64,
}

impl Spool {
    /// A spool holding at most `capacity` (at least 1) unanswered episodes.
    pub fn new(capacity: usize, incarnation: u64) -> Spool {
        Spool {
            capacity: capacity.max(1),
            state: Mutex::new(State { actor: 0, incarnation, next_seq: 0, waiting: BTreeMap::new(), rejected: 0 }),
            changed: Condvar::new(),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The id the learner gave at (re)join; later stamps carry it, and the
    /// spooled episodes are re-stamped with it.
    pub fn set_actor(&self, actor: u32) {
        let mut s = self.lock();
        s.actor = actor;
        for e in s.waiting.values_mut() {
            e.origin.actor = actor;
        }
    }

    /// Stamps `episode` with the next sequence number and keeps it; waits
    /// while the spool is full. Returns the stamped envelope to send.
    pub fn push(&self, episode: Episode, shutdown: &Shutdown) -> Result<Envelope, LinkError> {
        let mut s = self.lock();
        while s.waiting.len() >= self.capacity {
            if shutdown.is_triggered() {
                return Err(LinkError::Shutdown);
            }
            s = self.changed.wait_timeout(s, WAKE).unwrap_or_else(|e| e.into_inner()).0;
        }
        let origin = Origin { actor: s.actor, incarnation: s.incarnation, seq: s.next_seq };
        s.next_seq += 1;
        let envelope = Envelope { origin, episode };
        s.waiting.insert(origin.seq, envelope.clone());
        Ok(envelope)
    }

    /// Records the learner's answer for `seq`; false if it was not waiting
    /// (an answer to a resend already answered). A [`Verdict::Retry`]
    /// keeps the episode for the next connection.
    pub fn settle(&self, seq: u64, verdict: &Verdict) -> bool {
        let mut s = self.lock();
        if matches!(verdict, Verdict::Retry(_)) {
            return s.waiting.contains_key(&seq);
        }
        let known = s.waiting.remove(&seq).is_some();
        if known && matches!(verdict, Verdict::Rejected { reason, .. } if reason.is_fault()) {
            s.rejected += 1;
        }
        self.changed.notify_all();
        known
    }

    /// Everything still unanswered, oldest first: what a reconnect resends.
    pub fn unanswered(&self) -> Vec<Envelope> {
        self.lock().waiting.values().cloned().collect()
    }

    pub fn counts(&self) -> SpoolCounts {
        let s = self.lock();
        SpoolCounts { waiting: s.waiting.len(), sent: s.next_seq, rejected: s.rejected }
    }

    /// Waits until nothing is unanswered, up to `timeout`; returns how many
    /// still are.
    pub fn wait_empty(&self, timeout: Duration) -> usize {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        while !s.waiting.is_empty() {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            s = self.changed.wait_timeout(s, (deadline - now).min(WAKE)).unwrap_or_else(|e| e.into_inner()).0;
        }
        s.waiting.len()
    }
}
