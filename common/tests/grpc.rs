//! The gRPC transport against a real server on 127.0.0.1:0, with a fake
//! learner (an `Ingest` that records what it got, a fixed `StatsSource`).

#![cfg(feature = "grpc")]

use std::collections::{HashMap, HashSet};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::nets::AgentNetConfig;
use cpl_common::transport::grpc::proto as pb;
use cpl_common::transport::grpc::{
    self, GrpcActor, GrpcClientOptions, GrpcServer, GrpcServerConfig, REJECT_REASON, REJECTED_SEQ, TlsFiles,
};
use cpl_common::transport::stats::{ActorInfo, LagBucket, StatsSnapshot, StatsSource, TransportStats};
use cpl_common::transport::{
    Envelope, EpisodeSink, Ingest, JoinError, JoinReply, JoinRequest, LinkError, PROTOCOL_VERSION, RejectReason,
    RunSpec, Shutdown, TransportKind, Verdict, Weights, WeightsPublisher, WeightsSource,
};
use cpl_common::{Action, Env, ObsLayout, Rng, WorldSpec};

/// Generous: the machine is shared and slow; only a hang should hit these.
const PATIENCE: Duration = Duration::from_secs(60);

// ------------------------------------------------------------ the fakes

/// Records everything; answers like the learner would (duplicates by
/// `(incarnation, seq)`), optionally holding every `submit` until released
/// or refusing one seq as a mismatch.
#[derive(Default)]
struct FakeIngest {
    got: Mutex<Vec<(TransportKind, Envelope)>>,
    seen: Mutex<HashSet<(u64, u64)>>,
    refused: Mutex<Vec<(Option<u32>, RejectReason, String)>>,
    joins: Mutex<Vec<JoinRequest>>,
    ids: Mutex<HashMap<u64, u32>>,
    heartbeats: AtomicU64,
    /// The version named by the latest heartbeat.
    playing: AtomicU64,
    left: Mutex<Vec<u32>>,
    /// Submits that started (held or not).
    submits: AtomicU64,
    hold: Mutex<bool>,
    released: Condvar,
    mismatch_seq: Option<u64>,
    /// Hold after taking the episodes in, not before: taken, unanswered.
    hold_answers: bool,
    duplicates: AtomicU64,
}

impl FakeIngest {
    fn new() -> Arc<FakeIngest> {
        Arc::new(FakeIngest::default())
    }

    fn holding() -> Arc<FakeIngest> {
        let f = FakeIngest::default();
        *f.hold.lock().unwrap() = true;
        Arc::new(f)
    }

    /// Takes episodes in but holds the answers until released.
    fn holding_answers() -> Arc<FakeIngest> {
        let f = FakeIngest { hold_answers: true, ..FakeIngest::default() };
        *f.hold.lock().unwrap() = true;
        Arc::new(f)
    }

    fn wait_released(&self) {
        let mut held = self.hold.lock().unwrap();
        while *held {
            held = self.released.wait(held).unwrap();
        }
    }

    fn release(&self) {
        *self.hold.lock().unwrap() = false;
        self.released.notify_all();
    }

    fn accepted_seqs(&self) -> Vec<u64> {
        self.got.lock().unwrap().iter().map(|(_, e)| e.origin.seq).collect()
    }

    fn refused_reasons(&self) -> Vec<RejectReason> {
        self.refused.lock().unwrap().iter().map(|r| r.1).collect()
    }
}

fn spec() -> RunSpec {
    RunSpec {
        size: 6,
        density_max: 0.2,
        max_steps: 8,
        layout: ObsLayout::new(5, 2),
        model: AgentNetConfig::default(),
        stage1_linger: 3,
        stage1_density_max: 0.2,
        seed: 17,
        max_policy_lag: 4,
        vertex_rule: cpl_common::VertexRule::LowestIndex,
        explore_guide: 0.5,
        yield_after: 4,
        yield_radius: 5,
        ..RunSpec::example("grpc-test")
    }
}

