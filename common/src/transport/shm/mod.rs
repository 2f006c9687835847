//! The iceoryx2 shared-memory transport: actors and the learner on one
//! host (or in containers sharing `/tmp/iceoryx2` and `/dev/shm`).
//!
//! # Services
//!
//! Every name starts with `cpl/<run>/`, so two runs on one host never meet.
//! All payloads are byte slices (`[u8]`) in the small formats of [`wire`];
//! the episode itself is [`Envelope::encode`]'s format.
//!
//! | service | pattern | who | why this pattern |
//! | --- | --- | --- | --- |
//! | `join` | request-response | actor asks, learner answers [`JoinReply`] or the [`JoinError`] text | one question, one answer, to the one who asked |
//! | `episodes` | request-response | one request per episode, its [`Verdict`] the response | the verdict must go back to the sender only; iceoryx2 routes a response to its request's client, and a client's `max_active_requests` bounds what is in flight (set from the spool's capacity) |
//! | `heartbeat` | request-response | actor sends its id and playing version at least every second, learner acknowledges | an unanswered heartbeat is how an actor notices its learner is gone (a learner killed with SIGKILL answers nothing); the answer also says whether the learner still knows the actor (a restarted learner does not), which triggers a rejoin |
//! | `weights` | publish-subscribe, history 1 | learner publishes, every actor subscribes | one-to-many broadcast; history 1 hands the newest weights to an actor that subscribes later |
//!
//! # Sizes
//!
//! What actors send (episodes, joins) and the weights grow with
//! [`AllocationStrategy::PowerOfTwo`], so the first guesses (64 KiB per
//! episode, the first weights' size) only save reallocations; the learner
//! refuses episodes over [`ShmConfig::max_episode_bytes`], and the actor
//! refuses to send them (it learns the limit at join). What the learner
//! answers is small and static ([`wire::MAX_VERDICT`],
//! [`wire::MAX_JOIN_REPLY`]): iceoryx2 0.10 sizes a connection's chunk
//! bookkeeping for every segment a dynamic sender may ever allocate, and
//! dynamic responses made each learner-to-actor connection about 800 MB of
//! `/dev/shm`, taking seconds to set up while the learner's thread stalled.
//! Sixty 6 MiB weights broadcasts to one actor leave about 18 MB in
//! `/dev/shm` (the publisher reuses its few chunks).
//!
//! # Liveness
//!
//! The learner lists iceoryx2's nodes every second: an actor's node is
//! named after its incarnation, so an actor whose node is dead or gone has
//! left ([`Ingest::left`]); so has one silent for 10 s (its node may be
//! another user's and unreadable, or its process hung). Dead nodes' stale
//! resources are removed there, at the learner's start and at every actor
//! (re)connect, so a process killed with SIGKILL neither blocks a restart
//! (iceoryx2 issue #1584) nor leaves its shared memory behind. An actor
//! treats its learner as lost when an episode's request loses its server,
//! a join or heartbeat goes unanswered for
//! [`ShmActorConfig::learner_timeout`], or the learner no longer knows it;
//! it then reopens the services, rejoins with the same name and
//! incarnation, re-stamps its spool with the new id and resends it, oldest
//! first.
//!
//! # Waiting
//!
//! Each side runs one thread that owns its iceoryx2 node and ports and
//! waits on an iceoryx2 event listener between passes over them, never
//! sleeping on a timer while work waits:
//!
//! | event service | listener | rung by |
//! | --- | --- | --- |
//! | `wake/learner` | the learner's thread | every actor after it sends a request; each of the learner's judge threads after a batch's verdicts; [`ShmPublisher::publish`]; the server's drop |
//! | `wake/cpl-actor-<incarnation>` | that actor's link thread | the learner after answering that actor and after every broadcast; the actor's loop after spooling an episode; the actor's drop |
//!
//! A wait's timeout only paces the timers (the learner's node scan, the
//! actor's heartbeat) and the learner's look at the run's shutdown, which
//! rings nothing: 100 ms at most ([`WAIT`]), so an idle side wakes ten
//! times a second. The learner's [`Ingest::submit`] runs on judge threads
//! (one per core by default), so a slow fsync never delays joins and
//! heartbeats and several batches are judged at once. Both sides
//! use the `ipc_threadsafe` service variant so these notifiers can be
//! shared across threads (iceoryx2's plain `ipc` ports are not `Send`).
//!
//! [`Envelope::encode`]: super::Envelope::encode
//! [`JoinReply`]: super::JoinReply
//! [`JoinError`]: super::JoinError
//! [`Verdict`]: super::Verdict
//! [`Ingest::left`]: super::Ingest::left
//! [`Ingest::submit`]: super::Ingest::submit
//! [`Shutdown`]: super::Shutdown

