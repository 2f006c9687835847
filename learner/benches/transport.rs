//! Transport figures: how fast the learner's intake takes episodes over
//! each transport, and how long a weights broadcast takes to reach every
//! actor. Everything is real: a `LearnerIngest` with its replay log
//! (fsync per submit batch), the real gRPC and iceoryx2 servers, and actor
//! *processes* (this binary re-executed with `CPL_BENCH_ROLE=actor`).
//! `in_process` is the reference: threads in this process calling the
//! ingest through `InProcessActor` (one `submit` per episode).
//!
//! Run with `cargo bench -p cpl-learner --bench transport`. Knobs (env):
//!
//! - `CPL_BENCH_ROUNDS` (default 3): repetitions; each round runs every
//!   case once, back to back, so machine noise hits all cases alike; the
//!   figure quoted is the median over rounds.
//! - `CPL_BENCH_WINDOW_MS` (default 2000): the ingest measuring window.
//! - `CPL_BENCH_BROADCASTS` (default 20): broadcasts per broadcast case.
//! - `CPL_BENCH_SHM_JUDGES` (default one per core): the shm server's
//!   judge threads ([`ShmConfig::judges`]), 1 for the one-thread baseline.
//! - `CPL_BENCH_ONLY` (`ingest`, `broadcast` or `bare`): run one part;
//!   `bare` (only when asked) is the transports alone, shm and gRPC against
//!   an ingest that only counts, with CPU per episode (getrusage for this
//!   process, `/proc/<pid>/stat` for the actor processes).
//! - `CPL_BENCH_SPOOL` (default `transport.spool`, 8): the actors' spool
//!   (episodes in flight per actor), as `train` would set it.
//!
//! Ingest: each actor pushes one pre-generated valid episode (stage 2,
//! 20x20, 256 steps of random legal moves that do not solve it) as fast as
//! `send` lets it; a thread drains the ingest queue as fast as it can.
//! After every actor joined and a warm-up, accepted episodes and their
//! encoded bytes are counted at the learner over a window. The replay log
//! sits on the normal disk, or on `/dev/shm` to tell fsync from transport.
//!
//! Broadcast: real safetensors of the `cpu` and `paper` presets. From
//! `publish(v)` until every actor holds v, where an actor says so by
//! sending a tiny stage-1 episode played "with" v at once; the learner
//! timestamps the first arrival of v from each actor. So the figure
//! includes one small push (and the actor's poll interval, 200 µs).

use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[path = "../../common/benches/support/episodes.rs"]
mod episodes;

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::nets::{AgentNetConfig, MixerConfig};
use cpl_common::transport::grpc::{GrpcActor, GrpcClientOptions, GrpcServer, GrpcServerConfig, serve};
use cpl_common::transport::in_process::{InProcessActor, InProcessPublisher, WeightsSlot};
use cpl_common::transport::shm::{ShmActor, ShmActorConfig, ShmConfig, ShmServer};
use cpl_common::transport::{
    ActorLink, Envelope, EpisodeSource, Ingest, JoinError, JoinReply, JoinRequest, RejectReason, RunSpec, Shutdown,
    TransportKind, Verdict, Weights, WeightsPublisher,
};
use cpl_common::{Action, Env, ObsLayout, Rng, WorldSpec};
use episodes::long_episode;
use cpl_learner::config::{LearnConfig, TrainConfig};
use cpl_learner::ingest::{IngestRules, LearnerIngest};
use cpl_learner::stats::LiveStats;
use cpl_learner::trainer::Trainer;

const ROLE: &str = "CPL_BENCH_ROLE";
const SIZE: u32 = 20;
const STEPS: u32 = 256;
const POLL: Duration = Duration::from_micros(200);

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Kind {
    InProcess,
    Shm,
    Grpc,
}

impl Kind {
    fn name(self) -> &'static str {
        match self {
            Kind::InProcess => "in_process",
            Kind::Shm => "shm",
            Kind::Grpc => "grpc",
        }
    }

    fn parse(s: &str) -> Kind {
        match s {
            "shm" => Kind::Shm,
            "grpc" => Kind::Grpc,
            _ => Kind::InProcess,
        }
    }
}

