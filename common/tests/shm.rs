//! The iceoryx2 transport end to end: real services in /dev/shm, the
//! learner's end against a fake [`Ingest`], actors in threads and (for the
//! SIGKILL test) in a child process: this test binary run again with
//! `CPL_SHM_CHILD_RUN` set, filtered to `child_actor`.
#![cfg(feature = "shm")]

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::transport::shm::{ShmActor, ShmActorConfig, ShmConfig, ShmServer, wire};
use cpl_common::transport::{
    Envelope, EpisodeSink, Ingest, JoinError, JoinReply, JoinRequest, PROTOCOL_VERSION, RejectReason, RunSpec,
    Shutdown, TransportKind, Verdict, Weights, WeightsPublisher, WeightsSource,
};
use cpl_common::{Action, Env, Rng, WorldSpec};

/// Generous: the machine is shared and the tests run in parallel.
const LONG: Duration = Duration::from_secs(60);

fn run_name(test: &str) -> String {
    format!("test-{}-{test}", std::process::id())
}

fn episode(seed: u64, steps: u32) -> Episode {
    let inst = WorldSpec { width: 6, height: 6, density: 0.1, agents: 2 }.generate(&mut Rng::new(seed)).unwrap();
    let mut env = Env::new(&inst, steps);
    let mut rec = EpisodeRecorder::new(&env, 0, 2);
    while !env.is_done() {
        let a = [Action::Stay, Action::Stay];
        let step = env.step(&a);
        rec.record(&a, &env, step.team_reward);
    }
    rec.finish(&env)
}

fn spec(run: &str) -> RunSpec {
    RunSpec {
        size: 6,
        density_min: 0.1,
        density_max: 0.1,
        max_steps: 4,
        stage1_density_min: 0.1,
        stage1_density_max: 0.1,
        vertex_rule: cpl_common::VertexRule::LowestIndex,
        explore_guide: 0.5,
        yield_after: 4,
        yield_radius: 5,
        ..RunSpec::example(run)
    }
}

fn request(name: &str, incarnation: u64) -> JoinRequest {
    JoinRequest::new(name, incarnation)
}

fn wait_until(timeout: Duration, mut done: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    done()
}

#[derive(Default)]
struct Log {
    ids: HashMap<u64, u32>,
    accepted: Vec<Envelope>,
    refused: Vec<(Option<u32>, RejectReason, String)>,
    heartbeats: Vec<(u32, u64)>,
    left: Vec<u32>,
}

/// Accepts everything new, once; holds a batch back (blocks in `submit`)
/// once `quota` episodes are accepted, until released.
struct FakeIngest {
    run: String,
    quota: usize,
    log: Mutex<Log>,
    released: Mutex<bool>,
    wake: Condvar,
}

impl FakeIngest {
    fn new(run: &str) -> Arc<FakeIngest> {
        FakeIngest::holding_after(run, usize::MAX)
    }

    fn holding_after(run: &str, quota: usize) -> Arc<FakeIngest> {
        Arc::new(FakeIngest {
            run: run.into(),
            quota,
            log: Mutex::default(),
            released: Mutex::new(false),
            wake: Condvar::new(),
        })
    }

    fn release(&self) {
        *self.released.lock().unwrap() = true;
        self.wake.notify_all();
    }

    fn log(&self) -> std::sync::MutexGuard<'_, Log> {
        self.log.lock().unwrap()
    }

    /// In increasing order: the server judges batches on several threads,
    /// so one actor's episodes may be taken out of the order sent.
    fn accepted_seqs(&self, actor: u32) -> Vec<u64> {
        let mut seqs: Vec<u64> =
            self.log().accepted.iter().filter(|e| e.origin.actor == actor).map(|e| e.origin.seq).collect();
        seqs.sort_unstable();
        seqs
    }
}

impl Ingest for FakeIngest {
    fn join(&self, request: &JoinRequest, via: TransportKind) -> Result<JoinReply, JoinError> {
        assert_eq!(via, TransportKind::Shm);
        if request.protocol != PROTOCOL_VERSION {
            return Err(JoinError::Protocol { actor: request.protocol, learner: PROTOCOL_VERSION });
        }
        let mut log = self.log();
        let next = log.ids.len() as u32 + 1;
        let actor = *log.ids.entry(request.incarnation).or_insert(next);
        Ok(JoinReply { actor, spec: spec(&self.run) })
    }

