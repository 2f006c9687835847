//! The actor's link thread: owns the iceoryx2 node and ports (they are
//! not `Send`), sends what the actor's loop spooled, settles verdicts,
//! heartbeats, receives weights, and reconnects when the learner is lost.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, Sender, TryRecvError};
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use super::actor::{Shared, ShmActorConfig};
use super::wire::{self, Heartbeat, Joined};
use super::{Names, Svc, WAIT, Wake, ring, scan_nodes, wake_notifier};
use crate::transport::{Envelope, JoinRequest, LinkError, Shutdown, Verdict};

const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

type Cli = Client<Svc, [u8], (), [u8], ()>;
type Pending = PendingResponse<Svc, [u8], (), [u8], ()>;
type ReqRes = ReqResFactory<Svc, [u8], (), [u8], ()>;

/// How a session with one learner ended.
enum Ended {
    Stopped,
    /// No learner to talk to (yet): retry with growing backoff.
    NoLearner(String),
    /// The learner was there and went away: reconnect.
    Lost(String),
    /// The learner said no: give up.
    Refused(String),
}

/// The ports of one session. Field order is drop order.
struct Ports {
    join: Cli,
    episodes: Cli,
    heartbeat: Cli,
    weights: Subscriber<Svc, [u8], ()>,
    /// Rung after every request sent.
    learner: Wake,
    _services: (ReqRes, ReqRes, ReqRes, PubSubFactory<Svc, [u8], ()>),
}

/// The link thread: one per actor, living as long as the [`ShmActor`](super::ShmActor).
pub(super) struct Link {
    pub(super) cfg: ShmActorConfig,
    pub(super) names: Names,
    pub(super) request: JoinRequest,
    pub(super) shared: Arc<Shared>,
    pub(super) inbox: Receiver<Envelope>,
    pub(super) shutdown: Shutdown,
    pub(super) stop: Shutdown,
    pub(super) buf: Vec<u8>,
    /// This actor's wake-up events: the learner rings it after answering
    /// and after a broadcast, the actor's loop after spooling an episode,
    /// the drop after `stop`.
    pub(super) listener: Listener<Svc>,
}

impl Link {
    fn stopped(&self) -> bool {
        self.stop.is_triggered() || self.shutdown.is_triggered()
    }

    /// Sleeps up to `d`; true if told to stop meanwhile.
    fn pause(&self, d: Duration) -> bool {
        let end = Instant::now() + d;
        loop {
            if self.stopped() {
                return true;
            }
            let now = Instant::now();
            if now >= end {
                return false;
            }
            self.stop.wait_timeout((end - now).min(Duration::from_millis(50)));
        }
    }

    /// Waits up to `d` for a wake-up (an answer, weights, an episode to
    /// send, the stop).
    fn wait(&self, d: Duration) {
        if let Err(e) = self.listener.timed_wait(|_| {}, d) {
            tracing::warn!("shm: waiting for events failed: {e:?}");
            self.stop.wait_timeout(d);
        }
    }

    pub(super) fn run(mut self, node: Node<Svc>, joined: Sender<Result<Joined, LinkError>>) {
        let mut first = Some(joined);
        let mut backoff = BACKOFF_MIN;
        // Since when there has been no learner, and when that was last said.
        let mut waiting_since: Option<(Instant, Instant)> = None;
        loop {
            let ended = self.session(&node, &mut first);
            match ended {
                Ended::Stopped => break,
                Ended::Refused(why) => {
                    tracing::error!("shm: the learner of run {} refused actor: {why}", self.cfg.run);
                    let e = LinkError::Refused(why);
                    match first.take() {
                        Some(tx) => {
                            let _ = tx.send(Err(e));
                        }
                        None => *self.shared.fatal.lock().unwrap_or_else(|p| p.into_inner()) = Some(e),
                    }
                    break;
                }
                Ended::NoLearner(why) => {
                    // Said at once and then every 10 s: a typo in the run's
                    // name must not look like a learner that is slow to start.
                    if waiting_since.is_none_or(|(_, said): (Instant, Instant)| said.elapsed() >= Duration::from_secs(10)) {
                        let since = waiting_since.map_or(Instant::now(), |(t, _)| t);
                        tracing::info!(
                            "shm: no learner serves run {:?} yet ({why}); waiting ({:.0} s so far)",
                            self.cfg.run,
                            since.elapsed().as_secs_f64()
                        );
                        waiting_since = Some((since, Instant::now()));
                    }
                    backoff = (backoff * 2).min(BACKOFF_MAX);
                }
                Ended::Lost(why) => {
                    waiting_since = None;
                    tracing::warn!("shm: lost the learner of run {}: {why}; reconnecting", self.cfg.run);
                    backoff = BACKOFF_MIN;
                }
            }
            if self.pause(backoff) {
                break;
            }
        }
        // Dropping `first` unanswered tells `connect` we were stopped.
    }