impl Ingest for FakeIngest {
    fn join(&self, request: &JoinRequest, via: TransportKind) -> Result<JoinReply, JoinError> {
        assert_eq!(via, TransportKind::Grpc);
        if request.protocol != PROTOCOL_VERSION {
            return Err(JoinError::Protocol { actor: request.protocol, learner: PROTOCOL_VERSION });
        }
        if request.obs_encoding != cpl_common::obs::ENCODING_VERSION {
            return Err(JoinError::ObsEncoding {
                actor: request.obs_encoding,
                learner: cpl_common::obs::ENCODING_VERSION,
            });
        }
        self.joins.lock().unwrap().push(request.clone());
        let mut ids = self.ids.lock().unwrap();
        let next = ids.len() as u32 + 1;
        let actor = *ids.entry(request.incarnation).or_insert(next);
        Ok(JoinReply { actor, spec: spec() })
    }

    fn submit(&self, via: TransportKind, batch: Vec<Envelope>) -> Vec<Verdict> {
        self.submits.fetch_add(1, Ordering::SeqCst);
        if !self.hold_answers {
            self.wait_released();
        }
        let verdicts = batch
            .into_iter()
            .map(|e| {
                if Some(e.origin.seq) == self.mismatch_seq {
                    return Verdict::rejected(RejectReason::Mismatch, "not for this run");
                }
                if !self.seen.lock().unwrap().insert((e.origin.incarnation, e.origin.seq)) {
                    self.duplicates.fetch_add(1, Ordering::SeqCst);
                    return Verdict::rejected(RejectReason::Duplicate, "seen");
                }
                self.got.lock().unwrap().push((via, e));
                Verdict::Accepted
            })
            .collect();
        if self.hold_answers {
            self.wait_released();
        }
        verdicts
    }

    fn refuse(&self, _via: TransportKind, actor: Option<u32>, reason: RejectReason, detail: &str) {
        self.refused.lock().unwrap().push((actor, reason, detail.to_string()));
    }

    fn heartbeat(&self, _actor: u32, version: u64) {
        self.playing.store(version, Ordering::SeqCst);
        self.heartbeats.fetch_add(1, Ordering::SeqCst);
    }

    fn left(&self, actor: u32) {
        self.left.lock().unwrap().push(actor);
    }
}

struct FakeStats(StatsSnapshot);

impl StatsSource for FakeStats {
    fn snapshot(&self) -> StatsSnapshot {
        self.0.clone()
    }
}

/// Every field set, so a dropped field shows.
fn full_snapshot() -> StatsSnapshot {
    StatsSnapshot {
        run: "grpc-test".into(),
        stage: 2,
        finished: true,
        episodes: 11,
        env_steps: 12,
        updates: 13,
        updates_per_sec: 1.5,
        run_seconds: 2.5,
        success_rate: 0.75,
        success_window: 100,
        loss: 0.125,
        q_mean: -3.5,
        replay_episodes: 14,
        replay_bytes: 15,
        weights_version: 16,
        acknowledged: 19,
        transports: vec![TransportStats {
            kind: Some(TransportKind::Grpc),
            episodes: 17,
            bytes: 18,
            episodes_per_sec: 4.5,
            mb_per_sec: 5.5,
        }],
        policy_lag: vec![LagBucket { max_lag: 0, count: 3 }, LagBucket { max_lag: u64::MAX, count: 1 }],
        rejected: RejectReason::ALL.iter().enumerate().map(|(i, &r)| (r, i as u64)).collect(),
        actors: vec![ActorInfo {
            id: 1,
            name: "box-1".into(),
            transport: Some(TransportKind::Grpc),
            alive: true,
            last_seen_secs_ago: 0.25,
            episodes: 19,
            episodes_per_sec: 6.5,
            playing_version: 15,
        }],
    }
}

// ------------------------------------------------------------ helpers

