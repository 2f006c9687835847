//! Many actors and a hard kill (issue 38): one `cpl-learner serve` with 64
//! `cpl-actor run` processes over both transports, a quarter of them
//! killed; and a learner killed with SIGKILL under four clients of the
//! test's own, whose every answer is known, resumed and held to what it
//! told them.

mod support;

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cpl_common::episode::EpisodeRecorder;
use cpl_common::transport::grpc::proto as pb;
use cpl_common::transport::grpc::{GrpcClientOptions, get_stats};
use cpl_common::transport::stats::StatsSnapshot;
use cpl_common::transport::{PROTOCOL_VERSION, RejectReason, TransportKind};
use cpl_common::{Action, Env, Rng, WorldSpec};
use support::procs::*;
use support::tmp;

/// A GetStats call slower than this fails the fan-in test.
const PROMPT: Duration = Duration::from_secs(2);

/// Times a GetStats call every quarter second on a thread of its own, for
/// as long as it lives: the slowest call, the mean, and any failure.
struct StatsProbe {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Probed>>,
}

#[derive(Debug, Default)]
struct Probed {
    /// When each call ended, and how long it took.
    calls: Vec<(Instant, Duration)>,
    errors: Vec<String>,
}

impl Probed {
    /// The calls that ended in `from..to`: how many, the mean and the
    /// slowest, in ms.
    fn between(&self, from: Instant, to: Instant) -> (usize, f64, f64) {
        let took: Vec<f64> =
            self.calls.iter().filter(|c| c.0 >= from && c.0 < to).map(|c| c.1.as_secs_f64() * 1e3).collect();
        let mean = took.iter().sum::<f64>() / took.len().max(1) as f64;
        (took.len(), mean, took.iter().copied().fold(0.0, f64::max))
    }

    /// The calls slower than [`PROMPT`], as seconds after `t0` (when
    /// each ended) and ms taken.
    fn slow(&self, t0: Instant) -> Vec<(f64, f64)> {
        let slow = self.calls.iter().filter(|c| c.1 > PROMPT);
        slow.map(|c| (c.0.duration_since(t0).as_secs_f64(), c.1.as_secs_f64() * 1e3)).collect()
    }
}

impl StatsProbe {
    fn start(url: &str) -> StatsProbe {
        let stop = Arc::new(AtomicBool::new(false));
        let (url, halt) = (url.to_string(), stop.clone());
        let thread = std::thread::spawn(move || {
            let opts = GrpcClientOptions::default();
            let (mut p, began) = (Probed::default(), Instant::now());
            while !halt.load(Ordering::Relaxed) {
                let t = Instant::now();
                let answer = get_stats(&url, &opts);
                p.calls.push((Instant::now(), t.elapsed()));
                if let Err(e) = answer {
                    p.errors.push(format!("{:.1} s in: {e}", began.elapsed().as_secs_f64()));
                }
                std::thread::sleep(Duration::from_millis(250));
            }
            p
        });
        StatsProbe { stop, thread: Some(thread) }
    }

    fn finish(mut self) -> Probed {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap()
    }
}