use std::sync::Once;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::prelude::*;

mod actor;
mod link;
mod probe;
mod server;
pub mod wire;

pub use actor::{ShmActor, ShmActorConfig};
pub use iceoryx2::prelude::MessagingPattern;
pub use probe::{PROBE_ENV, dynamic_segment, own_probe, probe_and_repair, probe_main};
pub use server::{ShmPublisher, ShmServer};

/// The iceoryx2 service variant both ends use: `ipc` with its ports behind
/// a mutex, so a [`Wake`] notifier can be shared with the threads that
/// hand the transport thread work (the ingest's judge threads, the weights
/// publisher, the actor's loop). Same shared memory and files as `ipc`.
pub(crate) type Svc = ipc_threadsafe::Service;

/// A notifier on a wake service, shared between threads.
pub(crate) type Wake = std::sync::Arc<iceoryx2::port::notifier::Notifier<Svc>>;

/// Wakes the thread waiting on `wake`'s service; a failure (the listener's
/// process died) is not worth more than a debug line, since every waiter
/// also wakes on a timeout.
pub(crate) fn ring(wake: &iceoryx2::port::notifier::Notifier<Svc>) {
    if let Err(e) = wake.notify() {
        tracing::debug!("shm: wake-up not delivered: {e:?}");
    }
}

/// The longest a transport thread waits for an event before it looks at
/// its timers and the run's shutdown again.
pub(crate) const WAIT: Duration = Duration::from_millis(100);

/// How often the tests' and diagnostics' one-off clients look for an
/// answer ([`send_raw_episode`]).
const POLL: Duration = Duration::from_millis(5);

/// The learner's end of the transport.
#[derive(Clone, Debug)]
pub struct ShmConfig {
    /// The run's name; part of every service name.
    pub run: String,
    /// Episodes larger than this (encoded, with their origin header) are
    /// refused as [`RejectReason::Oversized`](super::RejectReason::Oversized).
    pub max_episode_bytes: usize,
    /// Actors that can be connected at once (iceoryx2 sizes its shared
    /// memory for this many clients and subscribers).
    pub max_actors: usize,
    /// Unanswered episodes one actor may have in flight; an actor whose
    /// spool is larger is refused at connect.
    pub max_in_flight: usize,
    /// The weights publisher's first slice size; 0 sizes it from the first
    /// weights. Larger weights later grow it (power of two).
    pub weights_bytes: usize,
    /// Threads that run [`Ingest::submit`](super::Ingest::submit) on
    /// batches of received episodes, each batch on one; the learner's
    /// gate replays every episode through the rules, so with several
    /// actors one thread was the bound. Default: one per core.
    pub judges: usize,
    /// The executable to start as a probe of the run's services before the
    /// learner maps them ([`probe_and_repair`]); `None` skips the probe.
    /// The binaries set their own ([`own_probe`]).
    pub probe: Option<std::path::PathBuf>,
}

