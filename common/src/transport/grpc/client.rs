//! The actor's end of the gRPC transport, and small clients for the `Stats`
//! and health services.
//!
//! [`GrpcActor`] owns one background thread with a single-threaded tokio
//! runtime, so the actor's play loop stays plain blocking code: `send`
//! parks an episode in the [`Spool`] and hands it to the connection; acks
//! settle the spool. When the learner goes away the connection is rebuilt
//! with exponential backoff, the actor rejoins under the same name and
//! incarnation, and every unanswered episode is sent again in order (the
//! learner answers the ones it already has DUPLICATE), so nothing the
//! learner has not acknowledged is lost.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Code, Request, Status};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

use super::convert::{ConvertError, WeightsAssembler, episode_to_pb, reason_from_name, verdict_from_ack};
use super::learner_service::{REJECT_REASON, REJECTED_SEQ};
use super::proto as pb;
use super::proto::learner_client::LearnerClient;
use super::proto::push_request::Kind;
use super::proto::stats_client::StatsClient;
use crate::episode::Episode;
use crate::rng::Rng;
use crate::transport::in_process::WeightsSlot;
use crate::transport::spool::Spool;
use crate::transport::stats::StatsSnapshot;
use crate::transport::{
    Envelope, EpisodeSink, JoinReply, JoinRequest, LinkError, RejectReason, Shutdown, Verdict, Weights, WeightsSource,
};

/// Between heartbeats; the learner ends a stream silent for much longer.
const HEARTBEAT: Duration = Duration::from_secs(1);
/// Push messages waiting for HTTP/2 to take them.
const OUT_QUEUE: usize = 16;

#[derive(Clone, Debug)]
pub struct GrpcClientOptions {
    /// Sent as `authorization: Bearer <token>` on every call.
    pub token: Option<String>,
    /// PEM file of the CA that signed the learner's certificate; with it the
    /// connection is TLS (use an `https://` URL). No system roots are built
    /// in.
    pub tls_ca_pem: Option<PathBuf>,
    /// Unanswered episodes kept for resending; `send` waits when full.
    pub spool_capacity: usize,
    /// Reconnect delays: from `backoff_min`, doubling up to `backoff_max`.
    pub backoff_min: Duration,
    pub backoff_max: Duration,
    /// Deadline of unary calls (Join, GetStats, health) and of connecting.
    pub request_timeout: Duration,
}