fn start(ingest: &Arc<FakeIngest>, cfg: GrpcServerConfig, shutdown: Shutdown) -> GrpcServer {
    grpc::serve(cfg, ingest.clone(), Arc::new(FakeStats(full_snapshot())), shutdown).expect("server starts")
}

fn local() -> GrpcServerConfig {
    GrpcServerConfig::new("127.0.0.1:0".parse().unwrap())
}

fn url(server: &GrpcServer) -> String {
    format!("http://{}", server.local_addr())
}

fn request(incarnation: u64) -> JoinRequest {
    JoinRequest::new(format!("test-{incarnation}"), incarnation)
}

fn options() -> GrpcClientOptions {
    GrpcClientOptions {
        backoff_min: Duration::from_millis(20),
        backoff_max: Duration::from_millis(500),
        ..Default::default()
    }
}

/// A short two-agent episode on a 6x6 world.
fn episode(seed: u64) -> Episode {
    let inst = WorldSpec { width: 6, height: 6, density: 0.1, agents: 2 }.generate(&mut Rng::new(seed)).unwrap();
    let mut env = Env::new(&inst, 6);
    let mut rec = EpisodeRecorder::new(&env, 3, 2);
    while !env.is_done() {
        let step = env.step(&[Action::Stay, Action::Stay]);
        rec.record(&[Action::Stay, Action::Stay], &env, step.team_reward);
    }
    rec.finish(&env)
}

fn weights(version: u64, bytes: usize) -> Arc<Weights> {
    let data = (0..bytes).map(|i| (i * 31 % 251) as u8).collect();
    Arc::new(Weights { version, stage: 2, agents: 4, epsilon: 0.25, safetensors: Arc::new(data) })
}

/// A shutdown that triggers after [`PATIENCE`]: an actor waiting on
/// something that never comes fails the test instead of hanging it.
fn watchdog() -> Shutdown {
    let s = Shutdown::new();
    let fire = s.clone();
    std::thread::spawn(move || {
        std::thread::sleep(PATIENCE);
        fire.trigger();
    });
    s
}

/// Polls `cond` until it holds or [`PATIENCE`] passed.
fn eventually(what: &str, mut cond: impl FnMut() -> bool) {
    let deadline = Instant::now() + PATIENCE;
    while !cond() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

/// A raw client on the generated types, for what the actor never sends.
async fn raw(addr: SocketAddr) -> pb::learner_client::LearnerClient<tonic::transport::Channel> {
    pb::learner_client::LearnerClient::connect(format!("http://{addr}")).await.unwrap()
}

fn raw_join(incarnation: u64) -> pb::JoinRequest {
    pb::JoinRequest::from(&request(incarnation))
}

/// Pushes `messages` on a fresh stream and returns the acks and the final
/// status (`None`: the stream ended OK).
async fn raw_push(
    client: &mut pb::learner_client::LearnerClient<tonic::transport::Channel>,
    messages: Vec<pb::PushRequest>,
) -> (Vec<pb::Ack>, Option<tonic::Status>) {
    let mut acks = client.push_episodes(tokio_stream::iter(messages)).await.unwrap().into_inner();
    let mut got = Vec::new();
    loop {
        match acks.message().await {
            Ok(Some(a)) => got.push(a),
            Ok(None) => return (got, None),
            Err(s) => return (got, Some(s)),
        }
    }
}

fn raw_episode(actor: u32, seq: u64, body: Vec<u8>, e: &Episode) -> pb::PushRequest {
    pb::PushRequest {
        kind: Some(pb::push_request::Kind::Episode(pb::Episode {
            actor_id: actor,
            incarnation: 5,
            seq,
            weights_version: e.weights_version,
            stage: e.stage.into(),
            body,
        })),
    }
}

fn body(e: &Episode) -> Vec<u8> {
    let mut out = Vec::new();
    cpl_common::codec::encode_episode(e, &mut out);
    out
}

// ------------------------------------------------------------ tests

#[test]
fn episodes_are_acked_in_order_with_their_origin() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    let mut actor = GrpcActor::connect(&url(&server), request(41), options(), watchdog()).unwrap();
    assert_eq!(actor.reply().spec, spec());
    let id = actor.reply().actor;
    assert_eq!(actor.actor(), id);
    let sent: Vec<Episode> = (0..20).map(episode).collect();
    for e in &sent {
        actor.send(e.clone()).unwrap();
    }
    assert_eq!(actor.flush(PATIENCE), 0, "every episode answered");
    let got = ingest.got.lock().unwrap().clone();
    assert_eq!(got.len(), 20);
    for (i, ((via, env), e)) in got.iter().zip(&sent).enumerate() {
        assert_eq!(*via, TransportKind::Grpc);
        assert_eq!(env.origin, cpl_common::transport::Origin { actor: id, incarnation: 41, seq: i as u64 });
        assert_eq!(&env.episode, e);
    }
    assert_eq!(actor.counts().sent, 20);
    drop(actor);
    eventually("the server to see the actor leave", || ingest.left.lock().unwrap().contains(&id));
}

