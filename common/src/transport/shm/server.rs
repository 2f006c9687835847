//! The learner's end: one thread owns the iceoryx2 node, answers joins and
//! heartbeats, receives episodes, publishes weights and watches the node
//! list; [`ShmConfig::judges`] more threads each run [`Ingest::submit`]
//! on a batch of what arrived, so batches are judged side by side while
//! new ones gather (group commit within a batch).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::mpsc::{self, Receiver, Sender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::wire::{self, Heartbeat, Joined};
use super::{
    LEARNER_NODE, Names, ShmConfig, ShmError, Svc, WAIT, Wake, create_node, open_repairing, probe_and_repair, ring,
    scan_nodes, wake_notifier, wake_service,
};
use crate::transport::in_process::WeightsSlot;
use crate::transport::{
    Envelope, Ingest, JoinRequest, LinkError, RejectReason, Shutdown, TransportKind, Verdict, Weights, WeightsPublisher,
};

const SHM: TransportKind = TransportKind::Shm;
/// How often the node list is read for dead actors.
const SCAN_EVERY: Duration = Duration::from_secs(1);
/// An actor silent this long has left, even if its node cannot be seen
/// (another user's node is unreadable) or still looks alive (hung).
const SILENT_FOR: Duration = Duration::from_secs(10);

type Srv = Server<Svc, [u8], (), [u8], ()>;
type Active = ActiveRequest<Svc, [u8], (), [u8], ()>;

/// The learner's end, running on its own threads until dropped or until
/// the run's [`Shutdown`].
pub struct ShmServer {
    stop: Shutdown,
    weights: Arc<WeightsSlot>,
    /// Wakes the serving thread (new weights, the stop).
    wake: Wake,
    thread: Option<JoinHandle<()>>,
}

impl ShmServer {
    /// Probes the run's services if [`ShmConfig::probe`] names a probe,
    /// cleans up what dead processes left, creates the services and starts
    /// serving. Returns once the services exist.
    pub fn start(cfg: ShmConfig, ingest: Arc<dyn Ingest>, shutdown: Shutdown) -> Result<ShmServer, ShmError> {
        let names = Names::new(&cfg.run)?;
        if let Some(exe) = &cfg.probe {
            probe_and_repair(exe, &cfg.run)?;
        }
        let stop = Shutdown::new();
        let weights = WeightsSlot::new();
        let (ready_tx, ready_rx) = mpsc::channel();
        let thread = {
            let (stop, weights) = (stop.clone(), weights.clone());
            std::thread::Builder::new()
                .name(format!("shm-learner-{}", cfg.run))
                .spawn(move || {
                    serve_until_stopped(cfg, names, ingest, weights, ready_tx, &shutdown, &stop);
                    // Publishers learn that nobody publishes any more.
                    stop.trigger();
                })
                .map_err(|e| ShmError::Thread("learner", e))?
        };
        let started = ready_rx.recv().unwrap_or_else(|_| {
            Err(ShmError::Thread("learner", std::io::Error::other("it ended before the services were up")))
        });
        match started {
            Ok(wake) => Ok(ShmServer { stop, weights, wake, thread: Some(thread) }),
            Err(e) => {
                // The thread has ended or is ending; nothing to serve.
                stop.trigger();
                let _ = thread.join();
                Err(e)
            }
        }
    }

    /// A handle that broadcasts weights to this server's actors.
    pub fn publisher(&self) -> ShmPublisher {
        ShmPublisher { weights: self.weights.clone(), stop: self.stop.clone(), wake: self.wake.clone() }
    }
}