impl Drop for StatsProbe {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn faults(s: &StatsSnapshot) -> u64 {
    s.rejected.iter().filter(|r| r.0.is_fault()).map(|r| r.1).sum()
}

fn alive(s: &StatsSnapshot) -> usize {
    s.actors.iter().filter(|a| a.alive).count()
}

const MB: f64 = 1e6;

/// Reconnects an actor's log reports (a link that gave the learner up).
fn reconnects(a: &Proc) -> usize {
    a.log().matches("reconnecting").count()
}

/// 64 actor processes, 32 over shared memory and 32 over gRPC, on one
/// learner sized for 64 (`transport.max_actors`, which also sizes the
/// iceoryx2 services), started in waves of eight: all join and deliver, a
/// 65th is refused, a quarter killed with SIGKILL (8 of each transport)
/// are shown gone while the other 48 keep delivering, GetStats answers
/// within 2 s throughout, and the learner's resident memory stays bounded.
#[test]
fn sixty_four_actors_over_both_transports_join_deliver_and_a_killed_quarter_is_shown_gone() {
    let began = Instant::now();
    let root = tmp("fan-in");
    let shm = shm_name("fan-in");
    let cfg = config_with(&root, |c| {
        c.transport.max_actors = 64;
        // A live actor starved of the cpu for a while on a busy machine
        // is not gone; a killed one is shown gone after this at the latest.
        c.transport.actor_timeout_secs = 5.0;
    });
    let (mut learner, url) = serve_config(&root, &cfg, &["--shm", &shm], &[], "1");
    let probe = StatsProbe::start(&url);
    let names: Vec<(String, TransportKind)> = (0..32)
        .flat_map(|i| [(format!("s{i:02}"), TransportKind::Shm), (format!("g{i:02}"), TransportKind::Grpc)])
        .collect();
    let target = |kind: TransportKind| match kind {
        TransportKind::Shm => vec!["--shm", shm.as_str()],
        _ => vec!["--learner", url.as_str()],
    };
    // Eight at a time (four of each), as a fleet comes up: 64 processes
    // starting at once on two cores starve everything for half a minute.
    let mut actors: HashMap<String, Proc> = HashMap::new();
    for wave in names.chunks(8) {
        for (n, kind) in wave {
            actors.insert(n.clone(), actor(&root, n, &target(*kind), &[]));
        }
        let want = actors.len();
        wait_for_within(Duration::from_secs(60), &url, &format!("{want} actors in"), &learner, |s| alive(s) == want);
    }
    let joined = Instant::now();
    let s = stats(&url);
    for (name, kind) in &names {
        let a = actor_named(&s, name).unwrap_or_else(|| panic!("{name} is not in the stats: {:?}", s.actors));
        assert_eq!(a.transport, Some(*kind), "{name}");
    }
    assert_eq!(s.actors.len(), 64, "one row per actor: {:?}", s.actors);
    let id_of: HashMap<String, u32> = names.iter().map(|(n, _)| (n.clone(), actor_named(&s, n).unwrap().id)).collect();

    // Every one of them delivers.
    let s = wait_for_within(Duration::from_secs(180), &url, "episodes from every actor", &learner, |s| {
        names.iter().all(|(n, _)| actor_named(s, n).is_some_and(|a| a.episodes >= 2))
    });
    let delivering = Instant::now();
    let rss_first = learner.rss_bytes();
    let accepted_first = accepted(&s);

    // A 65th is refused with the reason, over shared memory, whose
    // services are sized for 64.
    let mut over = actor(&root, "over", &target(TransportKind::Shm), &[]);
    assert!(!over.wait().success(), "a 65th actor was let in: {}", over.log());
    assert!(over.log().contains("at most 64"), "{}", over.log());

    // A quarter killed, half of each transport.
    let doomed: Vec<String> = (0..8).flat_map(|i| [format!("s{i:02}"), format!("g{i:02}")]).collect();
    let before = stats(&url);
    for n in &doomed {
        actors.get_mut(n).unwrap().kill();
    }
    let killed_at = Instant::now();
    let doomed_ids: HashSet<u32> = doomed.iter().map(|n| id_of[n]).collect();
    let survivors: Vec<&String> = names.iter().map(|(n, _)| n).filter(|n| !doomed.contains(n)).collect();
    let s = wait_for_within(Duration::from_secs(60), &url, "the killed actors shown gone", &learner, |s| {
        s.actors.iter().filter(|a| doomed_ids.contains(&a.id)).all(|a| !a.alive)
    });
    let gone_after = killed_at.elapsed();
    assert!(gone_after < Duration::from_secs(30), "the killed actors took {gone_after:?} to be shown gone: {:?}", s.actors);
    // The rest keep delivering, each of them, and are shown alive.
    let at_kill: HashMap<u32, u64> = before.actors.iter().map(|a| (a.id, a.episodes)).collect();
    let s = wait_for_within(Duration::from_secs(180), &url, "every survivor delivering after the kill", &learner, |s| {
        survivors.iter().all(|n| actor_named(s, n).is_some_and(|a| a.alive && a.episodes > at_kill[&a.id]))
            && s.actors.iter().filter(|a| doomed_ids.contains(&a.id)).all(|a| !a.alive)
    });
    let survived = killed_at.elapsed();
    let after_kill = accepted(&s);

    // Steady state with 48, long enough to see the memory move.
    let steady_until = Instant::now() + Duration::from_secs(30);
    while Instant::now() < steady_until {
        assert!(learner.running(), "the learner ended: {}", learner.log());
        std::thread::sleep(Duration::from_millis(500));
    }
    let s = wait_for(&url, "48 actors alive and delivering", &learner, |s| alive(s) == 48 && accepted(s) > after_kill);
    let rss_end = learner.rss_bytes();
    let ended = Instant::now();
    for n in &survivors {
        assert!(actors.get_mut(*n).unwrap().running(), "{n} ended: {}", actors[*n].log());
    }
    assert_eq!(s.actors.len(), 64, "no actor joined twice: {:?}", s.actors);
    assert!(s.actors.iter().filter(|a| doomed_ids.contains(&a.id)).all(|a| !a.alive), "{:?}", s.actors);
    assert_eq!(faults(&s), 0, "{:?}", s.rejected);
    let probed = probe.finish();

    let per_actor: Vec<u64> = s.actors.iter().map(|a| a.episodes).collect();
    let by = |k: TransportKind| s.transports.iter().find(|t| t.kind == Some(k)).map_or(0, |t| t.episodes);
    let reason = |r: RejectReason| s.rejected.iter().find(|x| x.0 == r).map_or(0, |x| x.1);
    let relinks = |k: TransportKind| names.iter().filter(|n| n.1 == k).map(|n| reconnects(&actors[&n.0])).sum::<usize>();
    let at = |t: Instant| t.duration_since(began).as_secs_f64();
    let (ramp, steady) = (probed.between(began, delivering), probed.between(delivering, ended + PATIENCE));
    eprintln!(
        "fan-in: 64 actors in (waves of 8) at {:.1} s, all delivering at {:.1} s; killed 16 at {:.1} s, shown gone \
         in {:.1} s, every survivor delivering again {:.1} s after the kill; end at {:.1} s\n\
         episodes accepted: {accepted_first} when all delivered, {after_kill} after the kill, {} at the end \
         (shm {}, gRPC {}); per actor {} to {}; updates {}; duplicates {}, stale {}; links given up and \
         remade: shm {}, gRPC {}\n\
         learner VmRSS: {:.1} MB when all delivered, {:.1} MB at the end\n\
         GetStats: ramp-up {} calls, mean {:.0} ms, slowest {:.0} ms; from all delivering to the end {} calls, \
         mean {:.0} ms, slowest {:.0} ms; {} failed",
        at(joined),
        at(delivering),
        at(killed_at),
        gone_after.as_secs_f64(),
        survived.as_secs_f64(),
        at(ended),
        accepted(&s),
        by(TransportKind::Shm),
        by(TransportKind::Grpc),
        per_actor.iter().min().unwrap(),
        per_actor.iter().max().unwrap(),
        s.updates,
        reason(RejectReason::Duplicate),
        reason(RejectReason::Stale),
        relinks(TransportKind::Shm),
        relinks(TransportKind::Grpc),
        rss_first as f64 / MB,
        rss_end as f64 / MB,
        ramp.0,
        ramp.1,
        ramp.2,
        steady.0,
        steady.1,
        steady.2,
        probed.errors.len(),
    );
    assert!(probed.calls.len() >= 100, "{probed:?}");
    assert!(probed.errors.is_empty(), "GetStats failed: {:?}", probed.errors);
    let slow = probed.slow(began);
    assert!(slow.is_empty(), "GetStats calls over {PROMPT:?} (ended at s, took ms): {slow:?}");
    assert!(
        (rss_end as f64) < 2.0 * rss_first as f64 + 200.0 * MB,
        "the learner grew from {:.1} MB to {:.1} MB",
        rss_first as f64 / MB,
        rss_end as f64 / MB
    );
    learner.kill();
}

// ------------------------------------------------------------ SIGKILL

/// A real rollout of one agent in an 8x8 world (stage 1 of the test
/// config), random legal moves, as its encoded body.
fn rollout(rng: &mut Rng) -> Vec<u8> {
    let inst = WorldSpec { width: 8, height: 8, density: 0.1, agents: 1 }.generate(rng).unwrap();
    let mut env = Env::new(&inst, 16);
    let mut rec = EpisodeRecorder::new(&env, 0, 1);
    while !env.is_done() {
        let legal = env.legal_actions(0);
        let action = loop {
            let pick = Action::ALL[rng.below(5) as usize];
            if legal[pick.index()] {
                break pick;
            }
        };
        let step = env.step(&[action]);
        rec.record(&[action], &env, step.team_reward);
    }
    let mut body = Vec::new();
    cpl_common::codec::encode_episode(&rec.finish(&env), &mut body);
    body
}

/// One of the test's own actors: what it sent, by seq.
struct Client {
    name: String,
    incarnation: u64,
    rng: Rng,
    sent: BTreeMap<u64, Vec<u8>>,
}

/// What the learner answered, by seq (`pb::Verdict` as sent).
type Answers = BTreeMap<u64, i32>;

/// Unanswered episodes a client keeps in flight.
const WINDOW: usize = 8;

/// Joins as `c` and pushes the episodes `next` gives, at most [`WINDOW`]
/// unanswered, with a heartbeat every second. Returns every answer, and
/// whether the stream broke (the learner went away) rather than ending
/// once `next` ran dry and everything was answered.
async fn push(url: &str, c: &mut Client, mut next: impl FnMut(&mut Client) -> Option<u64>) -> (Answers, bool) {
    let mut learner = pb::learner_client::LearnerClient::connect(url.to_string()).await.unwrap();
    let join = pb::JoinRequest {
        name: c.name.clone(),
        incarnation: c.incarnation,
        protocol: PROTOCOL_VERSION,
        obs_encoding: cpl_common::obs::ENCODING_VERSION,
    };
    let id = learner.join(join).await.unwrap().into_inner().actor_id;
    let (tx, rx) = tokio::sync::mpsc::channel(2 * WINDOW + 2);
    let beat = tx.clone();
    let heart = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            let hb = pb::Heartbeat { actor_id: id, playing_version: 0 };
            if beat.send(pb::PushRequest { kind: Some(pb::push_request::Kind::Heartbeat(hb)) }).await.is_err() {
                return;
            }
        }
    });
    let mut acks = learner.push_episodes(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let (mut answers, mut in_flight, mut dry) = (Answers::new(), 0, false);
    let broke = 'pushing: loop {
        while !dry && in_flight < WINDOW {
            let Some(seq) = next(c) else {
                dry = true;
                break;
            };
            let e = pb::Episode { actor_id: id, incarnation: c.incarnation, seq, weights_version: 0, stage: 1, body: c.sent[&seq].clone() };
            if tx.send(pb::PushRequest { kind: Some(pb::push_request::Kind::Episode(e)) }).await.is_err() {
                break 'pushing true;
            }
            in_flight += 1;
        }
        if dry && in_flight == 0 {
            break false;
        }
        match tokio::time::timeout(PATIENCE, acks.message()).await {
            Ok(Ok(Some(ack))) => {
                assert!(answers.insert(ack.seq, ack.verdict).is_none(), "{}: seq {} answered twice", c.name, ack.seq);
                in_flight -= 1;
            }
            Ok(Ok(None)) => panic!("{}: the stream ended with {in_flight} unanswered", c.name),
            Ok(Err(_)) => break true,
            Err(_) => panic!("{}: no answer in {PATIENCE:?}", c.name),
        }
    };
    heart.abort();
    (answers, broke)
}