/// SIGTERM triggers the actor's shutdown and then flushes the spool: the
/// link must go on until every episode has its verdict.
#[test]
fn a_stopping_actor_still_gets_the_verdicts_it_waits_for() {
    let ingest = FakeIngest::holding();
    let server = start(&ingest, local(), Shutdown::new());
    let shutdown = Shutdown::new();
    let mut actor = GrpcActor::connect(&url(&server), request(43), options(), shutdown.clone()).unwrap();
    for i in 0..10 {
        actor.send(episode(i)).unwrap();
    }
    eventually("the learner to hold a submit", || ingest.submits.load(Ordering::SeqCst) > 0);
    assert!(actor.flush(Duration::from_millis(1)) > 0, "some episodes are unanswered");
    shutdown.trigger();
    // The link sees the shutdown while the learner still holds the episodes.
    std::thread::sleep(Duration::from_millis(300));
    ingest.release();
    assert_eq!(actor.flush(Duration::from_secs(20)), 0, "every episode answered after the shutdown");
    assert_eq!(ingest.accepted_seqs(), (0..10).collect::<Vec<_>>());
}

#[test]
fn weights_larger_than_the_message_limit_arrive_whole() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    let mut actor = GrpcActor::connect(&url(&server), request(42), options(), watchdog()).unwrap();
    let big = weights(7, 6 << 20);
    server.publisher().publish(big.clone()).unwrap();
    let got = actor.latest(None).unwrap().expect("the first weights");
    assert_eq!(got, big);
    assert_eq!(actor.latest(Some(7)).unwrap(), None, "nothing newer yet");
    let newer = weights(8, 5 << 20);
    server.publisher().publish(newer.clone()).unwrap();
    let mut seen = None;
    eventually("version 8", || {
        seen = actor.latest(Some(7)).unwrap();
        seen.is_some()
    });
    assert_eq!(seen.unwrap(), newer);
}

#[test]
fn a_late_subscriber_gets_the_newest_weights() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    let mut publisher = server.publisher();
    publisher.publish(weights(1, 1000)).unwrap();
    publisher.publish(weights(2, 2000)).unwrap();
    let mut actor = GrpcActor::connect(&url(&server), request(43), options(), watchdog()).unwrap();
    assert_eq!(actor.latest(None).unwrap().unwrap(), weights(2, 2000));
    // With no episode to send, the heartbeats say it is alive and what it plays.
    actor.playing(2);
    eventually("a heartbeat naming version 2", || ingest.playing.load(Ordering::SeqCst) == 2);
    let beats = ingest.heartbeats.load(Ordering::SeqCst);
    eventually("another heartbeat", || ingest.heartbeats.load(Ordering::SeqCst) > beats);
}