/// A stage-1 episode of one agent and a few steps: the "I hold v" signal.
fn tiny_episode(seed: u64) -> Episode {
    let inst = WorldSpec { width: SIZE, height: SIZE, density: 0.1, agents: 1 }.generate(&mut Rng::new(seed)).expect("world");
    let mut env = Env::new(&inst, 4);
    let mut rec = EpisodeRecorder::new(&env, 0, 1);
    while !env.is_done() {
        let step = env.step(&[Action::Stay]);
        rec.record(&[Action::Stay], &env, step.team_reward);
    }
    rec.finish(&env)
}

fn join_request(name: &str, incarnation: u64) -> JoinRequest {
    JoinRequest::new(name, incarnation)
}

/// What an actor does, over any link, until `stop`.
fn actor_loop(link: &mut dyn ActorLink, mode: &str, agents: usize, seed: u64, stop: &AtomicBool) {
    if mode == "ingest" {
        let ep = long_episode(agents, 7);
        while !stop.load(Ordering::Relaxed) {
            if link.send(ep.clone()).is_err() {
                break;
            }
        }
    } else {
        let tiny = tiny_episode(seed);
        let mut have = 0;
        while !stop.load(Ordering::Relaxed) {
            match link.latest(Some(have)) {
                Ok(Some(w)) => {
                    have = w.version;
                    let mut ep = tiny.clone();
                    ep.weights_version = have;
                    if link.send(ep).is_err() {
                        break;
                    }
                }
                Ok(None) => std::thread::sleep(POLL),
                Err(_) => break,
            }
        }
    }
}

/// The child process: connects over `CPL_BENCH_TRANSPORT` to
/// `CPL_BENCH_TARGET` and runs [`actor_loop`] until its stdin closes.
fn actor_main() {
    let kind = Kind::parse(&std::env::var("CPL_BENCH_TRANSPORT").unwrap_or_default());
    let target = std::env::var("CPL_BENCH_TARGET").unwrap_or_default();
    let mode = std::env::var("CPL_BENCH_MODE").unwrap_or_default();
    let agents: usize = env_or("CPL_BENCH_AGENTS", 8);
    let seed: u64 = env_or("CPL_BENCH_SEED", 1);
    let spool: usize = env_or("CPL_BENCH_SPOOL", 8);
    let stop = Arc::new(AtomicBool::new(false));
    let shutdown = Shutdown::new();
    {
        let (stop, shutdown) = (stop.clone(), shutdown.clone());
        std::thread::spawn(move || {
            let _ = std::io::stdin().read_to_end(&mut Vec::new());
            stop.store(true, Ordering::Relaxed);
            shutdown.trigger();
        });
    }
    let incarnation = Rng::derive(std::process::id() as u64, seed).next_u64();
    let request = join_request(&format!("bench-{seed}"), incarnation);
    let mut link: Box<dyn ActorLink> = match kind {
        Kind::Shm => {
            let mut c = ShmActorConfig::new(target);
            c.spool_capacity = spool;
            Box::new(ShmActor::connect(c, request, shutdown.clone()).expect("shm connect"))
        }
        _ => {
            let o = GrpcClientOptions { spool_capacity: spool, ..GrpcClientOptions::default() };
            Box::new(GrpcActor::connect(&target, request, o, shutdown.clone()).expect("grpc connect"))
        }
    };
    actor_loop(link.as_mut(), &mode, agents, seed, &stop);
    drop(link);
}

/// Counts what the training loop's end of the ingest receives, and when
/// each actor's first episode of each weights version arrived.
#[derive(Default)]
struct Drained {
    episodes: AtomicU64,
    bytes: AtomicU64,
    firsts: Mutex<HashMap<(u64, u32), Instant>>,
}

/// An ingest that only counts and accepts: the transports alone, without
/// the judge, the replay log or the queue (`CPL_BENCH_ONLY=bare`).
struct Counting {
    drained: Arc<Drained>,
    joined: AtomicU64,
    spec: RunSpec,
}

impl Ingest for Counting {
    fn join(&self, _: &JoinRequest, _: TransportKind) -> Result<JoinReply, JoinError> {
        let actor = self.joined.fetch_add(1, Ordering::Relaxed) as u32 + 1;
        Ok(JoinReply { actor, spec: self.spec.clone() })
    }

