//! The in-process transport: the actor's sink calls the learner's
//! [`Ingest`] directly, and weights sit in a latest-wins slot. The
//! reference every other transport is measured against, and what the
//! tests and `transport = "in_process"` run on.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use super::{
    EpisodeSink, Ingest, JoinReply, JoinRequest, LinkError, Shutdown, TransportKind, Verdict, Weights,
    WeightsPublisher, WeightsSource,
};
use crate::episode::Episode;

const WAKE: Duration = Duration::from_millis(100);

/// The newest weights, shared by a publisher and its actors.
#[derive(Default)]
pub struct WeightsSlot {
    weights: Mutex<Option<Arc<Weights>>>,
    fresh: Condvar,
}

impl WeightsSlot {
    pub fn new() -> Arc<WeightsSlot> {
        Arc::new(WeightsSlot::default())
    }

    pub fn set(&self, w: Arc<Weights>) {
        *self.weights.lock().unwrap_or_else(|e| e.into_inner()) = Some(w);
        self.fresh.notify_all();
    }

    pub fn get(&self) -> Option<Arc<Weights>> {
        self.weights.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// [`WeightsSource::latest`] over this slot.
    pub fn latest(&self, have: Option<u64>, shutdown: &Shutdown) -> Result<Option<Arc<Weights>>, LinkError> {
        let mut slot = self.weights.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if shutdown.is_triggered() {
                return Err(LinkError::Shutdown);
            }
            match (&*slot, have) {
                (Some(w), Some(v)) if w.version <= v => return Ok(None),
                (Some(w), _) => return Ok(Some(w.clone())),
                (None, Some(_)) => return Ok(None),
                (None, None) => slot = self.fresh.wait_timeout(slot, WAKE).unwrap_or_else(|e| e.into_inner()).0,
            }
        }
    }
}

/// The learner's end: publishes into the slot its actors read.
pub struct InProcessPublisher {
    slot: Arc<WeightsSlot>,
}

impl InProcessPublisher {
    pub fn new(slot: Arc<WeightsSlot>) -> InProcessPublisher {
        InProcessPublisher { slot }
    }
}

impl WeightsPublisher for InProcessPublisher {
    fn publish(&mut self, weights: Arc<Weights>) -> Result<(), LinkError> {
        self.slot.set(weights);
        Ok(())
    }
}

/// An actor's end, joined to the learner's ingest in this process.
pub struct InProcessActor {
    ingest: Arc<dyn Ingest>,
    slot: Arc<WeightsSlot>,
    shutdown: Shutdown,
    reply: JoinReply,
    incarnation: u64,
    seq: u64,
}

impl InProcessActor {
    /// Joins `ingest` as `request` says.
    pub fn join(
        ingest: Arc<dyn Ingest>,
        slot: Arc<WeightsSlot>,
        request: &JoinRequest,
        shutdown: Shutdown,
    ) -> Result<InProcessActor, LinkError> {
        let reply = ingest.join(request, TransportKind::InProcess).map_err(|e| LinkError::Refused(e.to_string()))?;
        Ok(InProcessActor { ingest, slot, shutdown, reply, incarnation: request.incarnation, seq: 0 })
    }

    pub fn reply(&self) -> &JoinReply {
        &self.reply
    }
}

impl EpisodeSink for InProcessActor {
    fn send(&mut self, episode: Episode) -> Result<(), LinkError> {
        if self.shutdown.is_triggered() {
            return Err(LinkError::Shutdown);
        }
        let origin = super::Origin { actor: self.reply.actor, incarnation: self.incarnation, seq: self.seq };
        self.seq += 1;
        // The verdict is final either way; the ingest counts refusals.
        let verdicts = self.ingest.submit(TransportKind::InProcess, vec![super::Envelope { origin, episode }]);
        match verdicts.first() {
            Some(Verdict::Rejected { reason, detail }) if reason.is_fault() => {
                Err(LinkError::Refused(format!("{}: {detail}", reason.name())))
            }
            Some(Verdict::Retry(why)) => Err(LinkError::Closed(why.clone())),
            _ => Ok(()),
        }
    }

    fn flush(&mut self, _timeout: Duration) -> usize {
        0
    }

    fn playing(&mut self, version: u64) {
        self.ingest.heartbeat(self.reply.actor, version);
    }
}

impl WeightsSource for InProcessActor {
    fn latest(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError> {
        self.slot.latest(have, &self.shutdown)
    }
}

impl Drop for InProcessActor {
    fn drop(&mut self) {
        self.ingest.left(self.reply.actor);
    }
}