    fn submit(&self, via: TransportKind, batch: Vec<Envelope>) -> Vec<Verdict> {
        assert_eq!(via, TransportKind::Shm);
        if self.log().accepted.len() + batch.len() > self.quota {
            let mut released = self.released.lock().unwrap();
            while !*released {
                released = self.wake.wait(released).unwrap();
            }
        }
        let mut log = self.log();
        batch
            .into_iter()
            .map(|e| {
                let seen = log
                    .accepted
                    .iter()
                    .any(|a| a.origin.incarnation == e.origin.incarnation && a.origin.seq == e.origin.seq);
                if seen {
                    Verdict::rejected(RejectReason::Duplicate, "seen")
                } else if !log.ids.values().any(|&id| id == e.origin.actor) {
                    Verdict::rejected(RejectReason::UnknownActor, "never joined")
                } else {
                    log.accepted.push(e);
                    Verdict::Accepted
                }
            })
            .collect()
    }

    fn refuse(&self, via: TransportKind, actor: Option<u32>, reason: RejectReason, detail: &str) {
        assert_eq!(via, TransportKind::Shm);
        self.log().refused.push((actor, reason, detail.into()));
    }

    fn heartbeat(&self, actor: u32, version: u64) {
        self.log().heartbeats.push((actor, version));
    }

    fn left(&self, actor: u32) {
        self.log().left.push(actor);
    }
}

fn server(run: &str, ingest: &Arc<FakeIngest>) -> ShmServer {
    let mut cfg = ShmConfig::new(run);
    cfg.max_episode_bytes = 2000;
    ShmServer::start(cfg, ingest.clone(), Shutdown::new()).expect("the shm server starts")
}

fn actor(run: &str, name: &str, incarnation: u64, shutdown: &Shutdown) -> ShmActor {
    ShmActor::connect(ShmActorConfig::new(run), request(name, incarnation), shutdown.clone()).expect("the actor joins")
}

/// Sends the episodes numbered `seqs` (each one's seed is its number).
fn push(actor: &mut ShmActor, seqs: std::ops::Range<u64>) {
    for i in seqs {
        actor.send(episode(i, 4)).expect("the episode is spooled");
    }
}

/// A learner for a run of this test's own, and a shutdown for its actors.
fn learner(test: &str) -> (String, Arc<FakeIngest>, ShmServer, Shutdown) {
    let run = run_name(test);
    let ingest = FakeIngest::new(&run);
    let server = server(&run, &ingest);
    (run, ingest, server, Shutdown::new())
}

#[test]
fn episodes_arrive_in_order_stamped_and_every_one_gets_its_verdict() {
    let (run, ingest, _server, shutdown) = learner("basic");
    let mut a = actor(&run, "basic", 0xb0b, &shutdown);
    assert_eq!(a.reply().spec, spec(&run), "the run spec crosses whole");
    a.playing(7);
    push(&mut a, 0..50);
    assert_eq!(a.flush(LONG), 0, "every episode has its verdict");
    let id = a.reply().actor;
    assert_eq!(ingest.accepted_seqs(id), (0..50).collect::<Vec<_>>());
    assert!(
        ingest.log().accepted.iter().all(|e| e.origin.incarnation == 0xb0b && e.episode == episode(e.origin.seq, 4))
    );
    assert!(wait_until(LONG, || ingest.log().heartbeats.contains(&(id, 7))), "a heartbeat carries the version");
    assert_eq!(a.counts().rejected, 0);
}

fn weights(version: u64, bytes: usize) -> Arc<Weights> {
    let safetensors = (0..bytes).map(|i| (i as u64 * 31 + version) as u8).collect();
    Arc::new(Weights { version, stage: 2, agents: 4, epsilon: 0.25, safetensors: Arc::new(safetensors) })
}

#[test]
fn large_weights_arrive_intact_and_a_late_joiner_gets_the_newest() {
    let run = run_name("weights");
    let ingest = FakeIngest::new(&run);
    let server = server(&run, &ingest);
    let mut publisher = server.publisher();
    let shutdown = Shutdown::new();
    let mut early = actor(&run, "early", 1, &shutdown);
    let first = weights(1, 6 << 20);
    publisher.publish(first.clone()).unwrap();
    assert_eq!(early.latest(None).unwrap().as_deref(), Some(&*first));
    assert_eq!(early.latest(Some(1)).unwrap(), None);
    // Larger than the first: the publisher's slice has to grow.
    let second = weights(2, (6 << 20) + 300_000);
    publisher.publish(second.clone()).unwrap();
    let mut got = None;
    assert!(wait_until(LONG, || {
        got = early.latest(Some(1)).unwrap();
        got.is_some()
    }));
    assert_eq!(got.as_deref(), Some(&*second));
    let mut late = actor(&run, "late", 2, &shutdown);
    assert_eq!(late.latest(None).unwrap().as_deref(), Some(&*second));
}