impl Drop for ShmServer {
    fn drop(&mut self) {
        self.stop.trigger();
        ring(&self.wake);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The serving thread's life: opens the services, answers `ready`, serves.
/// Should iceoryx2 panic inside a pass (it does on states it thinks can
/// never happen), the services are reopened after a second, the panic
/// logged as an error: the actors reconnect and resend what was not
/// answered, instead of waiting on a learner whose shm side is dead.
fn serve_until_stopped(
    cfg: ShmConfig,
    names: Names,
    ingest: Arc<dyn Ingest>,
    weights: Arc<WeightsSlot>,
    ready: mpsc::Sender<Result<Wake, ShmError>>,
    shutdown: &Shutdown,
    stop: &Shutdown,
) {
    use std::panic::{AssertUnwindSafe, catch_unwind};
    let mut ready = Some(ready);
    while !shutdown.is_triggered() && !stop.is_triggered() {
        let mut serving = match Serving::open(cfg.clone(), names.clone(), ingest.clone(), weights.clone()) {
            Ok(s) => s,
            Err(e) => match ready.take() {
                Some(tx) => {
                    let _ = tx.send(Err(e));
                    return;
                }
                None => {
                    tracing::error!("shm: reopening the services failed: {e}; trying again in a second");
                    stop.wait_timeout(Duration::from_secs(1));
                    continue;
                }
            },
        };
        if let Some(tx) = ready.take() {
            let _ = tx.send(Ok(serving.wake.clone()));
        }
        let ran = catch_unwind(AssertUnwindSafe(|| serving.run(shutdown, stop)));
        let Err(panic) = ran else { return };
        let what = panic
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| panic.downcast_ref::<&str>().copied())
            .unwrap_or("no message");
        tracing::error!("shm: the serving thread of run {} panicked ({what}); reopening its services", cfg.run);
        let _ = catch_unwind(AssertUnwindSafe(move || drop(serving)));
        stop.wait_timeout(Duration::from_secs(1));
    }
}

/// Hands weights to the server thread, which publishes the newest.
#[derive(Clone)]
pub struct ShmPublisher {
    weights: Arc<WeightsSlot>,
    stop: Shutdown,
    wake: Wake,
}

impl WeightsPublisher for ShmPublisher {
    fn publish(&mut self, weights: Arc<Weights>) -> Result<(), LinkError> {
        if self.stop.is_triggered() {
            return Err(LinkError::Closed("the shm server has stopped".into()));
        }
        self.weights.set(weights);
        ring(&self.wake);
        Ok(())
    }
}

/// The episodes of one batch, with the requests to answer (and the actor
/// each came from), in order; a request is let go (`None`) once its client
/// has disconnected, so it holds no shared memory of a gone connection.
type Batch = (Vec<Envelope>, Vec<(Option<Active>, u32)>);

/// A joined actor.
struct Known {
    actor: u32,
    seen: Instant,
    /// Its wake-up service's notifier: rung after answering it and after
    /// every broadcast.
    wake: Option<Wake>,
}

struct Serving {
    cfg: ShmConfig,
    names: Names,
    ingest: Arc<dyn Ingest>,
    // Field order is drop order: ports before their services, all before the node.
    join: Srv,
    episodes: Srv,
    heartbeat: Srv,
    publisher: Option<Publisher<Svc, [u8], ()>>,
    /// What the serving thread waits on: actors, the judge threads and the
    /// weights publisher ring it.
    listener: Listener<Svc>,
    /// This process's notifier on `listener`'s service.
    wake: Wake,
    /// Joined actors by incarnation.
    actors: HashMap<u64, Known>,
    /// Actors answered in this pass, to wake at its end.
    answered: Vec<u32>,
    weights_service: PubSubFactory<Svc, [u8], ()>,
    _wake_service: EventFactory<Svc>,
    node: Node<Svc>,
    weights: Arc<WeightsSlot>,
    published: Option<u64>,
    /// Valid episodes waiting for a judge.
    queued: Batch,
    /// Requests of the batches the judges are working on, by batch number.
    judging: HashMap<u64, Vec<(Option<Active>, u32)>>,
    /// Judges not working on a batch.
    idle: usize,
    next_batch: u64,
    to_submit: Sender<(u64, Vec<Envelope>)>,
    verdicts: Receiver<(u64, Vec<Verdict>)>,
    last_scan: Instant,
    buf: Vec<u8>,
}

impl Serving {
    fn open(
        cfg: ShmConfig,
        names: Names,
        ingest: Arc<dyn Ingest>,
        weights: Arc<WeightsSlot>,
    ) -> Result<Serving, ShmError> {
        let removed = scan_nodes().removed;
        if removed > 0 {
            tracing::info!("shm: removed the stale resources of {removed} dead iceoryx2 node(s)");
        }
        let node = create_node(&names, LEARNER_NODE)?;
        // Responses are small (a verdict, a heartbeat ack, a join reply), so the
        // server's slices are static: iceoryx2 sizes every connection's chunk
        // bookkeeping for all segments a dynamic sender may ever have, which
        // made each response connection 800 MB of /dev/shm and slow to open.
        let rr = |name: &ServiceName, in_flight: usize, response_bytes: usize| -> Result<Srv, ShmError> {
            let service = open_repairing(name, MessagingPattern::RequestResponse, || {
                node.service_builder(name)
                    .request_response::<[u8], [u8]>()
                    .max_active_requests_per_client(in_flight)
                    .max_clients(cfg.max_actors)
                    // Room for a restarted learner while a dead one's port is
                    // still being cleaned up by someone else.
                    .max_servers(2)
                    .max_nodes(cfg.max_actors + 4)
                    .max_response_buffer_size(2)
                    .open_or_create()
            })
            .map_err(|e| names.err("open the request-response services")(&e))?;
            // Every server gets every request: a second live learner would
            // take the same episodes. Dead ones were removed above.
            let servers = service.dynamic_config().number_of_servers();
            if servers > 0 {
                return Err(ShmError::AlreadyServed {
                    run: cfg.run.clone(),
                    service: name.as_str().to_string(),
                    servers,
                });
            }
            service
                .server_builder()
                .initial_max_slice_len(response_bytes)
                .allocation_strategy(AllocationStrategy::Static)
                .create()
                .map_err(|e| names.err("create a server port")(&e))
        };
        let join = rr(&names.join, 2, wire::MAX_JOIN_REPLY)?;
        let episodes = rr(&names.episodes, cfg.max_in_flight, wire::MAX_VERDICT)?;
        let heartbeat = rr(&names.heartbeat, 2, 1)?;
        let weights_service = open_repairing(&names.weights, MessagingPattern::PublishSubscribe, || {
            node.service_builder(&names.weights)
                .publish_subscribe::<[u8]>()
                .history_size(1)
                .subscriber_max_buffer_size(1)
                .subscriber_max_borrowed_samples(1)
                .max_subscribers(cfg.max_actors)
                .max_publishers(2)
                .max_nodes(cfg.max_actors + 4)
                .open_or_create()
        })
        .map_err(|e| names.err("open the weights service")(&e))?;
        // Every actor rings it, and so do this process's judge threads and
        // weights publisher.
        let wake_service = wake_service(&node, &names, &names.learner_wake, cfg.max_actors + 4)?;
        let listener =
            wake_service.listener_builder().create().map_err(|e| names.err("create the wake-up listener")(&e))?;
        let wake: Wake = Arc::new(
            wake_service.notifier_builder().create().map_err(|e| names.err("create the wake-up notifier")(&e))?,
        );

        let (to_submit, batches) = mpsc::channel::<(u64, Vec<Envelope>)>();
        let (verdict_tx, verdicts) = mpsc::channel();
        let batches = Arc::new(std::sync::Mutex::new(batches));
        let judges = cfg.judges.max(1);
        for j in 0..judges {
            let (ingest, wake, batches, verdict_tx) = (ingest.clone(), wake.clone(), batches.clone(), verdict_tx.clone());
            std::thread::Builder::new()
                .name(format!("shm-judge-{j}-{}", cfg.run))
                .spawn(move || {
                    // Ends when the serving thread drops its sender.
                    loop {
                        let next = match batches.lock() {
                            Ok(rx) => rx.recv(),
                            Err(_) => break,
                        };
                        let Ok((n, batch)) = next else { break };
                        if verdict_tx.send((n, ingest.submit(SHM, batch))).is_err() {
                            break;
                        }
                        ring(&wake);
                    }
                })
                .map_err(|e| ShmError::Thread("judge", e))?;
        }
        Ok(Serving {
            cfg,
            names,
            ingest,
            join,
            episodes,
            heartbeat,
            publisher: None,
            listener,
            wake,
            actors: HashMap::new(),
            answered: Vec::new(),
            weights_service,
            _wake_service: wake_service,
            node,
            weights,
            published: None,
            queued: (Vec::new(), Vec::new()),
            judging: HashMap::new(),
            idle: judges,
            next_batch: 0,
            to_submit,
            verdicts,
            last_scan: Instant::now(),
            buf: Vec::with_capacity(4096),
        })
    }