    fn open(&self, node: &Node<Svc>) -> Result<Ports, Ended> {
        let rr = |name: &ServiceName| {
            node.service_builder(name)
                .request_response::<[u8], [u8]>()
                .open()
                .map_err(|e| Ended::NoLearner(format!("service {} does not open: {e:?}", name.as_str())))
        };
        let (join_s, episodes_s, heartbeat_s) =
            (rr(&self.names.join)?, rr(&self.names.episodes)?, rr(&self.names.heartbeat)?);
        // A client asking for more in flight than the service allows is not created.
        let limit = episodes_s.static_config().max_active_requests_per_client();
        if limit < self.cfg.spool_capacity {
            return Err(Ended::Refused(format!(
                "the spool holds {} episodes but the learner takes at most {limit} in flight per actor (its max_in_flight)",
                self.cfg.spool_capacity
            )));
        }
        let max = join_s.static_config().max_clients();
        self.open_ports(join_s, episodes_s, heartbeat_s, node).map_err(|why| {
            if why.contains("ExceedsMaxSupported") {
                // Every port the learner's services have room for is taken.
                Ended::Refused(format!(
                    "the learner of run {} takes at most {max} shared-memory actors at once (transport.max_actors), \
                     and that many are connected ({why})",
                    self.cfg.run
                ))
            } else {
                Ended::NoLearner(why)
            }
        })
    }

    fn open_ports(
        &self,
        join_s: ReqRes,
        episodes_s: ReqRes,
        heartbeat_s: ReqRes,
        node: &Node<Svc>,
    ) -> Result<Ports, String> {
        let weights_s = node
            .service_builder(&self.names.weights)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(|e| format!("weights service does not open: {e:?}"))?;
        let client = |s: &ReqRes, slice: usize, in_flight: usize| {
            s.client_builder()
                .initial_max_slice_len(slice)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .max_active_requests(in_flight)
                .create()
                .map_err(|e| format!("client port not created: {e:?}"))
        };
        let in_flight = self.cfg.spool_capacity.max(1);
        Ok(Ports {
            join: client(&join_s, 512, 1)?,
            episodes: client(&episodes_s, 64 << 10, in_flight)?,
            heartbeat: client(&heartbeat_s, wire::HEARTBEAT_LEN, 1)?,
            weights: weights_s
                .subscriber_builder()
                .history_request(1)
                .buffer_size(1)
                .create()
                .map_err(|e| format!("weights subscriber not created: {e:?}"))?,
            learner: wake_notifier(node, &self.names.learner_wake)?,
            _services: (join_s, episodes_s, heartbeat_s, weights_s),
        })
    }

    fn send(&mut self, client: &Cli, bytes_of: impl FnOnce(&mut Vec<u8>)) -> Result<Pending, String> {
        self.buf.clear();
        bytes_of(&mut self.buf);
        let loan = client.loan_slice_uninit(self.buf.len()).map_err(|e| format!("no memory for a request: {e:?}"))?;
        let pending = loan.write_from_slice(&self.buf).send().map_err(|e| format!("request not sent: {e:?}"))?;
        if pending.number_of_server_connections() == 0 {
            return Err("no server is connected".into());
        }
        Ok(pending)
    }