    fn submit(&self, _: TransportKind, batch: Vec<Envelope>) -> Vec<Verdict> {
        let bytes: usize = batch.iter().map(Envelope::encoded_len).sum();
        self.drained.episodes.fetch_add(batch.len() as u64, Ordering::Relaxed);
        self.drained.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
        vec![Verdict::Accepted; batch.len()]
    }

    fn refuse(&self, _: TransportKind, _: Option<u32>, _: RejectReason, _: &str) {}
    fn heartbeat(&self, _: u32, _: u64) {}
    fn left(&self, _: u32) {}
}

/// CPU seconds (user + system) this process has used, all threads.
fn cpu_self() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let t = |tv: libc::timeval| tv.tv_sec as f64 + tv.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

/// CPU seconds (user + system) a live child has used, from /proc (a
/// child's getrusage is only readable once it has been waited for).
fn cpu_child(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the command's closing parenthesis; utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest.split_whitespace().skip(11).take(2).filter_map(|x| x.parse().ok()).collect();
    // SAFETY: sysconf has no preconditions.
    let tick = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    f.iter().sum::<f64>() / tick
}

/// A learner side: ingest, drain thread, the transport's server, and the
/// actors (processes or threads) of one case.
struct Learner {
    /// The real ingest; `None` in a bare case, which counts in `bare`.
    ingest: Option<Arc<LearnerIngest>>,
    bare: Option<Arc<Counting>>,
    drained: Arc<Drained>,
    publisher: Box<dyn WeightsPublisher>,
    stop: Arc<AtomicBool>,
    shutdown: Shutdown,
    drain: Option<std::thread::JoinHandle<()>>,
    children: Vec<Child>,
    threads: Vec<std::thread::JoinHandle<()>>,
    _grpc: Option<GrpcServer>,
    _shm: Option<ShmServer>,
    log_dir: PathBuf,
}

static CASE: AtomicU64 = AtomicU64::new(0);

impl Learner {
    fn start(kind: Kind, agents: usize, actors: usize, mode: &'static str, log_root: &Path) -> Learner {
        Learner::start_with(kind, agents, actors, mode, log_root, false)
    }