impl Default for GrpcClientOptions {
    fn default() -> Self {
        GrpcClientOptions {
            token: None,
            tls_ca_pem: None,
            spool_capacity: 64,
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_secs(5),
            request_timeout: Duration::from_secs(10),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("learner address {url:?}: {detail}")]
    Url { url: String, detail: String },
    #[error("the token is not usable in a header: {0}")]
    Token(String),
    #[error("TLS: cannot read the CA certificate {path}: {source}")]
    CaFile { path: PathBuf, source: std::io::Error },
    #[error("connecting to {url}: {detail}")]
    Connect { url: String, detail: String },
    #[error("{call} at {url}: {} ({:?})", status.message(), status.code())]
    Call { call: &'static str, url: String, status: Status },
    #[error("{call} at {url}: no answer within {timeout:?}")]
    Timeout { call: &'static str, url: String, timeout: Duration },
    #[error("{call} at {url}: {source}")]
    Convert { call: &'static str, url: String, source: ConvertError },
    #[error("cannot start a tokio runtime for the gRPC client: {0}")]
    Runtime(std::io::Error),
}

impl ClientError {
    /// Worth trying again later (the learner may come back), as opposed to
    /// a refusal or a configuration error.
    fn is_transient(&self) -> bool {
        match self {
            ClientError::Connect { .. } | ClientError::Timeout { .. } => true,
            // A Join refused for a full learner is final too: the actor
            // says why and stops, rather than queueing silently for a slot.
            ClientError::Call { call: "Join", status, .. } if status.code() == Code::ResourceExhausted => false,
            ClientError::Call { status, .. } => !matches!(
                status.code(),
                Code::FailedPrecondition
                    | Code::Unauthenticated
                    | Code::PermissionDenied
                    | Code::InvalidArgument
                    | Code::Unimplemented
            ),
            _ => false,
        }
    }
}

impl From<ClientError> for LinkError {
    fn from(e: ClientError) -> LinkError {
        if e.is_transient() { LinkError::Closed(e.to_string()) } else { LinkError::Refused(e.to_string()) }
    }
}

/// Adds the bearer token to every call.
#[derive(Clone)]
pub struct Auth(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

type Authed = InterceptedService<Channel, Auth>;

/// A connection to `url` with the options' TLS, and the token interceptor.
async fn connect_channel(url: &str, opts: &GrpcClientOptions) -> Result<(Channel, Auth), ClientError> {
    // A bare `host:port` (what a command line is given) gets the scheme
    // the options imply.
    let scheme = if opts.tls_ca_pem.is_some() { "https" } else { "http" };
    let full = if url.contains("://") { url.to_string() } else { format!("{scheme}://{url}") };
    let bad_url = |detail: String| ClientError::Url { url: url.to_string(), detail };
    let auth = match &opts.token {
        None => Auth(None),
        Some(t) => Auth(Some(format!("Bearer {t}").parse().map_err(|e| ClientError::Token(format!("{e}")))?)),
    };
    let mut endpoint = Endpoint::from_shared(full)
        .map_err(|e| bad_url(e.to_string()))?
        .connect_timeout(opts.request_timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20))
        .keep_alive_while_idle(true)
        // Episodes and weights are large: see the server's setting.
        .http2_adaptive_window(true);
    if let Some(path) = &opts.tls_ca_pem {
        let pem = std::fs::read(path).map_err(|source| ClientError::CaFile { path: path.clone(), source })?;
        let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
        endpoint = endpoint.tls_config(tls).map_err(|e| bad_url(format!("TLS: {e}")))?;
    }
    let channel =
        endpoint.connect().await.map_err(|e| ClientError::Connect { url: url.to_string(), detail: error_chain(&e) })?;
    Ok((channel, auth))
}

/// An error and its sources, since tonic's transport errors say little at
/// the top ("transport error").
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        s.push_str(": ");
        s.push_str(&cause.to_string());
        source = cause.source();
    }
    s
}

/// A unary call with the options' deadline, both sent to the server
/// (`grpc-timeout`) and enforced here.
async fn unary<T, R>(
    call: &'static str,
    url: &str,
    timeout: Duration,
    message: T,
    f: impl AsyncFnOnce(Request<T>) -> Result<tonic::Response<R>, Status>,
) -> Result<R, ClientError> {
    let mut request = Request::new(message);
    request.set_timeout(timeout);
    match tokio::time::timeout(timeout, f(request)).await {
        Ok(Ok(r)) => Ok(r.into_inner()),
        Ok(Err(status)) => Err(ClientError::Call { call, url: url.to_string(), status }),
        Err(_) => Err(ClientError::Timeout { call, url: url.to_string(), timeout }),
    }
}

/// A small runtime for the blocking wrappers.
fn block_on<T>(f: impl Future<Output = Result<T, ClientError>>) -> Result<T, ClientError> {
    tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(ClientError::Runtime)?.block_on(f)
}

// ----------------------------------------------------------------- stats

/// One snapshot of the run from the learner at `url`.
pub async fn get_stats_async(url: &str, opts: &GrpcClientOptions) -> Result<StatsSnapshot, ClientError> {
    let (channel, auth) = connect_channel(url, opts).await?;
    let mut client = StatsClient::with_interceptor(channel, auth);
    let reply =
        unary("GetStats", url, opts.request_timeout, pb::GetStatsRequest {}, async |r| client.get_stats(r).await)
            .await?;
    StatsSnapshot::try_from(reply).map_err(|source| ClientError::Convert { call: "GetStats", url: url.into(), source })
}

/// [`get_stats_async`], blocking.
pub fn get_stats(url: &str, opts: &GrpcClientOptions) -> Result<StatsSnapshot, ClientError> {
    block_on(get_stats_async(url, opts))
}

/// Calls `each` with a snapshot every `interval` until it returns false,
/// `shutdown` triggers, or the learner ends the stream. Blocking.
pub fn watch_stats(
    url: &str,
    opts: &GrpcClientOptions,
    interval: Duration,
    shutdown: &Shutdown,
    mut each: impl FnMut(StatsSnapshot) -> bool,
) -> Result<(), ClientError> {
    let call = "WatchStats";
    let failed = |status| ClientError::Call { call, url: url.to_string(), status };
    block_on(async {
        let (channel, auth) = connect_channel(url, opts).await?;
        let mut client = StatsClient::with_interceptor(channel, auth);
        let interval_ms = u32::try_from(interval.as_millis()).unwrap_or(u32::MAX);
        let mut stream = client.watch_stats(pb::WatchStatsRequest { interval_ms }).await.map_err(failed)?.into_inner();
        loop {
            let next = tokio::select! {
                _ = shutdown.triggered() => return Ok(()),
                next = stream.message() => next.map_err(failed)?,
            };
            let Some(reply) = next else { return Ok(()) };
            let snapshot = StatsSnapshot::try_from(reply).map_err(|source| ClientError::Convert {
                call,
                url: url.to_string(),
                source,
            })?;
            if !each(snapshot) {
                return Ok(());
            }
        }
    })
}

/// Whether the learner at `url` reports `service` SERVING (`""`: the whole
/// server; or `cpl.v1.Learner`, `cpl.v1.Stats`); false while it stops. A
/// service the server does not know is an error (NOT_FOUND). Blocking.
pub fn check_health(url: &str, service: &str, opts: &GrpcClientOptions) -> Result<bool, ClientError> {
    block_on(async {
        let (channel, auth) = connect_channel(url, opts).await?;
        let mut client = HealthClient::with_interceptor(channel, auth);
        let request = tonic_health::pb::HealthCheckRequest { service: service.to_string() };
        let reply = unary("Health/Check", url, opts.request_timeout, request, async |r| client.check(r).await).await?;
        Ok(reply.status == ServingStatus::Serving as i32)
    })
}

// ----------------------------------------------------------------- actor

/// An actor joined to a learner over gRPC: an [`EpisodeSink`] and a
/// [`WeightsSource`]. Dropping it closes the connection.
pub struct GrpcActor {
    shared: Arc<Shared>,
    reply: JoinReply,
    episodes: mpsc::UnboundedSender<Envelope>,
    thread: Option<JoinHandle<()>>,
}

/// What the actor's handle and its connection thread share.
struct Shared {
    spool: Spool,
    slot: WeightsSlot,
    playing: AtomicU64,
    /// The id of the latest join (a restarted learner may hand out another).
    actor: AtomicU32,
    /// Triggered by the run's shutdown, a refusal, or dropping the handle:
    /// no more playing, nor joining.
    stop: Shutdown,
    /// Triggered by dropping the handle: a joined session ends.
    dropped: Shutdown,
    /// Why the connection gave up, if it did.
    failure: Mutex<Option<LinkError>>,
}

impl GrpcActor {
    /// Connects to the learner at `url` (`http://host:port`, or `https://`
    /// with [`GrpcClientOptions::tls_ca_pem`]) and joins; retries with
    /// backoff while the learner is unreachable, until `shutdown`. Fails at
    /// once on a refusal (versions, token).
    pub fn connect(
        url: &str,
        request: JoinRequest,
        opts: GrpcClientOptions,
        shutdown: Shutdown,
    ) -> Result<GrpcActor, LinkError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| LinkError::Closed(ClientError::Runtime(e).to_string()))?;
        let shared = Arc::new(Shared {
            spool: Spool::new(opts.spool_capacity, request.incarnation),
            slot: WeightsSlot::default(),
            playing: AtomicU64::new(0),
            actor: AtomicU32::new(0),
            stop: Shutdown::new(),
            dropped: Shutdown::new(),
            failure: Mutex::new(None),
        });
        let link = Link {
            url: url.to_string(),
            backoff: Backoff::new(opts.backoff_min, opts.backoff_max, request.incarnation),
            request,
            opts,
            shared: shared.clone(),
            sent_up_to: None,
        };
        let (episodes, rx) = mpsc::unbounded_channel();
        let (joined_tx, joined_rx) = oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("cpl-grpc-actor".into())
            .spawn(move || {
                runtime.block_on(async move {
                    let stop = link.shared.stop.clone();
                    tokio::spawn(async move {
                        shutdown.triggered().await;
                        stop.trigger();
                    });
                    link.run(rx, joined_tx).await;
                })
            })
            .map_err(|e| LinkError::Closed(format!("cannot start the gRPC client thread: {e}")))?;
        match joined_rx.blocking_recv() {
            Ok(Ok(reply)) => Ok(GrpcActor { shared, reply, episodes, thread: Some(thread) }),
            answer => {
                shared.stop.trigger();
                shared.dropped.trigger();
                let _ = thread.join();
                let failure = shared.failure.lock().unwrap_or_else(|e| e.into_inner()).clone();
                Err(match answer {
                    Ok(Err(e)) => e,
                    _ => failure.unwrap_or_else(|| LinkError::Closed("the client thread ended".into())),
                })
            }
        }
    }