const ACCEPTED: i32 = pb::Verdict::Accepted as i32;
const DUPLICATE: i32 = pb::Verdict::Duplicate as i32;

fn verdict_name(v: i32) -> String {
    pb::Verdict::try_from(v).map_or_else(|_| format!("verdict {v}"), |v| v.as_str_name().to_string())
}

/// Each (incarnation, seq) of `log` once, with its episode's encoded body.
fn by_origin(log: &[cpl_common::transport::Envelope]) -> BTreeMap<(u64, u64), Vec<u8>> {
    let mut out = BTreeMap::new();
    for e in log {
        let mut body = Vec::new();
        cpl_common::codec::encode_episode(&e.episode, &mut body);
        let key = (e.origin.incarnation, e.origin.seq);
        assert!(out.insert(key, body).is_none(), "{key:?} is in the log twice");
    }
    out
}

/// A learner under four clients pushing as fast as it answers is killed
/// with SIGKILL, then resumed on its folder. Every episode it told a
/// client was accepted is in its log, byte for byte as sent; the log holds
/// nothing no client sent; what was unanswered at the kill, sent again, is
/// accepted if the log did not have it and a duplicate if it did; what was
/// accepted, sent again, is a duplicate; and the resumed learner trains on
/// every logged episode exactly once.
#[test]
fn a_learner_killed_under_load_keeps_exactly_what_it_acknowledged() {
    let root = tmp("kill-exact");
    let cfg = config_with(&root, |c| {
        // Episodes are played with version 0 throughout; lag is not what
        // this test is about.
        c.transport.max_policy_lag = 1 << 40;
    });
    let (mut learner, url) = serve_config(&root, &cfg, &[], &[], "1");
    let seed = std::process::id() as u64;
    let clients: Vec<Client> = (0..4)
        .map(|i| Client {
            name: format!("c{i}"),
            incarnation: Rng::new(seed ^ (i << 32)).next_u64(),
            rng: Rng::new(seed + i),
            sent: BTreeMap::new(),
        })
        .collect();
    let pushing = {
        let url = url.clone();
        std::thread::spawn(move || {
            runtime().block_on(async move {
                let tasks: Vec<_> = clients
                    .into_iter()
                    .map(|mut c| {
                        let url = url.clone();
                        tokio::spawn(async move {
                            let (answers, broke) = push(&url, &mut c, |c| {
                                let seq = c.sent.len() as u64;
                                let body = rollout(&mut c.rng);
                                c.sent.insert(seq, body);
                                Some(seq)
                            })
                            .await;
                            (c, answers, broke)
                        })
                    })
                    .collect();
                let mut out = Vec::new();
                for t in tasks {
                    out.push(t.await.unwrap());
                }
                out
            })
        })
    };
    let ckpt = root.join("run").join("checkpoint.safetensors");
    let s = wait_for(&url, "load, checkpoints, and episodes from every client", &learner, |s| {
        s.updates >= 40
            && ckpt.exists()
            && (0..4).all(|i| actor_named(s, &format!("c{i}")).is_some_and(|a| a.episodes >= 100))
    });
    learner.kill();
    let phase1 = pushing.join().unwrap();
    let log1 = by_origin(&logged(&root));

    let sent: BTreeMap<(u64, u64), &Vec<u8>> =
        phase1.iter().flat_map(|(c, _, _)| c.sent.iter().map(|(seq, b)| ((c.incarnation, *seq), b))).collect();
    let mut acked = BTreeSet::new();
    let mut unanswered = 0;
    for (c, answers, broke) in &phase1 {
        assert!(*broke, "{}: the stream outlived the learner", c.name);
        for (seq, v) in answers {
            assert_eq!(*v, ACCEPTED, "{} seq {seq}: {} before the kill", c.name, verdict_name(*v));
            acked.insert((c.incarnation, *seq));
        }
        unanswered += c.sent.len() - answers.len();
    }
    // Nothing acknowledged is lost, and each is what was sent.
    for key in &acked {
        let body = log1.get(key).unwrap_or_else(|| panic!("{key:?} was acknowledged and is not in the log"));
        assert_eq!(body, sent[key], "{key:?} is in the log other than it was sent");
    }
    // Nothing is in the log that no one sent.
    for (key, body) in &log1 {
        assert_eq!(sent.get(key).copied(), Some(body), "{key:?} is in the log and no client sent it");
    }
    let logged_unanswered = log1.len() - acked.len();
    eprintln!(
        "kill under load: {} sent, {} acknowledged, {unanswered} unanswered at the kill ({logged_unanswered} of them \
         logged); {} updates, {} episodes trained on as the stats last said",
        sent.len(),
        acked.len(),
        s.updates,
        s.episodes
    );

    // Resumed on the same folder: the same clients come back, send what
    // was unanswered (as an actor's spool does), then everything that was
    // acknowledged, then ten new episodes each.
    let (mut learner, url) = serve_config(&root, &cfg, &["--resume"], &[], "2");
    let phase2: Vec<(Client, Answers, Answers, Answers)> = runtime().block_on(async {
        let mut out = Vec::new();
        for (mut c, answers, _) in phase1 {
            let mut resend: Vec<u64> = c.sent.keys().filter(|s| !answers.contains_key(s)).copied().collect();
            resend.reverse();
            let (again, broke) = push(&url, &mut c, |_| resend.pop()).await;
            assert!(!broke, "{}: the resumed learner went away", c.name);
            let mut repeat: Vec<u64> = answers.keys().copied().rev().collect();
            let (repeated, broke) = push(&url, &mut c, |_| repeat.pop()).await;
            assert!(!broke, "{}: the resumed learner went away", c.name);
            let (mut fresh, first) = (10, c.sent.len() as u64);
            let (new, broke) = push(&url, &mut c, |c| {
                (fresh > 0).then(|| {
                    fresh -= 1;
                    let seq = c.sent.len() as u64;
                    let body = rollout(&mut c.rng);
                    c.sent.insert(seq, body);
                    seq
                })
            })
            .await;
            assert!(!broke && new.len() == 10 && new.keys().all(|s| *s >= first), "{}: {new:?}", c.name);
            out.push((c, again, repeated, new));
        }
        out
    });
    let mut accepted2 = BTreeSet::new();
    for (c, again, repeated, new) in &phase2 {
        for (seq, v) in again {
            let key = (c.incarnation, *seq);
            let want = if log1.contains_key(&key) { DUPLICATE } else { ACCEPTED };
            assert_eq!(*v, want, "{} seq {seq}, unanswered at the kill, resent: {}", c.name, verdict_name(*v));
            if *v == ACCEPTED {
                accepted2.insert(key);
            }
        }
        for (seq, v) in repeated {
            assert_eq!(*v, DUPLICATE, "{} seq {seq}, acknowledged before the kill, resent: {}", c.name, verdict_name(*v));
        }
        for (seq, v) in new {
            assert_eq!(*v, ACCEPTED, "{} seq {seq}, new after the resume: {}", c.name, verdict_name(*v));
            accepted2.insert((c.incarnation, *seq));
        }
    }
    let resent: usize = phase2.iter().map(|(_, again, ..)| again.len()).sum();
    assert_eq!(resent, unanswered, "every episode unanswered at the kill was answered after the resume");
    let total = log1.len() + accepted2.len();
    // The resumed learner trains on every logged episode once: those its
    // checkpoint held, the log's tail after it, and the new ones.
    let s = wait_for(&url, "every logged episode trained on", &learner, |s| s.episodes >= total as u64);
    std::thread::sleep(Duration::from_secs(2));
    let s2 = stats(&url);
    assert_eq!(s2.episodes, total as u64, "{} trained on, {total} logged (before: {})", s2.episodes, s.episodes);
    learner.kill();

    // The log after the resume: the first learner's segment (unless a
    // checkpoint of the second learner retired it, its records tallied) and the
    // second's, which holds exactly what the second accepted.
    let sent: BTreeMap<(u64, u64), Vec<u8>> =
        phase2.iter().flat_map(|(c, ..)| c.sent.iter().map(|(seq, b)| ((c.incarnation, *seq), b.clone()))).collect();
    let log2 = by_origin(&logged(&root));
    let (old, new): (Vec<_>, Vec<_>) = log2.keys().partition(|k| log1.contains_key(k));
    let new: BTreeSet<(u64, u64)> = new.into_iter().copied().collect();
    assert!(old.is_empty() || old.len() == log1.len(), "{} of the first learner's {} records left", old.len(), log1.len());
    assert_eq!(new, accepted2, "the second learner's log against what it accepted");
    for (key, body) in &log2 {
        assert_eq!(sent.get(key), Some(body), "{key:?} is in the log and no client sent it");
    }
    let summary = cpl_learner::replay_log::summarize(&root.join("run").join("replay-log")).unwrap();
    assert_eq!(summary.duplicates, 0, "{summary:?}");
    assert_eq!(summary.total_records, total as u64, "{summary:?}");
    eprintln!(
        "after the resume: {} unanswered resent ({} accepted, {} duplicates), {} acknowledged resent (all duplicates), \
         40 new; log: {summary:?}; {} episodes trained on",
        unanswered,
        accepted2.len() - 40,
        logged_unanswered,
        acked.len(),
        s2.episodes
    );
}