    fn start_with(kind: Kind, agents: usize, actors: usize, mode: &'static str, log_root: &Path, bare: bool) -> Learner {
        let case = CASE.fetch_add(1, Ordering::Relaxed);
        let run = format!("bench-{}-{case}", std::process::id());
        let mut cfg = TrainConfig::default();
        cfg.env.agents = agents;
        cfg.transport.name = run.clone();
        cfg.transport.spool = env_or("CPL_BENCH_SPOOL", cfg.transport.spool);
        let rules = IngestRules {
            spec: cfg.run_spec(),
            agents,
            max_len: STEPS as usize,
            actor_timeout: Duration::from_secs(3),
            max_actors: cfg.transport.max_actors,
            actor_forget: Duration::from_secs_f64(cfg.transport.actor_forget_secs),
        };
        let log_dir = log_root.join(&run);
        let shutdown = Shutdown::new();
        let (ingest, mut queue) =
            LearnerIngest::new(rules, &log_dir, 64, Default::default(), 0, shutdown.clone()).expect("ingest");
        let drained = Arc::new(Drained::default());
        let stop = Arc::new(AtomicBool::new(false));
        let counting =
            bare.then(|| Arc::new(Counting { drained: drained.clone(), joined: AtomicU64::new(0), spec: cfg.run_spec() }));
        let drain = (!bare).then(|| {
            let (drained, stop) = (drained.clone(), stop.clone());
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    if let Some(a) = queue.recv(Duration::from_millis(20)) {
                        let e = &a.envelope;
                        drained.episodes.fetch_add(1, Ordering::Relaxed);
                        drained.bytes.fetch_add(e.encoded_len() as u64, Ordering::Relaxed);
                        if mode == "broadcast" {
                            let key = (e.episode.weights_version, e.origin.actor);
                            drained.firsts.lock().unwrap().entry(key).or_insert_with(Instant::now);
                        }
                    }
                }
            })
        });
        let dyn_ingest: Arc<dyn Ingest> = match &counting {
            Some(c) => c.clone(),
            None => ingest.clone(),
        };
        let slot = WeightsSlot::new();
        let (mut grpc, mut shm, publisher, target): (_, _, Box<dyn WeightsPublisher>, String) = match kind {
            Kind::Grpc => {
                let mut c = GrpcServerConfig::new("127.0.0.1:0".parse().unwrap());
                c.max_episode_bytes = cfg.transport.max_episode_bytes;
                let stats = LiveStats::new(run.clone(), Some(ingest.clone()));
                let s = serve(c, dyn_ingest.clone(), stats, shutdown.clone()).expect("grpc serve");
                let url = format!("http://{}", s.local_addr());
                let p = s.publisher();
                (Some(s), None, Box::new(p), url)
            }
            Kind::Shm => {
                let mut c = ShmConfig::new(run.clone());
                c.max_episode_bytes = cfg.transport.max_episode_bytes;
                c.max_in_flight = c.max_in_flight.max(cfg.transport.spool);
                c.judges = env_or("CPL_BENCH_SHM_JUDGES", c.judges);
                let s = ShmServer::start(c, dyn_ingest.clone(), shutdown.clone()).expect("shm start");
                let p = s.publisher();
                (None, Some(s), Box::new(p), run.clone())
            }
            Kind::InProcess => (None, None, Box::new(InProcessPublisher::new(slot.clone())), String::new()),
        };
        let mut learner = Learner {
            ingest: (!bare).then_some(ingest),
            bare: counting,
            drained,
            publisher,
            stop,
            shutdown,
            drain,
            children: Vec::new(),
            threads: Vec::new(),
            _grpc: grpc.take(),
            _shm: shm.take(),
            log_dir,
        };
        learner.spawn_actors(kind, &target, &slot, agents, actors, mode, cfg.transport.spool);
        learner.wait_joined(actors);
        learner
    }

    #[allow(clippy::too_many_arguments)]
    fn spawn_actors(
        &mut self,
        kind: Kind,
        target: &str,
        slot: &Arc<WeightsSlot>,
        agents: usize,
        actors: usize,
        mode: &str,
        spool: usize,
    ) {
        if kind == Kind::InProcess {
            let real = self.ingest.clone().expect("in_process actors need the real ingest");
            for i in 0..actors {
                let (ingest, slot, stop, shutdown) =
                    (real.clone(), slot.clone(), self.stop.clone(), self.shutdown.clone());
                let mode = mode.to_string();
                let mut link = InProcessActor::join(ingest, slot, &join_request("thread", 1000 + i as u64), shutdown)
                    .expect("in-process join");
                self.threads.push(std::thread::spawn(move || actor_loop(&mut link, &mode, agents, i as u64, &stop)));
            }
            return;
        }
        let exe = std::env::current_exe().expect("this executable");
        for i in 0..actors {
            let child = Command::new(&exe)
                .env(ROLE, "actor")
                .env("CPL_BENCH_TRANSPORT", kind.name())
                .env("CPL_BENCH_TARGET", target)
                .env("CPL_BENCH_MODE", mode)
                .env("CPL_BENCH_AGENTS", agents.to_string())
                .env("CPL_BENCH_SEED", i.to_string())
                .env("CPL_BENCH_SPOOL", spool.to_string())
                .stdin(Stdio::piped())
                .spawn()
                .expect("spawning an actor process");
            self.children.push(child);
        }
    }

    fn wait_joined(&self, actors: usize) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while self.joined() < actors {
            assert!(Instant::now() < deadline, "actors did not join within 30 s");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn joined(&self) -> usize {
        match (&self.ingest, &self.bare) {
            (Some(i), _) => i.books().actors.len(),
            (None, Some(c)) => c.joined.load(Ordering::Relaxed) as usize,
            (None, None) => 0,
        }
    }

    /// CPU seconds used so far by this process and by the actor processes.
    fn cpu(&self) -> (f64, f64) {
        (cpu_self(), self.children.iter().map(|c| cpu_child(c.id())).sum())
    }

    fn counts(&self) -> (u64, u64) {
        (self.drained.episodes.load(Ordering::Relaxed), self.drained.bytes.load(Ordering::Relaxed))
    }

    fn actor_ids(&self) -> Vec<u32> {
        self.ingest.as_ref().expect("the real ingest").books().actors.iter().map(|a| a.id).collect()
    }

    /// Closes the actors' stdin (they stop and disconnect), waits a little,
    /// kills what is left, then stops the servers and the drain.
    fn finish(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for c in &mut self.children {
            drop(c.stdin.take());
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        for c in &mut self.children {
            while Instant::now() < deadline && matches!(c.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(10));
            }
            if matches!(c.try_wait(), Ok(None)) {
                eprintln!("  (an actor process did not stop within 5 s of its stdin closing; killed)");
                let _ = c.kill();
            }
            let _ = c.wait();
        }
        self.shutdown.trigger();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        drop(self._grpc.take());
        drop(self._shm.take());
        if let Some(d) = self.drain.take() {
            let _ = d.join();
        }
        let _ = std::fs::remove_dir_all(&self.log_dir);
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 { f64::NAN } else if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// One ingest case over the window: accepted episodes/s, MB/s, and CPU
/// milliseconds per episode in the learner process and in the actors.
#[derive(Clone, Copy)]
struct Sample {
    eps: f64,
    mbs: f64,
    learner_ms: f64,
    actors_ms: f64,
}

fn measure_ingest(kind: Kind, agents: usize, actors: usize, log_root: &Path, window: Duration) -> (f64, f64) {
    let s = measure(kind, agents, actors, log_root, window, false);
    (s.eps, s.mbs)
}

fn measure(kind: Kind, agents: usize, actors: usize, log_root: &Path, window: Duration, bare: bool) -> Sample {
    let learner = Learner::start_with(kind, agents, actors, "ingest", log_root, bare);
    std::thread::sleep(Duration::from_millis(500));
    let (e0, b0) = learner.counts();
    let (l0, a0) = learner.cpu();
    let t0 = Instant::now();
    std::thread::sleep(window);
    let (e1, b1) = learner.counts();
    let (l1, a1) = learner.cpu();
    let secs = t0.elapsed().as_secs_f64();
    learner.finish();
    let n = (e1 - e0).max(1) as f64;
    Sample {
        eps: (e1 - e0) as f64 / secs,
        mbs: (b1 - b0) as f64 / secs / 1e6,
        learner_ms: (l1 - l0) * 1e3 / n,
        actors_ms: (a1 - a0) * 1e3 / n,
    }
}

/// The transports alone (`CPL_BENCH_ONLY=bare`): shm and gRPC against an
/// ingest that only counts, with CPU per episode on each side.
fn bare_section(rounds: usize, window: Duration) {
    let root = PathBuf::from("/dev/shm/cpl-bench-transport-logs");
    let kinds = [Kind::Shm, Kind::Grpc];
    let mut results: HashMap<(Kind, usize, usize), Vec<Sample>> = HashMap::new();
    println!("bare: the transports against an ingest that only counts, {rounds} rounds, window {window:?}");
    for round in 0..rounds {
        for agents in [8, 64] {
            for actors in [1, 2, 4] {
                for kind in kinds {
                    let r = measure(kind, agents, actors, &root, window, true);
                    eprintln!(
                        "round {round} bare {:5} agents {agents:2} actors {actors}: {:8.1} eps/s {:8.2} MB/s, \
                         cpu/episode learner {:.3} ms actors {:.3} ms",
                        kind.name(),
                        r.eps,
                        r.mbs,
                        r.learner_ms,
                        r.actors_ms
                    );
                    results.entry((kind, agents, actors)).or_default().push(r);
                }
            }
        }
    }
    println!(
        "\n| agents | actors | shm eps/s | shm MB/s | shm cpu ms/ep (learner + actors) | grpc eps/s | grpc MB/s | grpc cpu ms/ep (learner + actors) | shm/grpc MB/s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for agents in [8, 64] {
        for actors in [1, 2, 4] {
            let mut row = format!("| {agents} | {actors} |");
            let mut mbs = HashMap::new();
            for kind in kinds {
                let rs = &results[&(kind, agents, actors)];
                let med = |f: fn(&Sample) -> f64| median(&mut rs.iter().map(f).collect::<Vec<_>>());
                let (e, m, l, a) = (med(|r| r.eps), med(|r| r.mbs), med(|r| r.learner_ms), med(|r| r.actors_ms));
                mbs.insert(kind.name(), m);
                row += &format!(" {e:.0} | {m:.1} | {l:.3} + {a:.3} |");
            }
            row += &format!(" {:.2} |", mbs["shm"] / mbs["grpc"]);
            println!("{row}");
        }
    }
}

/// Log medium (index into the log roots), transport, agents, actors.
type IngestCase = (usize, Kind, usize, usize);

fn ingest_section(rounds: usize, window: Duration) {
    let disk = std::env::current_dir().expect("cwd").join("target").join("bench-transport-logs");
    let disk = std::env::var_os("CARGO_TARGET_DIR").map(|d| PathBuf::from(d).join("bench-transport-logs")).unwrap_or(disk);
    let tmpfs = PathBuf::from("/dev/shm/cpl-bench-transport-logs");
    let logs: [(&str, &Path); 2] = [("disk", &disk), ("/dev/shm", &tmpfs)];
    let kinds = [Kind::Shm, Kind::Grpc, Kind::InProcess];
    let mut results: HashMap<IngestCase, Vec<(f64, f64)>> = HashMap::new();
    let ep8 = long_episode(8, 7);
    let ep64 = long_episode(64, 7);
    println!(
        "ingest: episodes of {} B (8 agents) and {} B (64 agents) encoded, {rounds} rounds, window {:?}",
        cpl_common::codec::encoded_len(&ep8) + 20,
        cpl_common::codec::encoded_len(&ep64) + 20,
        window
    );
    for round in 0..rounds {
        for (li, (lname, root)) in logs.iter().enumerate() {
            for agents in [8, 64] {
                for actors in [1, 2, 4] {
                    for kind in kinds {
                        let r = measure_ingest(kind, agents, actors, root, window);
                        eprintln!(
                            "round {round} log {lname:8} {:10} agents {agents:2} actors {actors}: {:8.1} eps/s {:7.2} MB/s",
                            kind.name(),
                            r.0,
                            r.1
                        );
                        results.entry((li, kind, agents, actors)).or_default().push(r);
                    }
                }
            }
        }
    }
    println!("\n| log | agents | actors | shm eps/s | shm MB/s | grpc eps/s | grpc MB/s | in_process eps/s | in_process MB/s | shm/grpc |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for (li, (lname, _)) in logs.iter().enumerate() {
        for agents in [8, 64] {
            for actors in [1, 2, 4] {
                let mut row = format!("| {lname} | {agents} | {actors} |");
                let mut eps = HashMap::new();
                for kind in kinds {
                    let rs = &results[&(li, kind, agents, actors)];
                    let e = median(&mut rs.iter().map(|r| r.0).collect::<Vec<_>>());
                    let m = median(&mut rs.iter().map(|r| r.1).collect::<Vec<_>>());
                    eps.insert(kind.name(), e);
                    row += &format!(" {e:.0} | {m:.1} |");
                }
                row += &format!(" {:.2} |", eps["shm"] / eps["grpc"]);
                println!("{row}");
            }
        }
    }
}

/// The agent network of `model` as safetensors bytes.
fn weights_bytes(model: &AgentNetConfig) -> Arc<Vec<u8>> {
    let layout = ObsLayout::new(11, 8);
    let trainer = Trainer::new(model, &MixerConfig::default(), layout, (SIZE as usize, SIZE as usize), LearnConfig::default())
        .expect("trainer");
    Arc::new(trainer.agent_safetensors().expect("safetensors"))
}

/// One broadcast case: per broadcast, seconds from `publish` until every
/// actor's episode of that version arrived.
fn measure_broadcast(kind: Kind, bytes: &Arc<Vec<u8>>, actors: usize, broadcasts: u64, log_root: &Path) -> Vec<f64> {
    let mut learner = Learner::start(kind, 8, actors, "broadcast", log_root);
    let ids = learner.actor_ids();
    let mut out = Vec::new();
    // Version 1 is a warm-up (first connection, buffers sized).
    for v in 1..=broadcasts + 1 {
        let w = Weights { version: v, stage: 2, agents: 8, epsilon: 0.05, safetensors: bytes.clone() };
        learner.ingest.as_ref().expect("the real ingest").set_version(v);
        let t0 = Instant::now();
        learner.publisher.publish(Arc::new(w)).expect("publish");
        let deadline = t0 + Duration::from_secs(20);
        let latency = loop {
            let done = {
                let f = learner.drained.firsts.lock().unwrap();
                ids.iter().map(|id| f.get(&(v, *id)).copied()).collect::<Option<Vec<_>>>()
            };
            if let Some(ts) = done {
                break ts.iter().map(|t| t.duration_since(t0).as_secs_f64()).fold(0.0, f64::max);
            }
            if Instant::now() > deadline {
                eprintln!("  {} N={actors}: version {v} did not reach every actor within 20 s", kind.name());
                break f64::NAN;
            }
            std::thread::sleep(Duration::from_micros(100));
        };
        if v > 1 {
            out.push(latency);
        }
        std::thread::sleep(Duration::from_millis(30));
    }
    learner.finish();
    out
}

fn broadcast_section(rounds: usize, broadcasts: u64) {
    let root = PathBuf::from("/dev/shm/cpl-bench-transport-logs");
    let presets = [("cpu", weights_bytes(&AgentNetConfig::cpu())), ("paper", weights_bytes(&AgentNetConfig::paper()))];
    let kinds = [Kind::Shm, Kind::Grpc, Kind::InProcess];
    let mut results: HashMap<(usize, Kind, usize), Vec<f64>> = HashMap::new();
    for (name, b) in &presets {
        println!("broadcast: preset {name}: {} bytes of safetensors", b.len());
    }
    for round in 0..rounds {
        for (pi, (pname, bytes)) in presets.iter().enumerate() {
            for actors in [1, 2, 4] {
                for kind in kinds {
                    let mut l = measure_broadcast(kind, bytes, actors, broadcasts, &root);
                    eprintln!(
                        "round {round} {pname:5} {:10} N={actors}: median {:.3} ms p90 {:.3} ms",
                        kind.name(),
                        median(&mut l.clone()) * 1e3,
                        quantile(&mut l.clone(), 0.9) * 1e3
                    );
                    results.entry((pi, kind, actors)).or_default().append(&mut l);
                }
            }
        }
    }
    println!("\n| preset | bytes | N | shm median ms | shm p90 ms | grpc median ms | grpc p90 ms | in_process median ms | in_process p90 ms |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for (pi, (pname, bytes)) in presets.iter().enumerate() {
        for actors in [1, 2, 4] {
            let mut row = format!("| {pname} | {} | {actors} |", bytes.len());
            for kind in kinds {
                let l = &results[&(pi, kind, actors)];
                let failed = l.iter().filter(|x| x.is_nan()).count();
                let mut ok: Vec<f64> = l.iter().copied().filter(|x| !x.is_nan()).collect();
                let note = if failed > 0 { format!(" ({failed} lost)") } else { String::new() };
                row += &format!(" {:.2}{note} | {:.2} |", median(&mut ok) * 1e3, quantile(&mut ok, 0.9) * 1e3);
            }
            println!("{row}");
        }
    }
}

fn main() {
    if std::env::var(ROLE).as_deref() == Ok("actor") {
        actor_main();
        return;
    }
    let rounds: usize = env_or("CPL_BENCH_ROUNDS", 3);
    let window = Duration::from_millis(env_or("CPL_BENCH_WINDOW_MS", 2000));
    let broadcasts: u64 = env_or("CPL_BENCH_BROADCASTS", 20);
    let only = std::env::var("CPL_BENCH_ONLY").unwrap_or_default();
    if only == "bare" {
        bare_section(rounds, window);
        return;
    }
    if only.is_empty() || only == "ingest" {
        ingest_section(rounds, window);
    }
    if only.is_empty() || only == "broadcast" {
        broadcast_section(rounds, broadcasts);
    }
}