    /// The learner's answer to the first join (the run's spec).
    pub fn reply(&self) -> &JoinReply {
        &self.reply
    }

    /// The id the learner gave at the latest (re)join.
    pub fn actor(&self) -> u32 {
        self.shared.actor.load(Ordering::Relaxed)
    }

    /// What the spool holds and has seen.
    pub fn counts(&self) -> crate::transport::spool::SpoolCounts {
        self.shared.spool.counts()
    }

    fn failure(&self) -> Option<LinkError> {
        self.shared.failure.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn stopped(&self) -> LinkError {
        self.failure().unwrap_or(LinkError::Shutdown)
    }
}

impl EpisodeSink for GrpcActor {
    fn send(&mut self, episode: Episode) -> Result<(), LinkError> {
        if self.shared.stop.is_triggered() {
            return Err(self.stopped());
        }
        let envelope = self.shared.spool.push(episode, &self.shared.stop).map_err(|_| self.stopped())?;
        // Fails only once the connection thread is gone (then `stop` is set).
        self.episodes.send(envelope).map_err(|_| self.stopped())
    }

    fn flush(&mut self, timeout: Duration) -> usize {
        self.shared.spool.wait_empty(timeout)
    }

    fn playing(&mut self, version: u64) {
        self.shared.playing.store(version, Ordering::Relaxed);
    }
}

impl WeightsSource for GrpcActor {
    fn latest(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError> {
        self.shared.slot.latest(have, &self.shared.stop).map_err(|_| self.stopped())
    }
}

impl Drop for GrpcActor {
    fn drop(&mut self) {
        self.shared.stop.trigger();
        self.shared.dropped.trigger();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Reconnect delays: doubling from `min` to `max`, each with up to half of
/// it added at random so actors that lost the same learner do not all come
/// back in the same instant.
struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
    rng: Rng,
}

impl Backoff {
    fn new(min: Duration, max: Duration, seed: u64) -> Backoff {
        let min = min.max(Duration::from_millis(1));
        Backoff { min, max: max.max(min), next: min, rng: Rng::new(seed) }
    }