/// Every shared-memory seat taken (three, `transport.max_actors = 3`), one
/// more shm actor tries to join, twice: it is refused with the reason, and
/// none of the seated actors loses its learner meanwhile. (With all 64
/// seats taken, a 65th once made all 64 reconnect, and a later storm of
/// reconnects overflowed iceoryx2's buffer of gone connections in the
/// learner's serving thread.)
#[test]
fn an_actor_over_a_full_shared_memory_service_is_refused_and_the_seated_ones_keep_their_learner() {
    let root = tmp("full-shm");
    let shm = shm_name("full-shm");
    let cfg = config_with(&root, |c| c.transport.max_actors = 3);
    let (learner, url) = serve_config(&root, &cfg, &["--shm", &shm], &[], "1");
    let target = ["--shm", shm.as_str()];
    let mut seated: Vec<Proc> = (0..3).map(|i| actor(&root, &format!("seat{i}"), &target, &[])).collect();
    let s = wait_for(&url, "three actors delivering", &learner, |s| {
        alive(s) == 3 && s.actors.iter().all(|a| a.episodes >= 1)
    });
    let before: HashMap<u32, u64> = s.actors.iter().map(|a| (a.id, a.episodes)).collect();
    for round in 0..2 {
        let mut over = actor(&root, &format!("over{round}"), &target, &[]);
        assert!(!over.wait().success(), "a fourth shm actor was let in: {}", over.log());
        assert!(over.log().contains("at most 3"), "{}", over.log());
    }
    // Longer than an actor's learner timeout (3 s): a stalled learner
    // would have shown by now.
    std::thread::sleep(Duration::from_secs(8));
    let s = wait_for(&url, "the seated actors delivering on", &learner, |s| {
        s.actors.iter().all(|a| a.alive && a.episodes > before[&a.id])
    });
    assert_eq!(s.actors.len(), 3, "{:?}", s.actors);
    for a in &mut seated {
        assert!(a.running(), "a seated actor ended: {}", a.log());
        assert_eq!(reconnects(a), 0, "a seated actor lost its learner: {}", a.log());
    }
}