#[test]
fn a_malformed_body_ends_the_stream_and_the_server_serves_on() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    let e = episode(1);
    let status = runtime().block_on(async {
        let mut client = raw(server.local_addr()).await;
        let id = client.join(raw_join(5)).await.unwrap().into_inner().actor_id;
        let mut truncated = body(&e);
        truncated.truncate(truncated.len() - 3);
        let messages = vec![raw_episode(id, 0, body(&e), &e), raw_episode(id, 1, truncated, &e)];
        let (acks, status) = raw_push(&mut client, messages).await;
        assert_eq!(acks.len(), 1, "the good episode before it is acked");
        assert_eq!(acks[0].verdict, pb::Verdict::Accepted as i32);
        status.expect("an error status")
    });
    assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("seq 1") && status.message().contains("malformed"), "{}", status.message());
    assert_eq!(status.metadata().get(REJECTED_SEQ).unwrap(), "1");
    assert_eq!(status.metadata().get(REJECT_REASON).unwrap(), "malformed");
    assert_eq!(ingest.refused_reasons(), vec![RejectReason::Malformed]);
    // Others are served as before.
    let mut actor = GrpcActor::connect(&url(&server), request(44), options(), watchdog()).unwrap();
    actor.send(episode(2)).unwrap();
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(ingest.accepted_seqs(), vec![0, 0]);
}

#[test]
fn an_episode_the_learner_finds_faulty_is_dropped_and_the_rest_delivered() {
    let ingest = Arc::new(FakeIngest { mismatch_seq: Some(2), ..FakeIngest::default() });
    let server = start(&ingest, local(), Shutdown::new());
    let mut actor = GrpcActor::connect(&url(&server), request(45), options(), watchdog()).unwrap();
    for i in 0..5 {
        actor.send(episode(i)).unwrap();
    }
    assert_eq!(actor.flush(PATIENCE), 0, "seq 2 settled as rejected, not resent forever");
    assert_eq!(actor.counts().rejected, 1);
    let mut seqs = ingest.accepted_seqs();
    seqs.sort();
    assert_eq!(seqs, vec![0, 1, 3, 4]);
    assert!(ingest.joins.lock().unwrap().len() >= 2, "the actor rejoined after the error");
}

#[test]
fn an_oversized_episode_is_resource_exhausted() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, GrpcServerConfig { max_episode_bytes: 100, ..local() }, Shutdown::new());
    let e = episode(1);
    assert!(body(&e).len() > 100);
    let status = runtime().block_on(async {
        let mut client = raw(server.local_addr()).await;
        let reply = client.join(raw_join(5)).await.unwrap().into_inner();
        assert_eq!(reply.max_episode_bytes, 100);
        let (acks, status) = raw_push(&mut client, vec![raw_episode(reply.actor_id, 0, body(&e), &e)]).await;
        assert!(acks.is_empty());
        status.expect("an error status")
    });
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    assert_eq!(status.metadata().get(REJECTED_SEQ).unwrap(), "0");
    assert_eq!(ingest.refused_reasons(), vec![RejectReason::Oversized]);
    // Far over the limit, tonic refuses the message before the service
    // sees it; the status is the same (without a seq: it was not read).
    let status = runtime().block_on(async {
        let mut client = raw(server.local_addr()).await;
        let id = client.join(raw_join(5)).await.unwrap().into_inner().actor_id;
        let huge = vec![0u8; 1 << 20];
        raw_push(&mut client, vec![raw_episode(id, 1, huge, &e)]).await.1.expect("an error status")
    });
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    assert_eq!(ingest.refused_reasons(), vec![RejectReason::Oversized; 2]);
    // The actor knows the limit from its join and drops such an episode.
    let mut actor = GrpcActor::connect(&url(&server), request(46), options(), watchdog()).unwrap();
    actor.send(e).unwrap();
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(actor.counts().rejected, 1);
    assert!(ingest.accepted_seqs().is_empty());
}