    /// Serves until the run's shutdown or the server's stop: a pass over
    /// every port, then a wait on the wake-up listener, which every actor
    /// rings after a request and this process after a verdict or new
    /// weights. The wait's timeout only paces the node scan and the look
    /// at `shutdown` (which rings nothing).
    fn run(&mut self, shutdown: &Shutdown, stop: &Shutdown) {
        while !shutdown.is_triggered() && !stop.is_triggered() {
            let mut busy = self.serve_joins();
            busy |= self.serve_heartbeats();
            busy |= self.receive_episodes();
            busy |= self.collect_verdicts();
            self.dispatch();
            busy |= self.publish_weights();
            if self.last_scan.elapsed() >= SCAN_EVERY {
                self.last_scan = Instant::now();
                self.watch_actors();
                self.release_disconnected();
            }
            self.wake_answered();
            if !busy {
                let timeout = WAIT.min(SCAN_EVERY.saturating_sub(self.last_scan.elapsed()));
                if let Err(e) = self.listener.timed_wait(|_| {}, timeout) {
                    tracing::warn!("shm: waiting for events failed on run {}: {e:?}", self.cfg.run);
                    stop.wait_timeout(timeout);
                }
            }
        }
    }

    /// Rings every actor answered in this pass, once each.
    fn wake_answered(&mut self) {
        if self.answered.is_empty() {
            return;
        }
        self.answered.sort_unstable();
        self.answered.dedup();
        for known in self.actors.values() {
            if let Some(w) = &known.wake
                && self.answered.binary_search(&known.actor).is_ok()
            {
                ring(w);
            }
        }
        self.answered.clear();
    }