    fn reset(&mut self) {
        self.next = self.min;
    }

    fn next_delay(&mut self) -> Duration {
        let base = self.next;
        self.next = (self.next * 2).min(self.max);
        base.mul_f64(1.0 + 0.5 * self.rng.unit_f64()).min(self.max)
    }
}

/// How a session ended.
enum End {
    /// Stop was asked for.
    Stopped,
    /// The connection broke or the learner ended a stream: reconnect.
    /// `progress`: something was answered first (so the backoff restarts).
    Broken { why: String, progress: bool },
    /// The learner refused us for good.
    Refused(LinkError),
}

/// The connection's state, owned by the background thread.
struct Link {
    url: String,
    request: JoinRequest,
    opts: GrpcClientOptions,
    shared: Arc<Shared>,
    backoff: Backoff,
    /// The highest seq ever sent: an episode still queued with a seq up to
    /// it went out already in a resend.
    sent_up_to: Option<u64>,
}

struct Joined {
    client: LearnerClient<Authed>,
    actor: u32,
    max_episode_bytes: u64,
}

impl Link {
    async fn run(
        mut self,
        mut episodes: mpsc::UnboundedReceiver<Envelope>,
        joined: oneshot::Sender<Result<JoinReply, LinkError>>,
    ) {
        let mut joined = Some(joined);
        loop {
            let progress = match self.join().await {
                Ok((session, reply)) => {
                    self.shared.spool.set_actor(session.actor);
                    self.shared.actor.store(session.actor, Ordering::Relaxed);
                    if let Some(j) = joined.take() {
                        let _ = j.send(Ok(reply));
                    }
                    match self.session(session, &mut episodes).await {
                        End::Stopped => return,
                        End::Refused(e) => return self.fail(e, joined),
                        End::Broken { why, progress } => {
                            tracing::warn!("gRPC link to {} broke ({why}); reconnecting", self.url);
                            progress
                        }
                    }
                }
                Err(_) if self.shared.stop.is_triggered() => return self.fail(LinkError::Shutdown, joined),
                Err(e) if e.is_transient() => {
                    tracing::debug!("joining {}: {e}; retrying", self.url);
                    false
                }
                Err(e) => return self.fail(e.into(), joined),
            };
            if progress {
                self.backoff.reset();
            }
            let delay = self.backoff.next_delay();
            tokio::select! {
                _ = self.shared.stop.triggered() => return self.fail(LinkError::Shutdown, joined),
                _ = tokio::time::sleep(delay) => {}
            }
        }
    }