#[test]
fn a_silent_push_stream_is_ended() {
    let ingest = FakeIngest::new();
    let cfg = GrpcServerConfig { idle_timeout: Duration::from_millis(300), ..local() };
    let server = start(&ingest, cfg, Shutdown::new());
    let status = runtime().block_on(async {
        let mut client = raw(server.local_addr()).await;
        let mut acks = client.push_episodes(tokio_stream::pending()).await.unwrap().into_inner();
        tokio::time::timeout(PATIENCE, acks.message()).await.expect("ended in time").expect_err("an error")
    });
    assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{status:?}");
}

#[test]
fn a_protocol_mismatch_is_refused_at_join_with_the_reason() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    let bad = JoinRequest { protocol: PROTOCOL_VERSION + 98, ..request(47) };
    match GrpcActor::connect(&url(&server), bad.clone(), options(), watchdog()) {
        Err(LinkError::Refused(why)) => assert!(why.contains(&format!("protocol version {}", bad.protocol)), "{why}"),
        Err(e) => panic!("expected a refusal, got {e:?}"),
        Ok(_) => panic!("expected a refusal, got a joined actor"),
    }
    let status = runtime().block_on(async {
        raw(server.local_addr()).await.join(pb::JoinRequest::from(&bad)).await.expect_err("refused")
    });
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
}

#[test]
fn the_token_guards_the_learner_but_not_stats_or_health() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, GrpcServerConfig { token: Some("s3cret".into()), ..local() }, Shutdown::new());
    let (no_token, wrong_token) = runtime().block_on(async {
        let mut client = raw(server.local_addr()).await;
        let none = client.join(raw_join(5)).await.expect_err("no token");
        let mut with_wrong = tonic::Request::new(raw_join(5));
        with_wrong.metadata_mut().insert("authorization", "Bearer s3creT".parse().unwrap());
        let wrong = client.join(with_wrong).await.expect_err("wrong token");
        (none.code(), wrong.code())
    });
    assert_eq!(no_token, tonic::Code::Unauthenticated);
    assert_eq!(wrong_token, tonic::Code::Unauthenticated);
    match GrpcActor::connect(&url(&server), request(48), options(), watchdog()) {
        Err(LinkError::Refused(why)) => assert!(why.contains("Bearer"), "{why}"),
        Err(e) => panic!("expected a refusal, got {e:?}"),
        Ok(_) => panic!("joined without the token"),
    }
    let opts = GrpcClientOptions { token: Some("s3cret".into()), ..options() };
    let mut actor = GrpcActor::connect(&url(&server), request(48), opts, watchdog()).unwrap();
    actor.send(episode(3)).unwrap();
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(grpc::get_stats(&url(&server), &options()).unwrap(), full_snapshot());
    assert!(grpc::check_health(&url(&server), "cpl.v1.Learner", &options()).unwrap());
}