/// A raw iceoryx2 client on the episodes service, sending whatever bytes.
fn raw_verdict(run: &str, bytes: &[u8]) -> Verdict {
    cpl_common::transport::shm::send_raw_episode(run, bytes, LONG).expect("a verdict for raw bytes")
}

#[test]
fn malformed_and_oversized_episodes_are_refused_and_the_server_keeps_serving() {
    let (run, ingest, _server, shutdown) = learner("malformed");
    let mut a = actor(&run, "good", 5, &shutdown);
    let id = a.reply().actor;

    let mut garbage = id.to_le_bytes().to_vec();
    garbage.extend_from_slice(&[0xff; 40]);
    let v = raw_verdict(&run, &garbage);
    assert!(matches!(v, Verdict::Rejected { reason: RejectReason::Malformed, .. }), "{v:?}");
    let v = raw_verdict(&run, &[7; 3000]);
    assert!(matches!(v, Verdict::Rejected { reason: RejectReason::Oversized, .. }), "{v:?}");
    {
        let log = ingest.log();
        assert_eq!(log.refused.len(), 2);
        assert_eq!((log.refused[0].0, log.refused[0].1), (Some(id), RejectReason::Malformed));
        assert_eq!((log.refused[1].0, log.refused[1].1), (None, RejectReason::Oversized));
    }

    // The actor refuses to send what the learner would refuse.
    let big = episode(1, 200);
    match a.send(big) {
        Err(cpl_common::transport::LinkError::Refused(m)) => {
            assert!(m.contains("over the learner's shm limit"), "{m}")
        }
        other => panic!("an oversized episode was not refused: {other:?}"),
    }
    push(&mut a, 0..5);
    assert_eq!(a.flush(LONG), 0);
    assert_eq!(ingest.accepted_seqs(id), (0..5).collect::<Vec<_>>());
}

#[test]
fn two_actors_are_served_at_once() {
    let (run, ingest, _server, shutdown) = learner("two");
    let threads: Vec<_> = (0..2u64)
        .map(|k| {
            let (run, shutdown) = (run.clone(), shutdown.clone());
            std::thread::spawn(move || {
                let mut a = actor(&run, &format!("actor{k}"), 100 + k, &shutdown);
                push(&mut a, 0..30);
                assert_eq!(a.flush(LONG), 0);
                a.reply().actor
            })
        })
        .collect();
    let ids: Vec<u32> = threads.into_iter().map(|t| t.join().unwrap()).collect();
    assert_ne!(ids[0], ids[1]);
    for &id in &ids {
        assert_eq!(ingest.accepted_seqs(id), (0..30).collect::<Vec<_>>());
    }
    // Both actors were dropped: their nodes are gone, so they have left.
    assert!(wait_until(LONG, || ids.iter().all(|id| ingest.log().left.contains(id))));
}

/// Not a test on its own: the body of the child process the SIGKILL test
/// starts. Joins, sends a few episodes, says so, and waits to be killed.
#[test]
fn child_actor() {
    let Ok(run) = std::env::var("CPL_SHM_CHILD_RUN") else {
        return;
    };
    let shutdown = Shutdown::new();
    let mut a = actor(&run, "child", 0xc41d, &shutdown);
    push(&mut a, 0..5);
    assert_eq!(a.flush(LONG), 0);
    println!("READY {}", a.reply().actor);
    std::thread::sleep(LONG);
}

/// Starts this test binary again as `child` (a `child_*` test below),
/// with `CPL_SHM_CHILD_RUN=run`, and waits for its `READY <n>` line.
fn spawn_child(child: &str, run: &str) -> (std::process::Child, u32) {
    let mut process = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", child, "--nocapture", "--test-threads=1"])
        .env("CPL_SHM_CHILD_RUN", run)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(process.stdout.take().unwrap()).lines();
    let mut said = Vec::new();
    loop {
        let Some(Ok(line)) = lines.next() else {
            let _ = process.kill();
            let _ = process.wait();
            panic!("the child ended without READY: {said:#?}")
        };
        // libtest prints the test's name on the same line.
        if let Some((_, n)) = line.split_once("READY ") {
            return (process, n.trim().parse().unwrap());
        }
        said.push(line);
    }
}

