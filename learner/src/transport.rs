//! The learner's side of a transport, and the in-process channel: the
//! reference transport the tests use and the embedded default runs on.
//!
//! Episodes travel through a bounded queue, so actors wait when the learner
//! is behind (the samples-per-insert limiter in `train` relies on this);
//! weights are a latest-wins slot, since an actor only ever wants the newest.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use cpl_actor::transport::{ActorLink, LinkError, Weights};
use cpl_common::episode::Episode;

/// The learner's end of a transport.
pub trait LearnerLink: Send {
    /// The next episode, waiting up to `timeout`; `None` if none came.
    fn recv(&mut self, timeout: Duration) -> Option<Episode>;
    /// Makes `weights` the newest for every actor.
    fn publish(&mut self, weights: Weights);
    /// Asks every actor to stop.
    fn stop(&mut self);
}

/// How often a waiting actor looks at the stop flag.
const POLL: Duration = Duration::from_millis(20);

struct Shared {
    weights: Mutex<Option<Arc<Weights>>>,
    fresh: Condvar,
    stop: AtomicBool,
}

pub struct InProcessLearner {
    episodes: Receiver<Episode>,
    sender: SyncSender<Episode>,
    shared: Arc<Shared>,
}

pub struct InProcessActor {
    episodes: SyncSender<Episode>,
    shared: Arc<Shared>,
}

/// A channel whose episode queue holds `capacity` episodes.
pub fn in_process(capacity: usize) -> InProcessLearner {
    let (sender, episodes) = sync_channel(capacity);
    let shared = Arc::new(Shared { weights: Mutex::new(None), fresh: Condvar::new(), stop: AtomicBool::new(false) });
    InProcessLearner { episodes, sender, shared }
}

impl InProcessLearner {
    /// A new actor end.
    pub fn actor(&self) -> InProcessActor {
        InProcessActor { episodes: self.sender.clone(), shared: self.shared.clone() }
    }
}

impl LearnerLink for InProcessLearner {
    fn recv(&mut self, timeout: Duration) -> Option<Episode> {
        self.episodes.recv_timeout(timeout).ok()
    }

    fn publish(&mut self, weights: Weights) {
        *self.shared.weights.lock().expect("weights lock") = Some(Arc::new(weights));
        self.shared.fresh.notify_all();
    }

    fn stop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.fresh.notify_all();
    }
}

impl ActorLink for InProcessActor {
    fn send_episode(&mut self, mut episode: Episode) -> Result<(), LinkError> {
        loop {
            if self.should_stop() {
                return Err(LinkError::Closed("stopping".into()));
            }
            match self.episodes.try_send(episode) {
                Ok(()) => return Ok(()),
                Err(TrySendError::Full(e)) => {
                    episode = e;
                    std::thread::sleep(POLL / 4);
                }
                Err(TrySendError::Disconnected(_)) => return Err(LinkError::Closed("queue closed".into())),
            }
        }
    }

    fn latest_weights(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError> {
        let mut slot = self.shared.weights.lock().expect("weights lock");
        loop {
            if self.should_stop() {
                return Err(LinkError::Closed("stopping".into()));
            }
            match (&*slot, have) {
                (Some(w), Some(v)) if w.version <= v => return Ok(None),
                (Some(w), _) => return Ok(Some(w.clone())),
                (None, Some(_)) => return Ok(None),
                (None, None) => slot = self.shared.fresh.wait_timeout(slot, POLL).expect("weights lock").0,
            }
        }
    }

    fn should_stop(&self) -> bool {
        self.shared.stop.load(Ordering::SeqCst)
    }
}