/// A self-signed certificate for "localhost" in a fresh directory.
fn certificate(dir: &str) -> (PathBuf, TlsFiles) {
    let dir = std::env::temp_dir().join(format!("cpl-grpc-{dir}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let key = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let files = TlsFiles { cert_pem: dir.join("cert.pem"), key_pem: dir.join("key.pem") };
    std::fs::write(&files.cert_pem, key.cert.pem()).unwrap();
    std::fs::write(&files.key_pem, key.signing_key.serialize_pem()).unwrap();
    (files.cert_pem.clone(), files)
}

#[test]
fn tls_with_a_self_signed_certificate() {
    let (ca, files) = certificate("tls");
    let ingest = FakeIngest::new();
    let server = start(&ingest, GrpcServerConfig { tls: Some(files), ..local() }, Shutdown::new());
    let url = format!("https://localhost:{}", server.local_addr().port());
    let opts = GrpcClientOptions { tls_ca_pem: Some(ca), ..options() };
    let mut actor = GrpcActor::connect(&url, request(49), opts.clone(), watchdog()).unwrap();
    for i in 0..3 {
        actor.send(episode(i)).unwrap();
    }
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(ingest.accepted_seqs(), vec![0, 1, 2]);
    assert_eq!(grpc::get_stats(&url, &opts).unwrap(), full_snapshot());
    // Plaintext against the TLS port does not get through.
    let plain = format!("http://127.0.0.1:{}", server.local_addr().port());
    assert!(
        grpc::get_stats(&plain, &GrpcClientOptions { request_timeout: Duration::from_secs(5), ..options() }).is_err()
    );
}

#[test]
fn stats_round_trip_and_watch() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    assert_eq!(grpc::get_stats(&url(&server), &options()).unwrap(), full_snapshot());
    // A bare host:port is taken as http://.
    assert_eq!(grpc::get_stats(&server.local_addr().to_string(), &options()).unwrap(), full_snapshot());
    let mut seen = 0;
    grpc::watch_stats(&url(&server), &options(), Duration::from_millis(100), &watchdog(), |s| {
        assert_eq!(s, full_snapshot());
        seen += 1;
        seen < 3
    })
    .unwrap();
    assert_eq!(seen, 3);
}

#[test]
fn health_reports_serving() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    for service in ["", "cpl.v1.Learner", "cpl.v1.Stats"] {
        assert!(grpc::check_health(&url(&server), service, &options()).unwrap(), "{service:?}");
    }
    let unknown = grpc::check_health(&url(&server), "cpl.v1.Nothing", &options()).unwrap_err();
    assert!(unknown.to_string().contains("NotFound"), "{unknown}");
}

/// Asks the reflection service of version `$v` (`v1`, `v1alpha`) what it
/// serves and for the file that defines `cpl.v1.Stats`, as `grpcurl list`
/// and `grpcurl ... cpl.v1.Stats/GetStats` do; returns the service names
/// and the descriptor files' bytes.
macro_rules! reflect {
    ($v:ident, $url:expr) => {{
        use tonic_reflection::pb::$v::ServerReflectionRequest;
        use tonic_reflection::pb::$v::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::$v::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::$v::server_reflection_response::MessageResponse;
        let ask = |m| ServerReflectionRequest { host: String::new(), message_request: Some(m) };
        let requests = vec![
            ask(MessageRequest::ListServices(String::new())),
            ask(MessageRequest::FileContainingSymbol("cpl.v1.Stats".into())),
        ];
        runtime().block_on(async {
            let channel = tonic::transport::Endpoint::from_shared($url).unwrap().connect().await.unwrap();
            let mut stream = ServerReflectionClient::new(channel)
                .server_reflection_info(tokio_stream::iter(requests))
                .await
                .unwrap()
                .into_inner();
            let (mut names, mut files) = (Vec::new(), Vec::new());
            while let Some(r) = stream.message().await.unwrap() {
                match r.message_response {
                    Some(MessageResponse::ListServicesResponse(l)) => {
                        names.extend(l.service.into_iter().map(|s| s.name))
                    }
                    Some(MessageResponse::FileDescriptorResponse(f)) => files.extend(f.file_descriptor_proto),
                    other => panic!("unexpected reflection answer {other:?}"),
                }
            }
            (names, files)
        })
    }};
}

#[test]
fn reflection_v1_and_v1alpha_list_the_services() {
    let ingest = FakeIngest::new();
    let server = start(&ingest, local(), Shutdown::new());
    for (names, files) in [reflect!(v1, url(&server)), reflect!(v1alpha, url(&server))] {
        for name in ["cpl.v1.Learner", "cpl.v1.Stats", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == name), "{name} missing from {names:?}");
        }
        assert!(files.iter().any(|f| f.windows(9).any(|w| w == b"cpl.proto")), "no cpl.proto descriptor");
    }
}