    /// Records why the link gave up and wakes everything waiting on it.
    fn fail(&self, e: LinkError, joined: Option<oneshot::Sender<Result<JoinReply, LinkError>>>) {
        if e != LinkError::Shutdown {
            tracing::error!("gRPC link to {}: {e}", self.url);
            *self.shared.failure.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.clone());
        }
        if let Some(j) = joined {
            let _ = j.send(Err(e));
        }
        self.shared.stop.trigger();
    }

    async fn join(&self) -> Result<(Joined, JoinReply), ClientError> {
        let (channel, auth) = tokio::select! {
            _ = self.shared.stop.triggered() => return Err(ClientError::Connect { url: self.url.clone(), detail: "stopped".into() }),
            c = connect_channel(&self.url, &self.opts) => c?,
        };
        let mut client = LearnerClient::with_interceptor(channel, auth);
        let request = pb::JoinRequest::from(&self.request);
        let reply =
            unary("Join", &self.url, self.opts.request_timeout, request, async |r| client.join(r).await).await?;
        let max_episode_bytes = reply.max_episode_bytes;
        let reply = JoinReply::try_from(reply).map_err(|source| ClientError::Convert {
            call: "Join",
            url: self.url.clone(),
            source,
        })?;
        Ok((Joined { client, actor: reply.actor, max_episode_bytes }, reply))
    }

