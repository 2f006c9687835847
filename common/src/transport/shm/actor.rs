//! The actor's end: [`ShmActor`] is what the actor's loop holds; the
//! [`Link`] thread does the talking.

use std::sync::atomic::{AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use super::link::Link;
use super::{Names, Wake, actor_node_name, create_node, ring, wake_service};
use crate::codec;
use crate::episode::Episode;
use crate::transport::in_process::WeightsSlot;
use crate::transport::spool::{Spool, SpoolCounts};
use crate::transport::{Envelope, EpisodeSink, JoinReply, JoinRequest, LinkError, Shutdown, Weights, WeightsSource};

#[derive(Clone, Debug)]
pub struct ShmActorConfig {
    /// The run to join; part of every service name.
    pub run: String,
    /// Unanswered episodes kept for resending; `send` waits while full.
    pub spool_capacity: usize,
    /// How often the actor says it is alive (at most 1 s).
    pub heartbeat: Duration,
    /// A join or heartbeat unanswered this long means the learner is lost.
    pub learner_timeout: Duration,
    /// The executable to start as a probe of the run's services before this
    /// actor maps any ([`probe_and_repair`](super::probe_and_repair));
    /// `None` skips the probe.
    pub probe: Option<std::path::PathBuf>,
}

impl ShmActorConfig {
    pub fn new(run: impl Into<String>) -> ShmActorConfig {
        ShmActorConfig {
            run: run.into(),
            spool_capacity: 32,
            heartbeat: Duration::from_millis(500),
            learner_timeout: Duration::from_secs(3),
            probe: None,
        }
    }
}

/// What the actor's loop and the link thread share.
pub(super) struct Shared {
    pub(super) spool: Spool,
    pub(super) weights: Arc<WeightsSlot>,
    pub(super) playing: AtomicU64,
    /// Why the link gave up for good (a refusal at rejoin).
    pub(super) fatal: Mutex<Option<LinkError>>,
    /// Joins after the first: how often the learner was lost.
    pub(super) rejoins: AtomicU64,
    /// The id of the latest join (a restarted learner may assign another).
    pub(super) actor: AtomicU32,
    /// The latest learner's episode limit.
    pub(super) max_episode_bytes: AtomicUsize,
}

/// An actor joined to a learner over shared memory.
pub struct ShmActor {
    shared: Arc<Shared>,
    outbox: Sender<Envelope>,
    shutdown: Shutdown,
    stop: Shutdown,
    /// Wakes the link thread (an episode to send, the stop).
    wake: Wake,
    reply: JoinReply,
    thread: Option<JoinHandle<()>>,
}

impl ShmActor {
    /// Joins the learner of `cfg.run`, waiting (with backoff) while there is
    /// none, until joined, refused, or `shutdown`.
    pub fn connect(mut cfg: ShmActorConfig, request: JoinRequest, shutdown: Shutdown) -> Result<ShmActor, LinkError> {
        // The learner counts on a heartbeat at least every second.
        cfg.heartbeat = cfg.heartbeat.min(Duration::from_secs(1));
        let names = Names::new(&cfg.run).map_err(|e| LinkError::Refused(e.to_string()))?;
        let shared = Arc::new(Shared {
            spool: Spool::new(cfg.spool_capacity, request.incarnation),
            weights: WeightsSlot::new(),
            playing: AtomicU64::new(0),
            fatal: Mutex::new(None),
            rejoins: AtomicU64::new(0),
            actor: AtomicU32::new(0),
            max_episode_bytes: AtomicUsize::new(0),
        });
        let closed = |e: super::ShmError| LinkError::Closed(e.to_string());
        if let Some(exe) = &cfg.probe {
            // Before the node: creating it cleans up dead nodes, which maps
            // the services they used.
            super::probe_and_repair(exe, &cfg.run).map_err(closed)?;
        }
        let node = create_node(&names, &actor_node_name(request.incarnation)).map_err(closed)?;
        // Rung by the learner (its answers, broadcasts) and by this process.
        let wake_name = names.actor_wake(request.incarnation).map_err(closed)?;
        let wake_service = wake_service(&node, &names, &wake_name, 4).map_err(closed)?;
        let listener = wake_service
            .listener_builder()
            .create()
            .map_err(|e| LinkError::Closed(format!("shm: wake-up listener not created: {e:?}")))?;
        let wake: Wake = Arc::new(
            wake_service
                .notifier_builder()
                .create()
                .map_err(|e| LinkError::Closed(format!("shm: wake-up notifier not created: {e:?}")))?,
        );
        let stop = Shutdown::new();
        let (outbox, inbox) = mpsc::channel();
        let (joined_tx, joined_rx) = mpsc::channel();
        let link = Link {
            cfg,
            names,
            request,
            shared: shared.clone(),
            inbox,
            shutdown: shutdown.clone(),
            stop: stop.clone(),
            buf: Vec::new(),
            listener,
        };
        let thread = std::thread::Builder::new()
            .name("shm-actor".into())
            .spawn(move || {
                // The service outlives the session's ports; the node, all.
                let _service = wake_service;
                link.run(node, joined_tx)
            })
            .map_err(|e| LinkError::Closed(format!("could not start the shm link thread: {e}")))?;
        match joined_rx.recv() {
            Ok(Ok(joined)) => {
                Ok(ShmActor { shared, outbox, shutdown, stop, wake, reply: joined.reply, thread: Some(thread) })
            }
            // The link thread has ended (refused, or stopped before joining).
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(e)
            }
            Err(_) => {
                let _ = thread.join();
                Err(LinkError::Shutdown)
            }
        }
    }

    /// The learner's answer to the first join (see [`ShmActor::actor`] for
    /// the id after a rejoin).
    pub fn reply(&self) -> &JoinReply {
        &self.reply
    }

    pub fn counts(&self) -> SpoolCounts {
        self.shared.spool.counts()
    }

    /// The id the learner gave at the latest (re)join.
    pub fn actor(&self) -> u32 {
        self.shared.actor.load(Ordering::Relaxed)
    }

    /// How often the link rejoined a learner after losing one.
    pub fn rejoins(&self) -> u64 {
        self.shared.rejoins.load(Ordering::Relaxed)
    }

    fn fatal(&self) -> Option<LinkError> {
        self.shared.fatal.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

impl EpisodeSink for ShmActor {
    fn send(&mut self, episode: Episode) -> Result<(), LinkError> {
        if let Some(e) = self.fatal() {
            return Err(e);
        }
        let len = Envelope::HEADER + codec::encoded_len(&episode);
        let max = self.shared.max_episode_bytes.load(Ordering::Relaxed);
        if len > max {
            return Err(LinkError::Refused(format!(
                "episode of {len} bytes is over the learner's shm limit of {max} bytes"
            )));
        }
        let envelope = self.shared.spool.push(episode, &self.shutdown)?;
        self.outbox.send(envelope).map_err(|_| LinkError::Closed("the shm link thread has ended".into()))?;
        ring(&self.wake);
        Ok(())
    }

    fn flush(&mut self, timeout: Duration) -> usize {
        self.shared.spool.wait_empty(timeout)
    }

    fn playing(&mut self, version: u64) {
        self.shared.playing.store(version, Ordering::Relaxed);
    }
}

impl WeightsSource for ShmActor {
    fn latest(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError> {
        if let Some(e) = self.fatal() {
            return Err(e);
        }
        self.shared.weights.latest(have, &self.shutdown)
    }
}

impl Drop for ShmActor {
    fn drop(&mut self) {
        self.stop.trigger();
        ring(&self.wake);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