    /// Sends `bytes` as the response to `req`; a client that went away in
    /// between is not an error worth more than a debug line.
    fn respond(req: &Active, bytes: &[u8]) {
        let sent = req.loan_slice_uninit(bytes.len()).map(|r| r.write_from_slice(bytes).send());
        match sent {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::debug!("shm: response not delivered: {e:?}"),
            Err(e) => tracing::warn!("shm: no memory for a response of {} bytes: {e:?}", bytes.len()),
        }
    }

    fn serve_joins(&mut self) -> bool {
        let mut any = false;
        while let Some(req) = self.receive(&self.join) {
            any = true;
            let request = wire::decode_join_request(req.payload());
            let answer = match &request {
                Ok(request) => self.admit(request),
                Err(e) => Err(format!("malformed join request: {e}")),
            };
            wire::encode_join_reply(&answer, &mut self.buf);
            Self::respond(&req, &self.buf);
            match (&answer, &request) {
                (Ok(joined), _) => self.answered.push(joined.reply.actor),
                // Refused: wake it once so it reads the reason now.
                (Err(_), Ok(request)) => {
                    if let Ok(name) = self.names.actor_wake(request.incarnation)
                        && let Ok(w) = wake_notifier(&self.node, &name)
                    {
                        ring(&w);
                    }
                }
                (Err(_), Err(_)) => {}
            }
        }
        any
    }