    /// Waits for the one answer to `pending`, up to the learner timeout.
    fn answer(&self, pending: &Pending, what: &str) -> Result<Vec<u8>, Ended> {
        let end = Instant::now() + self.cfg.learner_timeout;
        loop {
            let connected = pending.is_connected();
            match pending.receive() {
                Ok(Some(r)) => return Ok(r.payload().to_vec()),
                Ok(None) if !connected => {
                    return Err(Ended::Lost(format!("the learner dropped the {what}")));
                }
                Ok(None) => {}
                Err(e) => return Err(Ended::Lost(format!("{what} answer not received: {e:?}"))),
            }
            let now = Instant::now();
            if now >= end {
                return Err(Ended::NoLearner(format!("no answer to the {what} in {:?}", self.cfg.learner_timeout)));
            }
            if self.stopped() {
                return Err(Ended::Stopped);
            }
            self.wait((end - now).min(WAIT));
        }
    }

    fn session(&mut self, node: &Node<Svc>, first: &mut Option<Sender<Result<Joined, LinkError>>>) -> Ended {
        if self.stopped() {
            return Ended::Stopped;
        }
        // A learner killed with SIGKILL leaves its node behind; clean it up so
        // the services can be reopened (iceoryx2 issue #1584).
        scan_nodes();
        let ports = match self.open(node) {
            Ok(p) => p,
            Err(ended) => return ended,
        };
        let request = self.request.clone();
        let pending = match self.send(&ports.join, |b| wire::encode_join_request(&request, b)) {
            Ok(p) => p,
            Err(why) => return Ended::NoLearner(why),
        };
        ring(&ports.learner);
        let bytes = match self.answer(&pending, "join request") {
            Ok(b) => b,
            Err(ended) => return ended,
        };
        drop(pending);
        let joined = match wire::decode_join_reply(&bytes) {
            Ok(Ok(j)) => j,
            Ok(Err(text)) => return Ended::Refused(text),
            Err(e) => return Ended::Lost(format!("malformed join reply: {e}")),
        };
        let actor = joined.reply.actor;
        self.shared.spool.set_actor(actor);
        self.shared.actor.store(actor, Ordering::Relaxed);
        self.shared.max_episode_bytes.store(joined.max_episode_bytes, Ordering::Relaxed);
        match first.take() {
            Some(tx) => {
                let _ = tx.send(Ok(joined));
            }
            None => {
                self.shared.rejoins.fetch_add(1, Ordering::Relaxed);
                tracing::info!("shm: rejoined run {} as actor {actor}", self.cfg.run);
            }
        }
        self.serve(&ports, actor)
    }