#[test]
fn an_actor_killed_with_sigkill_leaves_and_the_others_keep_being_served() {
    let (run, ingest, _server, shutdown) = learner("sigkill");
    let mut stayer = actor(&run, "stayer", 1, &shutdown);

    let (mut child, child_id) = spawn_child("child_actor", &run);
    assert_eq!(ingest.accepted_seqs(child_id).len(), 5);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    assert!(wait_until(LONG, || ingest.log().left.contains(&child_id)), "the dead actor's node is noticed");
    push(&mut stayer, 0..10);
    assert_eq!(stayer.flush(LONG), 0);
    let mut newcomer = actor(&run, "newcomer", 3, &shutdown);
    push(&mut newcomer, 0..10);
    assert_eq!(newcomer.flush(LONG), 0);
    assert_eq!(ingest.accepted_seqs(newcomer.reply().actor).len(), 10);
    // Still served after the newcomer's node creation cleaned up the dead node.
    push(&mut stayer, 10..20);
    assert_eq!(stayer.flush(LONG), 0);
    assert_eq!(ingest.accepted_seqs(stayer.reply().actor).len(), 20);
    assert!(!ingest.log().left.contains(&stayer.reply().actor));
}

/// SIGTERM triggers the run's shutdown and then flushes the spool: the
/// session must outlive the shutdown until every episode has its verdict.
#[test]
fn a_stopping_actor_still_gets_the_verdicts_it_waits_for() {
    let run = run_name("drain");
    let ingest = FakeIngest::holding_after(&run, 3);
    let _server = server(&run, &ingest);
    let shutdown = Shutdown::new();
    let mut a = actor(&run, "drain", 0xd7a1, &shutdown);
    let id = a.reply().actor;
    push(&mut a, 0..10);
    // The learner answers at most 3, whatever the batching, then holds.
    std::thread::sleep(Duration::from_millis(500));
    assert!(ingest.accepted_seqs(id).len() <= 3);
    assert!(a.flush(Duration::from_millis(1)) > 0, "some episodes are unanswered");
    shutdown.trigger();
    // The session sees the shutdown while the learner still holds the rest.
    std::thread::sleep(Duration::from_millis(300));
    ingest.release();
    // The episode an actor was playing when the signal came, finished after it.
    push(&mut a, 10..11);
    assert_eq!(a.flush(Duration::from_secs(20)), 0, "every episode answered after the shutdown");
    assert_eq!(ingest.accepted_seqs(id), (0..11).collect::<Vec<_>>());
    drop(a);
    assert!(wait_until(LONG, || ingest.log().left.contains(&id)), "the actor leaves once dropped");
}

#[test]
fn a_restarted_learner_gets_its_actor_back_with_the_unanswered_episodes() {
    let run = run_name("restart");
    let first = FakeIngest::holding_after(&run, 3);
    let server1 = server(&run, &first);
    let shutdown = Shutdown::new();
    let mut a = actor(&run, "faithful", 42, &shutdown);
    let id1 = a.reply().actor;
    push(&mut a, 0..10);
    // The first learner answers a few, then holds the rest back.
    // Whatever the batching, at most 3 are answered; let them be.
    std::thread::sleep(Duration::from_millis(500));
    let answered = first.accepted_seqs(id1);
    assert!(answered.len() <= 3);
    assert!(a.flush(Duration::from_millis(1)) > 0, "some episodes are unanswered");
    drop(server1);

    let second = FakeIngest::new(&run);
    let _server2 = server(&run, &second);
    assert_eq!(a.flush(LONG), 0, "the unanswered episodes reach the new learner");
    first.release();
    assert!(a.rejoins() >= 1);
    let log = second.log();
    let id2 = log.ids[&42];
    assert_eq!(a.actor(), id2);
    let resent: Vec<u64> = log.accepted.iter().map(|e| e.origin.seq).collect();
    assert!(log.accepted.iter().all(|e| e.origin.actor == id2 && e.origin.incarnation == 42));
    assert!(resent.windows(2).all(|w| w[0] < w[1]), "resent in order: {resent:?}");
    let mut all: Vec<u64> = answered.iter().chain(&resent).copied().collect();
    all.sort();
    all.dedup();
    assert_eq!(all, (0..10).collect::<Vec<_>>());
}

/// The body of the learner process the learner SIGKILL test starts: serves
/// with an ingest that answers two episodes, then holds the rest back.
#[test]
fn child_learner() {
    let Ok(run) = std::env::var("CPL_SHM_CHILD_RUN") else {
        return;
    };
    let _server = server(&run, &FakeIngest::holding_after(&run, 2));
    println!("READY 0");
    std::thread::sleep(LONG);
}