    fn admit(&mut self, request: &JoinRequest) -> Result<Joined, String> {
        let reply = self.ingest.join(request, SHM).map_err(|e| e.to_string())?;
        tracing::info!("shm: actor {} ({:?}) joined run {}", reply.actor, request.name, self.cfg.run);
        let wake = match self.names.actor_wake(request.incarnation).map_err(|e| e.to_string()).and_then(|name| wake_notifier(&self.node, &name)) {
            Ok(w) => Some(w),
            Err(e) => {
                // It still hears from the learner, at its own timeouts' pace.
                tracing::warn!("shm: actor {} cannot be woken: {e}", reply.actor);
                None
            }
        };
        self.actors.insert(request.incarnation, Known { actor: reply.actor, seen: Instant::now(), wake });
        Ok(Joined { reply, max_episode_bytes: self.cfg.max_episode_bytes })
    }

    fn serve_heartbeats(&mut self) -> bool {
        let mut any = false;
        while let Some(req) = self.receive(&self.heartbeat) {
            any = true;
            let known = match Heartbeat::decode(req.payload()) {
                Ok(hb) => match self.actors.get_mut(&hb.incarnation) {
                    Some(known) if known.actor == hb.actor => {
                        known.seen = Instant::now();
                        self.ingest.heartbeat(hb.actor, hb.version);
                        self.answered.push(hb.actor);
                        true
                    }
                    _ => false,
                },
                Err(e) => {
                    tracing::debug!("shm: malformed heartbeat dropped: {e}");
                    false
                }
            };
            Self::respond(&req, &[u8::from(!known)]);
        }
        any
    }

    fn receive(&self, server: &Srv) -> Option<Active> {
        match server.receive() {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!("shm: receive failed on run {}: {e:?}", self.cfg.run);
                None
            }
        }
    }