impl ShmConfig {
    pub fn new(run: impl Into<String>) -> ShmConfig {
        let judges = std::thread::available_parallelism().map_or(1, |n| n.get());
        ShmConfig { run: run.into(), max_episode_bytes: 4 << 20, max_actors: 16, max_in_flight: 32, weights_bytes: 0, judges, probe: None }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    #[error("run name {run:?} does not make a valid iceoryx2 service name ({detail})")]
    BadName { run: String, detail: String },
    #[error("iceoryx2 could not {what} for run {run:?}: {detail}")]
    Iceoryx { what: &'static str, run: String, detail: String },
    #[error("run {run:?} already has a live learner: {service} has {servers} server port(s)")]
    AlreadyServed { run: String, service: String, servers: usize },
    #[error("could not start the shm transport's {0} thread: {1}")]
    Thread(&'static str, std::io::Error),
}

/// What the transport's services are called for `run`.
#[derive(Clone)]
pub(crate) struct Names {
    pub run: String,
    pub join: ServiceName,
    pub episodes: ServiceName,
    pub heartbeat: ServiceName,
    pub weights: ServiceName,
    /// The learner's wake-up events: actors notify after every request.
    pub learner_wake: ServiceName,
}

impl Names {
    pub fn new(run: &str) -> Result<Names, ShmError> {
        let name = |what: &str| {
            ServiceName::new(&format!("cpl/{run}/{what}"))
                .map_err(|e| ShmError::BadName { run: run.to_string(), detail: format!("{e:?}") })
        };
        Ok(Names {
            run: run.to_string(),
            join: name("join")?,
            episodes: name("episodes")?,
            heartbeat: name("heartbeat")?,
            weights: name("weights")?,
            learner_wake: name("wake/learner")?,
        })
    }

    /// An actor's wake-up events: the learner notifies after answering it
    /// and after every weights broadcast.
    pub fn actor_wake(&self, incarnation: u64) -> Result<ServiceName, ShmError> {
        ServiceName::new(&format!("cpl/{}/wake/{}", self.run, actor_node_name(incarnation)))
            .map_err(|e| ShmError::BadName { run: self.run.clone(), detail: format!("{e:?}") })
    }

    /// An [`ShmError::Iceoryx`] for this run.
    pub fn err(&self, what: &'static str) -> impl Fn(&dyn std::fmt::Debug) -> ShmError + '_ {
        move |e| ShmError::Iceoryx { what, run: self.run.clone(), detail: format!("{e:?}") }
    }
}

/// Prefix of an actor's node name; the rest is its incarnation in hex.
const ACTOR_NODE: &str = "cpl-actor-";
const LEARNER_NODE: &str = "cpl-learner";

pub(crate) fn actor_node_name(incarnation: u64) -> String {
    format!("{ACTOR_NODE}{incarnation:016x}")
}

fn incarnation_of(node_name: &str) -> Option<u64> {
    u64::from_str_radix(node_name.strip_prefix(ACTOR_NODE)?, 16).ok()
}

/// The iceoryx2 configuration both ends use, set in code: the defaults
/// (root `/tmp/iceoryx2`, shared by containers that mount it) with dead
/// node cleanup on. Passing it explicitly keeps iceoryx2 from looking for
/// a config file and warning that it found none.
pub(crate) fn iox_config() -> Config {
    let mut c = Config::default();
    c.global.node.cleanup_dead_nodes_on_creation = true;
    c.global.node.cleanup_dead_nodes_on_destruction = true;
    c.global.service.cleanup_dead_nodes_on_open = true;
    // A server keeps the connections of gone clients whose requests it
    // still holds in a buffer of this many; iceoryx2 panics when it
    // overflows. The default (128) fell to 64 actors reconnecting at once
    // while the learner held their episodes for a busy ingest.
    c.defaults.request_response.server_expired_connection_buffer = 1024;
    c.defaults.request_response.client_expired_connection_buffer = 1024;
    c
}

/// iceoryx2 logs to stderr at `Info` by default; `Warn` keeps real
/// problems visible (`IOX2_LOG_LEVEL` overrides). Its one benign warning
/// seen in the tests, "Lost chunk" (a request whose client went away
/// before the learner read it), is rare but a long line.
fn quiet_iceoryx() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| set_log_level_from_env_or(LogLevel::Warn));
}

pub(crate) fn create_node(names: &Names, node_name: &str) -> Result<Node<Svc>, ShmError> {
    quiet_iceoryx();
    let name = NodeName::new(node_name).map_err(|e| names.err("name the node")(&e))?;
    NodeBuilder::new()
        .config(&iox_config())
        .name(&name)
        // The processes handle their own signals; the node must not eat SIGINT.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| names.err("create a node")(&e))
}

/// The file where iceoryx2 keeps the static config of run `run`'s service
/// `service` (`join`, `episodes`, `heartbeat`, `weights`, `wake/learner`),
/// whose messaging pattern is `pattern`. For the repair below, and for
/// tests that damage it.
pub fn service_file(run: &str, service: &str, pattern: MessagingPattern) -> Result<std::path::PathBuf, ShmError> {
    let name = ServiceName::new(&format!("cpl/{run}/{service}"))
        .map_err(|e| ShmError::BadName { run: run.to_string(), detail: format!("{e:?}") })?;
    Ok(static_config_file(&name, pattern))
}

fn static_config_file(name: &ServiceName, pattern: MessagingPattern) -> std::path::PathBuf {
    use iceoryx2::service::service_hash::ServiceHash;
    let cfg = iox_config();
    let hash = ServiceHash::new::<<Svc as iceoryx2::service::Service>::ServiceNameHasher>(name, pattern);
    let file = format!("{}{}{}", cfg.global.prefix, hash.as_str(), cfg.global.service.static_config_storage_suffix);
    std::path::PathBuf::from(cfg.global.service_dir().to_string()).join(file)
}

/// Runs `open` (a service builder's `open_or_create`); if iceoryx2 says the
/// service's files are damaged (unreadable, of another iceoryx2 version, or
/// left half-created), removes its static config, says so, and runs `open`
/// once more. Only the learner, which creates the services, repairs them.
pub(crate) fn open_repairing<T, E: std::fmt::Debug>(
    name: &ServiceName,
    pattern: MessagingPattern,
    mut open: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let e = match open() {
        Err(e) => e,
        ok => return ok,
    };
    let detail = format!("{e:?}");
    if !["ServiceInCorruptedState", "VersionMismatch", "HangsInCreation"].iter().any(|d| detail.contains(d)) {
        return Err(e);
    }
    let file = static_config_file(name, pattern);
    match std::fs::remove_file(&file) {
        Ok(()) => {
            tracing::warn!("shm: service {} was damaged ({detail}): removed {}", name.as_str(), file.display());
            open()
        }
        Err(why) => {
            tracing::error!(
                "shm: service {} is damaged ({detail}) and {} cannot be removed: {why}",
                name.as_str(),
                file.display()
            );
            Err(e)
        }
    }
}

/// Creates the wake-up event service `name` (or opens it if it is there),
/// with room for `notifiers` notifiers; its creator listens on it.
pub(crate) fn wake_service(
    node: &Node<Svc>,
    names: &Names,
    name: &ServiceName,
    notifiers: usize,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<Svc>, ShmError> {
    open_repairing(name, MessagingPattern::Event, || {
        node.service_builder(name)
            .event()
            .max_notifiers(notifiers)
            .max_listeners(2)
            .max_nodes(notifiers + 2)
            .open_or_create()
    })
    .map_err(|e| names.err("open a wake-up service")(&e))
}

/// A notifier on the other end's wake-up service `name`.
pub(crate) fn wake_notifier(node: &Node<Svc>, name: &ServiceName) -> Result<Wake, String> {
    let service =
        node.service_builder(name).event().open().map_err(|e| format!("wake-up service {} does not open: {e:?}", name.as_str()))?;
    let notifier = service.notifier_builder().create().map_err(|e| format!("wake-up notifier not created: {e:?}"))?;
    Ok(std::sync::Arc::new(notifier))
}

/// What a look at the node list found.
#[derive(Default)]
pub(crate) struct NodeScan {
    /// Incarnations of the actors whose nodes are alive.
    pub actors_alive: Vec<u64>,
    /// Nodes this process may not read (another user's, in another
    /// container): an actor missing from `actors_alive` may be one of them.
    pub unreadable: usize,
    /// Dead nodes whose resources were removed.
    pub removed: usize,
}

/// Lists the nodes and removes the stale resources of dead ones (a process
/// killed with SIGKILL leaves its node, ports and services behind; iceoryx2
/// also does this when a node is created or a service opened, but a learner
/// that only serves would never get to it).
pub(crate) fn scan_nodes() -> NodeScan {
    let mut scan = NodeScan::default();
    let config = iox_config();
    let mut dead = Vec::new();
    let listed = Node::<Svc>::list(&config, |state| {
        match state {
            NodeState::Alive(view) => match view.details() {
                Some(d) => scan.actors_alive.extend(incarnation_of(d.name().as_str())),
                None => scan.unreadable += 1,
            },
            NodeState::Dead(view) => dead.push(view),
            NodeState::Inaccessible(_) | NodeState::Undefined(_) => scan.unreadable += 1,
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!("shm: could not list iceoryx2 nodes: {e:?}");
    }
    for view in dead {
        match view.try_remove_stale_resources() {
            Ok(()) => scan.removed += 1,
            Err(e) => tracing::debug!("shm: stale resources of a dead node not removed: {e:?}"),
        }
    }
    scan
}

/// Sends `bytes` as one request on run `run`'s episodes service, as an
/// actor would, and waits up to `timeout` for the learner's verdict. For
/// tests and diagnostics (what does the learner say to these bytes?): it
/// skips joining, so the bytes are judged exactly as they are.
pub fn send_raw_episode(run: &str, bytes: &[u8], timeout: Duration) -> Result<super::Verdict, ShmError> {
    let names = Names::new(run)?;
    let node = NodeBuilder::new()
        .config(&iox_config())
        .create::<Svc>()
        .map_err(|e| names.err("create a node")(&e))?;
    let service = node
        .service_builder(&names.episodes)
        .request_response::<[u8], [u8]>()
        .open()
        .map_err(|e| names.err("open the episodes service")(&e))?;
    let client = service
        .client_builder()
        .initial_max_slice_len(bytes.len().max(1))
        .create()
        .map_err(|e| names.err("create a client")(&e))?;
    let request = client.loan_slice_uninit(bytes.len()).map_err(|e| names.err("loan a request")(&e))?;
    let pending = request.write_from_slice(bytes).send().map_err(|e| names.err("send a request")(&e))?;
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(r) = pending.receive().map_err(|e| names.err("receive a verdict")(&e))? {
            return wire::decode_verdict(r.payload()).map_err(|e| ShmError::Iceoryx {
                what: "decode the verdict",
                run: run.to_string(),
                detail: e.to_string(),
            });
        }
        if std::time::Instant::now() >= deadline {
            return Err(ShmError::Iceoryx {
                what: "get a verdict in time",
                run: run.to_string(),
                detail: format!("{timeout:?}"),
            });
        }
        std::thread::sleep(POLL);
    }
}