    /// The joined session: sends, settles, heartbeats, receives weights.
    fn serve(&mut self, ports: &Ports, actor: u32) -> Ended {
        let mut in_flight: VecDeque<(u64, Pending)> = VecDeque::new();
        // What the learner has not answered goes again, oldest first; the
        // learner drops what it already has as a duplicate.
        let mut sent_upto = None;
        for e in self.shared.spool.unanswered() {
            sent_upto = Some(e.origin.seq);
            match self.send(&ports.episodes, |b| e.encode(b)) {
                Ok(p) => in_flight.push_back((e.origin.seq, p)),
                Err(why) => return Ended::Lost(why),
            }
        }
        let incarnation = self.request.incarnation;
        let mut heartbeat: Option<(Instant, Pending)> = None;
        let mut last_beat = Instant::now() - self.cfg.heartbeat;
        if !in_flight.is_empty() {
            ring(&ports.learner);
        }
        loop {
            // The run's shutdown (SIGTERM) does not end a joined session:
            // the actor's last episodes and its flush still need the
            // learner's verdicts. Dropping the actor (`stop`) ends it.
            if self.stop.is_triggered() {
                return Ended::Stopped;
            }
            let mut busy = false;
            let mut sent = false;
            loop {
                let mut e = match self.inbox.try_recv() {
                    Ok(e) => e,
                    Err(TryRecvError::Empty) => break,
                    Err(TryRecvError::Disconnected) => return Ended::Stopped,
                };
                busy = true;
                if sent_upto.is_some_and(|s| e.origin.seq <= s) {
                    continue; // already resent from the spool
                }
                // Stamped before a rejoin changed the id.
                e.origin.actor = actor;
                match self.send(&ports.episodes, |b| e.encode(b)) {
                    Ok(p) => in_flight.push_back((e.origin.seq, p)),
                    Err(why) => return Ended::Lost(why),
                }
                sent = true;
            }
            let mut i = 0;
            while i < in_flight.len() {
                let (seq, p) = &in_flight[i];
                let connected = p.is_connected();
                match p.receive() {
                    Ok(Some(r)) => {
                        let verdict = match wire::decode_verdict(r.payload()) {
                            Ok(v) => v,
                            Err(e) => return Ended::Lost(format!("malformed verdict: {e}")),
                        };
                        if let Verdict::Rejected { reason, detail } = &verdict {
                            tracing::debug!("shm: episode {seq} rejected ({}): {detail}", reason.name());
                        }
                        self.shared.spool.settle(*seq, &verdict);
                        drop(r);
                        in_flight.remove(i);
                        busy = true;
                    }
                    Ok(None) if !connected => {
                        return Ended::Lost("the learner dropped an episode unanswered".into());
                    }
                    Ok(None) => i += 1,
                    Err(e) => return Ended::Lost(format!("verdict not received: {e:?}")),
                }
            }
            if let Some((sent, p)) = &heartbeat {
                let connected = p.is_connected();
                match p.receive() {
                    Ok(Some(r)) if r.payload() == [0] => {
                        drop(r);
                        heartbeat = None;
                    }
                    Ok(Some(_)) => {
                        return Ended::Lost("the learner does not know this actor".into());
                    }
                    Ok(None) if !connected => {
                        return Ended::Lost("the learner dropped a heartbeat".into());
                    }
                    Ok(None) if sent.elapsed() > self.cfg.learner_timeout => {
                        return Ended::Lost(format!("no answer to a heartbeat in {:?}", self.cfg.learner_timeout));
                    }
                    Ok(None) => {}
                    Err(e) => return Ended::Lost(format!("heartbeat answer not received: {e:?}")),
                }
            }
            if heartbeat.is_none() && last_beat.elapsed() >= self.cfg.heartbeat {
                last_beat = Instant::now();
                let beat = Heartbeat { actor, incarnation, version: self.shared.playing.load(Ordering::Relaxed) };
                match self.send(&ports.heartbeat, |b| b.extend_from_slice(&beat.encode())) {
                    Ok(p) => heartbeat = Some((last_beat, p)),
                    Err(why) => return Ended::Lost(why),
                }
                sent = true;
            }
            if sent {
                ring(&ports.learner);
            }
            busy |= self.receive_weights(&ports.weights);
            if !busy {
                // Woken by whatever comes; the timeout is the next heartbeat's.
                let beat_in = self.cfg.heartbeat.saturating_sub(last_beat.elapsed());
                self.wait(beat_in.clamp(Duration::from_millis(1), WAIT));
            }
        }
    }

    fn receive_weights(&self, sub: &Subscriber<Svc, [u8], ()>) -> bool {
        let mut any = false;
        loop {
            let sample = match sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) => return any,
                Err(e) => {
                    tracing::warn!("shm: weights not received: {e:?}");
                    return any;
                }
            };
            any = true;
            let have = self.shared.weights.get().map(|w| w.version);
            let newer = wire::weights_version(sample.payload()).map(|v| have.is_none_or(|h| v > h));
            match newer {
                Ok(false) => {}
                Ok(true) => match wire::decode_weights(sample.payload()) {
                    Ok(w) => self.shared.weights.set(Arc::new(w)),
                    Err(e) => tracing::warn!("shm: malformed weights dropped: {e}"),
                },
                Err(e) => tracing::warn!("shm: malformed weights dropped: {e}"),
            }
        }
    }
}