    /// One connection's life: opens both streams, resends what is
    /// unanswered, then sends, heartbeats, settles and reassembles until
    /// something ends it.
    async fn session(&mut self, joined: Joined, episodes: &mut mpsc::UnboundedReceiver<Envelope>) -> End {
        let Joined { mut client, actor, max_episode_bytes } = joined;
        let broken = |why: String| End::Broken { why, progress: false };
        let (out, out_rx) = mpsc::channel(OUT_QUEUE);
        let mut acks =
            match tokio::time::timeout(self.opts.request_timeout, client.push_episodes(ReceiverStream::new(out_rx)))
                .await
            {
                Ok(Ok(r)) => r.into_inner(),
                Ok(Err(status)) => return self.stream_error("PushEpisodes", status, false),
                Err(_) => return broken("the episode stream did not open in time".into()),
            };
        let have_version = self.shared.slot.get().map(|w| w.version);
        let mut weights = match client.subscribe_weights(pb::SubscribeRequest { actor_id: actor, have_version }).await {
            Ok(r) => r.into_inner(),
            Err(status) => return self.stream_error("SubscribeWeights", status, false),
        };
        for envelope in self.shared.spool.unanswered() {
            if !self.send_episode(&out, envelope, actor, max_episode_bytes).await {
                return broken("the episode stream closed while resending".into());
            }
        }

        let mut assembler = WeightsAssembler::default();
        let mut heartbeat = tokio::time::interval(HEARTBEAT);
        // After a busy stretch, one beat, not a burst of the missed ones.
        heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut progress = false;
        // A stop (SIGTERM) does not end the session: the actor's last
        // episodes and its flush still need the learner's verdicts.
        // Dropping the handle ends it.
        loop {
            tokio::select! {
                _ = self.shared.dropped.triggered() => return End::Stopped,
                next = episodes.recv() => {
                    let Some(envelope) = next else { return End::Stopped };
                    if self.sent_up_to.is_some_and(|s| envelope.origin.seq <= s) {
                        continue; // went out in the resend
                    }
                    if !self.send_episode(&out, envelope, actor, max_episode_bytes).await {
                        return End::Broken { why: "the episode stream closed".into(), progress };
                    }
                }
                _ = heartbeat.tick() => {
                    let playing_version = self.shared.playing.load(Ordering::Relaxed);
                    let beat = pb::PushRequest { kind: Some(Kind::Heartbeat(pb::Heartbeat { actor_id: actor, playing_version })) };
                    // A full queue is traffic enough to show we are alive.
                    let _ = out.try_send(beat);
                }
                ack = acks.message() => match ack {
                    Ok(Some(ack)) => match verdict_from_ack(&ack) {
                        Ok(verdict) => {
                            self.shared.spool.settle(ack.seq, &verdict);
                            progress = true;
                        }
                        Err(e) => return End::Broken { why: e.to_string(), progress },
                    },
                    Ok(None) => return End::Broken { why: "the learner ended the episode stream".into(), progress },
                    Err(status) => return self.stream_error("PushEpisodes", status, progress),
                },
                chunk = weights.message() => match chunk {
                    Ok(Some(chunk)) => match assembler.push(chunk) {
                        Ok(Some(w)) => {
                            self.shared.slot.set(Arc::new(w));
                            progress = true;
                        }
                        Ok(None) => {}
                        Err(e) => return End::Broken { why: e.to_string(), progress },
                    },
                    Ok(None) => return End::Broken { why: "the learner ended the weights stream".into(), progress },
                    Err(status) => return self.stream_error("SubscribeWeights", status, progress),
                },
            }
        }
    }

    /// Sends one episode stamped with this session's actor id; an episode
    /// over the learner's limit is dropped here (settled as oversized)
    /// rather than sent to end the stream. False if the stream is gone.
    async fn send_episode(
        &mut self,
        out: &mpsc::Sender<pb::PushRequest>,
        mut e: Envelope,
        actor: u32,
        max: u64,
    ) -> bool {
        e.origin.actor = actor;
        let seq = e.origin.seq;
        self.sent_up_to = Some(self.sent_up_to.map_or(seq, |s| s.max(seq)));
        let episode = episode_to_pb(&e);
        if max > 0 && episode.body.len() as u64 > max {
            let detail = format!("{} bytes, over the learner's limit of {max}", episode.body.len());
            tracing::warn!("episode seq {seq} not sent: {detail}");
            self.shared.spool.settle(seq, &Verdict::rejected(RejectReason::Oversized, detail));
            return true;
        }
        out.send(pb::PushRequest { kind: Some(Kind::Episode(episode)) }).await.is_ok()
    }

    /// A stream's error status: a refused episode is settled (so it is not
    /// resent forever) and the link reconnects; a refusal of the actor
    /// itself ends the link.
    fn stream_error(&self, call: &'static str, status: Status, progress: bool) -> End {
        if let Some((seq, reason)) = rejected_episode(&status) {
            tracing::warn!("the learner refused episode seq {seq}: {}", status.message());
            self.shared.spool.settle(seq, &Verdict::rejected(reason, status.message()));
            return End::Broken { why: format!("episode seq {seq} refused"), progress: true };
        }
        let e = ClientError::Call { call, url: self.url.clone(), status };
        if e.is_transient() { End::Broken { why: e.to_string(), progress } } else { End::Refused(e.into()) }
    }
}

/// The episode a push stream's final status names, if any.
fn rejected_episode(status: &Status) -> Option<(u64, RejectReason)> {
    let md = status.metadata();
    let seq = md.get(REJECTED_SEQ)?.to_str().ok()?.parse().ok()?;
    let reason = md.get(REJECT_REASON).and_then(|r| r.to_str().ok()).and_then(reason_from_name);
    Some((seq, reason.unwrap_or(RejectReason::Malformed)))
}