#[test]
fn a_learner_killed_with_sigkill_is_replaced_and_gets_the_unanswered_episodes() {
    let run = run_name("learner-kill");
    let (mut learner, _) = spawn_child("child_learner", &run);
    let shutdown = Shutdown::new();
    let mut a = actor(&run, "survivor", 77, &shutdown);
    push(&mut a, 0..8);
    // At most two are answered, whatever the batching; let them be.
    std::thread::sleep(Duration::from_millis(500));
    assert!(a.counts().waiting >= 6);
    learner.kill().unwrap(); // SIGKILL: its node, ports and services stay behind
    learner.wait().unwrap();

    // The new learner cleans up the dead one's resources and takes over.
    let ingest = FakeIngest::new(&run);
    let _server = server(&run, &ingest);
    assert_eq!(a.flush(LONG), 0, "the unanswered episodes reach the new learner");
    assert!(a.rejoins() >= 1);
    let id = ingest.log().ids[&77];
    let seqs = ingest.accepted_seqs(id);
    assert!(seqs.len() >= 6 && seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    assert_eq!(seqs.last(), Some(&7));
    // And the new learner serves new episodes.
    a.send(episode(8, 4)).unwrap();
    assert_eq!(a.flush(LONG), 0);
    assert_eq!(ingest.accepted_seqs(id).last(), Some(&8));
}

#[test]
fn a_spool_larger_than_the_learners_in_flight_limit_is_refused_at_connect() {
    let (run, _ingest, _server, shutdown) = learner("spool-limit");
    let mut cfg = ShmActorConfig::new(&run);
    cfg.spool_capacity = ShmConfig::new(&run).max_in_flight + 1;
    match ShmActor::connect(cfg, request("greedy", 9), shutdown) {
        Err(cpl_common::transport::LinkError::Refused(m)) => {
            assert!(m.contains("in flight"), "{m}")
        }
        Err(e) => panic!("refused for the wrong reason: {e}"),
        Ok(_) => panic!("an actor whose spool the learner cannot take joined"),
    }
}

#[test]
fn a_protocol_mismatch_is_refused_with_the_learners_reason() {
    let (run, _ingest, _server, shutdown) = learner("protocol");
    let mut req = request("old", 10);
    req.protocol = PROTOCOL_VERSION + 1;
    match ShmActor::connect(ShmActorConfig::new(&run), req, shutdown) {
        Err(cpl_common::transport::LinkError::Refused(m)) => {
            assert!(m.contains("protocol version"), "{m}")
        }
        Err(e) => panic!("refused for the wrong reason: {e}"),
        Ok(_) => panic!("an actor of another protocol joined"),
    }
}

#[test]
fn a_second_learner_for_a_run_is_refused() {
    let (run, _ingest, _server, _shutdown) = learner("second");
    let other = FakeIngest::new(&run);
    match ShmServer::start(ShmConfig::new(&run), other, Shutdown::new()) {
        Err(e) => assert!(e.to_string().contains("already has a live learner"), "{e}"),
        Ok(_) => panic!("two learners serve one run"),
    }
}

#[test]
fn wire_decoders_refuse_every_truncation_without_panicking() {
    let mut b = Vec::new();
    wire::encode_join_request(&request("trunc", 3), &mut b);
    assert_eq!(wire::decode_join_request(&b).unwrap(), request("trunc", 3));
    for n in 0..16 {
        assert!(wire::decode_join_request(&b[..n]).is_err());
    }
    let joined = wire::Joined { reply: JoinReply { actor: 4, spec: spec("trunc") }, max_episode_bytes: 99 };
    wire::encode_join_reply(&Ok(joined.clone()), &mut b);
    assert_eq!(wire::decode_join_reply(&b).unwrap(), Ok(joined));
    for n in 0..b.len() {
        assert!(wire::decode_join_reply(&b[..n]).is_err(), "a join reply cut at {n} decodes");
    }
    let v = Verdict::rejected(RejectReason::Stale, "é".repeat(300));
    wire::encode_verdict(&v, &mut b);
    assert!(b.len() <= wire::MAX_VERDICT);
    assert!(matches!(wire::decode_verdict(&b).unwrap(), Verdict::Rejected { reason: RejectReason::Stale, .. }));
    assert!(wire::decode_verdict(&[]).is_err() && wire::decode_verdict(&[1, 200]).is_err());
    assert!(wire::Heartbeat::decode(&[0; wire::HEARTBEAT_LEN - 1]).is_err());
    let w = weights(3, 10);
    let mut sample = wire::weights_header(&w).to_vec();
    sample.extend_from_slice(&w.safetensors);
    assert_eq!(wire::decode_weights(&sample).unwrap(), *w);
    for n in 0..wire::WEIGHTS_HEADER {
        assert!(wire::decode_weights(&sample[..n]).is_err());
    }
}