    fn receive_episodes(&mut self) -> bool {
        let mut any = false;
        while let Some(req) = self.receive(&self.episodes) {
            any = true;
            let bytes = req.payload();
            // The origin header's first field, if it names a joined actor.
            let actor = bytes
                .get(..4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .filter(|a| self.actors.values().any(|k| k.actor == *a));
            let refusal = if bytes.len() > self.cfg.max_episode_bytes {
                Some((
                    RejectReason::Oversized,
                    format!("{} bytes, over the limit of {}", bytes.len(), self.cfg.max_episode_bytes),
                ))
            } else {
                match Envelope::decode(bytes) {
                    Ok(envelope) => {
                        self.queued.0.push(envelope);
                        None
                    }
                    Err(e) => Some((RejectReason::Malformed, format!("episode does not decode: {e}"))),
                }
            };
            match refusal {
                Some((reason, detail)) => {
                    tracing::warn!("shm: episode from actor {actor:?} refused: {detail}");
                    self.ingest.refuse(SHM, actor, reason, &detail);
                    wire::encode_verdict(&Verdict::rejected(reason, detail), &mut self.buf);
                    Self::respond(&req, &self.buf);
                    self.answered.extend(actor);
                }
                None => {
                    let from = self.queued.0.last().map_or(0, |e| e.origin.actor);
                    self.queued.1.push((Some(req), from));
                }
            }
        }
        any
    }

    /// Hands what is queued to the idle judges, split evenly among them.
    fn dispatch(&mut self) {
        while self.idle > 0 && !self.queued.0.is_empty() {
            let take = self.queued.0.len().div_ceil(self.idle);
            let envelopes: Vec<Envelope> = self.queued.0.drain(..take).collect();
            let requests: Vec<_> = self.queued.1.drain(..take).collect();
            let n = self.next_batch;
            self.next_batch += 1;
            if self.to_submit.send((n, envelopes)).is_err() {
                return;
            }
            self.judging.insert(n, requests);
            self.idle -= 1;
        }
    }

    fn collect_verdicts(&mut self) -> bool {
        let mut any = false;
        while let Ok((n, verdicts)) = self.verdicts.try_recv() {
            any = true;
            self.idle += 1;
            let requests = self.judging.remove(&n).unwrap_or_default();
            if verdicts.len() != requests.len() {
                tracing::error!("shm: ingest answered {} verdicts for {} episodes", verdicts.len(), requests.len());
            }
            for (i, (req, actor)) in requests.iter().enumerate() {
                let Some(req) = req else { continue };
                let v = verdicts
                    .get(i)
                    .cloned()
                    .unwrap_or_else(|| Verdict::rejected(RejectReason::Malformed, "no verdict"));
                wire::encode_verdict(&v, &mut self.buf);
                Self::respond(req, &self.buf);
                self.answered.push(*actor);
            }
        }
        any
    }

    /// Lets go of the requests whose client has disconnected (it resends
    /// them after it reconnects): iceoryx2 keeps a gone connection's
    /// borrowed requests in a bounded buffer, and a learner holding many
    /// while the ingest is behind would overflow it when many actors
    /// reconnect at once.
    fn release_disconnected(&mut self) {
        for (req, _) in self.queued.1.iter_mut().chain(self.judging.values_mut().flatten()) {
            if req.as_ref().is_some_and(|r| !r.is_connected()) {
                *req = None;
            }
        }
    }

    /// Publishes the newest weights if they are new and wakes every actor;
    /// true if it did.
    fn publish_weights(&mut self) -> bool {
        let Some(w) = self.weights.get() else { return false };
        if self.published == Some(w.version) {
            // Hands the history sample to subscribers that connected since.
            if let Some(p) = &self.publisher {
                let _ = p.update_connections();
            }
            return false;
        }
        let len = wire::WEIGHTS_HEADER + w.safetensors.len();
        if self.publisher.is_none() {
            let created = self
                .weights_service
                .publisher_builder()
                .initial_max_slice_len(len.max(self.cfg.weights_bytes))
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .max_loaned_samples(1)
                .create();
            match created {
                Ok(p) => self.publisher = Some(p),
                Err(e) => {
                    tracing::error!("shm: {}", self.names.err("create the weights publisher")(&e));
                    self.published = Some(w.version);
                    return false;
                }
            }
        }
        let Some(p) = &self.publisher else { return false };
        match p.loan_slice_uninit(len) {
            Ok(mut s) => {
                // Header and safetensors straight into the loan: one copy.
                let (head, body) = s.payload_mut().split_at_mut(wire::WEIGHTS_HEADER);
                head.write_copy_of_slice(&wire::weights_header(&w));
                body.write_copy_of_slice(&w.safetensors);
                // SAFETY: both parts were written, and header plus
                // safetensors is exactly the loan's length.
                let s = unsafe { s.assume_init() };
                if let Err(e) = s.send() {
                    tracing::warn!("shm: weights {} not sent: {e:?}", w.version);
                }
            }
            Err(e) => tracing::error!("shm: no memory for weights of {len} bytes: {e:?}"),
        }
        // Not retried on failure: the next broadcast comes soon.
        self.published = Some(w.version);
        self.answered.extend(self.actors.values().map(|k| k.actor));
        true
    }

    /// Actors whose node is dead or gone, or that fell silent, have left; a
    /// dead node's resources are removed so a killed actor's shared memory
    /// does not linger.
    fn watch_actors(&mut self) {
        let scan = scan_nodes();
        let ingest = &self.ingest;
        self.actors.retain(|incarnation, known| {
            // An unreadable node may be this actor's: then only silence counts.
            let gone = !scan.actors_alive.contains(incarnation) && scan.unreadable == 0;
            let silent = known.seen.elapsed() > SILENT_FOR;
            if gone || silent {
                tracing::info!("shm: actor {} left ({})", known.actor, if gone { "its node is gone" } else { "silent" });
                ingest.left(known.actor);
            }
            !(gone || silent)
        });
    }
}