/// Sends `n` episodes through an actor to a server on `held` (an ingest
/// that holds), stops the server once `stuck(held)` says the ingest is
/// holding, then releases it: its answers go nowhere. Returns the actor,
/// with every episode unanswered, and the address to restart on.
fn stranded(
    held: &Arc<FakeIngest>,
    incarnation: u64,
    n: u64,
    stuck: impl Fn(&FakeIngest) -> bool,
) -> (GrpcActor, SocketAddr) {
    let server = start(held, local(), Shutdown::new());
    let mut actor = GrpcActor::connect(&url(&server), request(incarnation), options(), watchdog()).unwrap();
    for i in 0..n {
        actor.send(episode(i)).unwrap();
    }
    eventually("the ingest to hold", || stuck(held));
    let addr = server.local_addr();
    server.stop().unwrap();
    held.release();
    (actor, addr)
}

#[test]
fn an_actor_reconnects_to_a_restarted_server_and_resends_what_was_unanswered() {
    let first = FakeIngest::holding();
    let (mut actor, addr) = stranded(&first, 50, 5, |f| f.submits.load(Ordering::SeqCst) > 0);
    assert_eq!(actor.counts().waiting, 5, "nothing was acknowledged");

    let second = FakeIngest::new();
    let restarted = start(&second, GrpcServerConfig::new(addr), Shutdown::new());
    for i in 5..8 {
        actor.send(episode(i)).unwrap();
    }
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(second.accepted_seqs(), (0..8).collect::<Vec<_>>(), "resent in order, then the new ones");
    let joins = second.joins.lock().unwrap().clone();
    assert!(!joins.is_empty() && joins.iter().all(|j| j.incarnation == 50 && j.name == "test-50"), "{joins:?}");
    drop(restarted);
}

#[test]
fn an_episode_taken_in_but_not_acked_comes_again_and_is_answered_duplicate() {
    let ingest = FakeIngest::holding_answers();
    let (mut actor, addr) = stranded(&ingest, 54, 4, |f| !f.accepted_seqs().is_empty());
    // The learner comes back with what it had logged (the same ingest).
    let _restarted = start(&ingest, GrpcServerConfig::new(addr), Shutdown::new());
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(ingest.accepted_seqs(), vec![0, 1, 2, 3], "each taken in once");
    assert!(ingest.duplicates.load(Ordering::SeqCst) >= 1, "the resent ones were recognised");
    assert_eq!(actor.counts().rejected, 0, "a duplicate is no fault");
}

#[test]
fn connect_waits_for_a_learner_that_is_not_up_yet() {
    let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let connecting =
        std::thread::spawn(move || GrpcActor::connect(&format!("http://{addr}"), request(52), options(), watchdog()));
    // Let it fail a few times first.
    std::thread::sleep(Duration::from_millis(200));
    let ingest = FakeIngest::new();
    let _server = start(&ingest, GrpcServerConfig::new(addr), Shutdown::new());
    let mut actor = connecting.join().unwrap().expect("joined once the learner came up");
    actor.send(episode(1)).unwrap();
    assert_eq!(actor.flush(PATIENCE), 0);
    assert_eq!(ingest.accepted_seqs(), vec![0]);
}

#[test]
fn a_shutdown_while_connecting_gives_up() {
    let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let shutdown = Shutdown::new();
    let connecting = {
        let shutdown = shutdown.clone();
        std::thread::spawn(move || GrpcActor::connect(&format!("http://{addr}"), request(53), options(), shutdown))
    };
    shutdown.trigger();
    assert!(matches!(connecting.join().unwrap(), Err(LinkError::Shutdown)));
}

#[test]
fn the_run_shutdown_stops_server_and_actor() {
    let ingest = FakeIngest::new();
    let shutdown = Shutdown::new();
    let server = start(&ingest, local(), shutdown.clone());
    let mut actor = GrpcActor::connect(&url(&server), request(51), options(), shutdown.clone()).unwrap();
    let waiter = std::thread::spawn(move || actor.latest(None));
    shutdown.trigger();
    assert_eq!(waiter.join().unwrap(), Err(LinkError::Shutdown));
    server.wait().unwrap();
}
