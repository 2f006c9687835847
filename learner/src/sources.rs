//! Where the training loop's episodes come from.
//!
//! - Threads, processes or remote actors: whatever transport carries
//!   them, they reach the learner's [`LearnerIngest`] and arrive through
//!   its queue, in log order. `train` starts `run.actors` of them (threads
//!   for `transport.kind = "in_process"`, `cpl-actor run` child processes
//!   over iceoryx2 or gRPC otherwise) and restarts a child that dies;
//!   `serve` starts none and waits for actors to join.
//! - Lock-step: actors played in the learner's thread, taking turns with
//!   the newest weights, so that a fixed seed gives the same run.

use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use cpl_actor::acting::{ActingConfig, ActingError, Actor, ActorStats};
use cpl_common::episode::Episode;
use cpl_common::transport::in_process::{InProcessActor, InProcessPublisher, WeightsSlot};
use cpl_common::transport::{
    Arrival, Envelope, EpisodeSource, Ingest, JoinRequest, LogMark, Origin, RunSpec, Shutdown,
    TransportKind, Weights, WeightsPublisher, new_incarnation,
};
use cpl_common::transport::stats::StatsSnapshot;
use cpl_common::Rng;

use crate::config::{TrainConfig, TransportChoice};
use crate::endpoints::{Access, Endpoints, GrpcListen};
use crate::ingest::{IngestQueue, IngestRules, Judging, LearnerIngest, Seen};
use crate::stats::LiveStats;

/// Where the actors come from.
#[derive(Clone, Debug, Default)]
pub enum Mode {
    /// `train`: start `run.actors` actors over `transport.kind`.
    #[default]
    Embedded,
    /// `serve`: listen on these and start no actors.
    Serve { grpc: Option<String>, shm: Option<String>, access: Access },
}

/// What the acting side starts from: the run's config and what its
/// ingest carries on from, handed in by the loop so that the fleet never
/// reaches back into the run.
pub(crate) struct ActingStart<'a> {
    pub cfg: &'a TrainConfig,
    /// Episodes the run has taken in: a resumed run's actors draw new
    /// worlds rather than replaying old ones.
    pub episodes: u64,
    /// What the ingest must treat as seen: taken in, or waiting in the
    /// log's tail.
    pub seen: Seen,
    /// Episodes acknowledged before this session.
    pub acknowledged: u64,
    /// The run's replay log.
    pub log_dir: PathBuf,
    /// The loop's stats until its first tick.
    pub stats: StatsSnapshot,
}

/// The acting side of a run, as the loop sees it.
pub(crate) enum Acting {
    Fleet(Box<Fleet>),
    LockStep(Box<LockStep>),
}

/// Actors played in the loop's thread, in turn. Their episodes pass the
/// ingest's judge as a fleet's do; the ingest itself (its log, its queue,
/// its deduplication of resends) has nothing to do for them.
pub(crate) struct LockStep {
    actors: Vec<Actor>,
    next: usize,
    incarnation: u64,
    seq: u64,
    rules: IngestRules,
    /// The newest weights published: what the actors play with.
    version: u64,
}

/// Actors behind the ingest.
pub(crate) struct Fleet {
    ingest: Arc<LearnerIngest>,
    queue: Option<IngestQueue>,
    stats: Arc<LiveStats>,
    publishers: Vec<Box<dyn WeightsPublisher>>,
    endpoints: Endpoints,
    threads: Vec<JoinHandle<Result<ActorStats, ActingError>>>,
    children: Vec<ChildActor>,
    /// Stops this fleet's threads (the run's own shutdown stops the loop,
    /// which then stops the fleet).
    shutdown: Shutdown,
    /// Stops the servers: after the actors, so that they can flush what
    /// they hold and hear their last answers rather than lose the learner.
    servers: Shutdown,
}

impl Drop for Fleet {
    fn drop(&mut self) {
        // Dropped without `stop` (an error on the way): nothing outlives it.
        self.shutdown.trigger();
        self.servers.trigger();
    }
}

/// A `cpl-actor run` process this learner started, restarted if it dies.
struct ChildActor {
    name: String,
    command: Vec<String>,
    child: Option<Child>,
    /// When it may be started again after dying.
    restart_at: Instant,
    started: Instant,
    /// Deaths in a row soon after starting: a child that cannot run at all
    /// (a missing binary's dependency, a refused join) fails the run
    /// rather than restarting forever.
    quick_deaths: u32,
}

/// A child that dies sooner than this after starting counts as failing.
const QUICK_DEATH: Duration = Duration::from_secs(10);
/// Quick deaths in a row that fail the run.
const MAX_QUICK_DEATHS: u32 = 5;

/// How to start an actor process: `CPL_ACTOR_BIN` (`cpl-actor run`), or
/// this very binary when it is `cpl-learner` (`cpl-learner run-actor`, so
/// `cargo run -p cpl-learner -- train` needs nothing else built), or the
/// `cpl-actor` beside it (a test binary in `deps/` looks one folder up).
fn actor_command() -> Result<(std::path::PathBuf, &'static str)> {
    if let Some(p) = std::env::var_os("CPL_ACTOR_BIN") {
        return Ok((p.into(), "run"));
    }
    let me = std::env::current_exe().context("locating this executable")?;
    if me.file_name().is_some_and(|n| n.to_string_lossy().starts_with("cpl-learner")) {
        return Ok((me, "run-actor"));
    }
    let mut dir = me.parent().context("this executable has no folder")?.to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let path = dir.join("cpl-actor");
    if !path.exists() {
        bail!(
            "cannot find the cpl-actor binary beside {} (build it with `cargo build -p cpl-actor`, or set CPL_ACTOR_BIN)",
            me.display()
        );
    }
    Ok((path, "run"))
}

impl ChildActor {
    fn spawn(&mut self) -> Result<()> {
        let (bin, subcommand) = actor_command()?;
        let mut cmd = Command::new(&bin);
        cmd.arg(subcommand).args(&self.command);
        if std::env::var_os("RUST_LOG").is_none() {
            cmd.env("RUST_LOG", "warn");
        }
        // The child dies with its learner, even one killed with SIGKILL.
        #[cfg(target_os = "linux")]
        unsafe {
            use std::os::unix::process::CommandExt;
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        // Its log lines pass through ours, so they keep clear of the
        // progress bar (and carry no colour codes).
        cmd.stderr(std::process::Stdio::piped());
        let mut child = cmd.spawn().with_context(|| format!("starting {} {}", bin.display(), self.command.join(" ")))?;
        if let Some(stderr) = child.stderr.take() {
            std::thread::Builder::new().name(format!("{}-stderr", self.name)).spawn(move || {
                use std::io::{BufRead, Write};
                for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                    let _ = crate::progress::Stderr.write_all(format!("{line}\n").as_bytes());
                }
            })?;
        }
        tracing::info!(actor = %self.name, pid = child.id(), "started an actor process");
        self.child = Some(child);
        self.started = Instant::now();
        Ok(())
    }

    /// Restarts the child if it died.
    fn supervise(&mut self) -> Result<()> {
        if let Some(c) = &mut self.child
            && let Ok(Some(status)) = c.try_wait()
        {
            self.child = None;
            if self.started.elapsed() < QUICK_DEATH {
                self.quick_deaths += 1;
            } else {
                self.quick_deaths = 0;
            }
            if self.quick_deaths >= MAX_QUICK_DEATHS {
                bail!(
                    "the actor process {} ended {} times in a row within {} s of starting (last: {status}); \
                     its own error is above",
                    self.name,
                    self.quick_deaths,
                    QUICK_DEATH.as_secs()
                );
            }
            tracing::warn!(actor = %self.name, %status, "an actor process ended; restarting it");
            self.restart_at = Instant::now() + Duration::from_secs(1);
        }
        if self.child.is_none() && Instant::now() >= self.restart_at {
            self.spawn()?;
        }
        Ok(())
    }

    /// Asks the child to stop (SIGTERM: it flushes its spool and exits).
    fn terminate(&mut self) {
        if let Some(c) = &self.child {
            // SAFETY: kill(2) on our own child's pid, which `wait` has not
            // reaped yet, so it cannot name another process.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGTERM);
            }
        }
    }

    /// Whether the child has ended (or was never running).
    fn exited(&mut self) -> bool {
        self.child.as_mut().is_none_or(|c| matches!(c.try_wait(), Ok(Some(_)) | Err(_)))
    }

    /// SIGTERM, a grace period to flush its spool, then SIGKILL.
    fn stop(&mut self) {
        self.terminate();
        let Some(mut c) = self.child.take() else { return };
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = c.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = c.kill();
        let _ = c.wait();
    }
}

fn acting_config(start: &ActingStart, spec: &RunSpec, id: usize) -> ActingConfig {
    // A resumed run draws new worlds rather than replaying old ones.
    let seed = Rng::derive(start.cfg.train.seed, (start.episodes << 16) | id as u64).next_u64();
    ActingConfig::from_spec(spec, seed)
}

impl Acting {
    pub(crate) fn start(start: ActingStart, mode: &Mode, run_shutdown: Shutdown) -> Result<Acting> {
        let cfg = start.cfg;
        let rules = IngestRules::of(cfg);
        let spec = rules.spec.clone();
        if cfg.run.lockstep && matches!(mode, Mode::Embedded) {
            let actors = (0..cfg.run.actors).map(|id| Actor::new(acting_config(&start, &spec, id))).collect();
            let lock_step = LockStep { actors, next: 0, incarnation: 0, seq: 0, rules, version: 0 };
            return Ok(Acting::LockStep(Box::new(lock_step)));
        }
        let t = &cfg.transport;
        let (ingest, queue) =
            LearnerIngest::new(rules, &start.log_dir, t.queue, start.seen.clone(), start.acknowledged, run_shutdown)?;
        let stats = LiveStats::new(spec.run.clone(), Some(ingest.clone()));
        stats.set(start.stats.clone());
        let shutdown = Shutdown::new();
        let dyn_ingest: Arc<dyn Ingest> = ingest.clone();
        let (grpc, shm, access) = match mode {
            Mode::Serve { grpc, shm, access } => {
                let grpc = grpc.clone().map(|addr| GrpcListen { addr, any_port_if_taken: false });
                (grpc, shm.clone(), access.clone())
            }
            Mode::Embedded => {
                let shm = (t.kind == TransportChoice::Shm).then(|| spec.run.clone());
                let grpc = GrpcListen { addr: t.grpc_addr.clone(), any_port_if_taken: true };
                (Some(grpc), shm, Access::default())
            }
        };
        let servers = Shutdown::new();
        let endpoints = Endpoints::start(cfg, grpc, shm, &access, dyn_ingest.clone(), stats.clone(), &servers)?;
        let mut publishers = endpoints.publishers();
        let mut threads = Vec::new();
        let mut children = Vec::new();
        if matches!(mode, Mode::Embedded) {
            match t.kind {
                TransportChoice::InProcess => {
                    let slot = WeightsSlot::new();
                    publishers.push(Box::new(InProcessPublisher::new(slot.clone())));
                    for id in 0..cfg.run.actors {
                        let request = JoinRequest::new(format!("thread-{id}"), new_incarnation() ^ id as u64);
                        let mut link =
                            InProcessActor::join(dyn_ingest.clone(), slot.clone(), &request, shutdown.clone())?;
                        let acting = acting_config(&start, &spec, id);
                        let stop = shutdown.clone();
                        // Each actor runs its network inside a one-thread
                        // pool of its own: candle's matmuls go to the
                        // current rayon pool, and an actor's small per-step
                        // products queued behind the learner's large ones
                        // in the global pool made acting several times
                        // slower.
                        let pool = rayon::ThreadPoolBuilder::new()
                            .num_threads(1)
                            .thread_name(move |_| format!("actor-{id}"))
                            .build()?;
                        threads.push(
                            std::thread::Builder::new()
                                .name(format!("actor-{id}-main"))
                                .spawn(move || pool.install(|| Actor::new(acting).run(&mut link, &stop)))?,
                        );
                    }
                }
                kind => {
                    let target = match kind {
                        TransportChoice::Shm => vec!["--shm".to_string(), spec.run.clone()],
                        _ => vec!["--learner".to_string(), format!("http://{}", endpoints.grpc_addr().context("no gRPC server")?)],
                    };
                    for id in 0..cfg.run.actors {
                        let name = format!("{}-actor-{id}", spec.run);
                        let mut command = vec!["--name".to_string(), name.clone()];
                        command.extend(target.iter().cloned());
                        command.extend(["--spool".to_string(), t.spool.to_string()]);
                        let now = Instant::now();
                        let mut c =
                            ChildActor { name, command, child: None, restart_at: now, started: now, quick_deaths: 0 };
                        c.spawn()?;
                        children.push(c);
                    }
                }
            }
        }
        Ok(Acting::Fleet(Box::new(Fleet {
            ingest,
            queue: Some(queue),
            stats,
            publishers,
            endpoints,
            threads,
            children,
            shutdown,
            servers,
        })))
    }

    /// Makes `w` the weights of every episode started from now on.
    pub(crate) fn publish(&mut self, w: Weights) -> Result<()> {
        match self {
            Acting::Fleet(f) => {
                let w = Arc::new(w);
                f.ingest.set_version(w.version);
                for p in &mut f.publishers {
                    p.publish(w.clone()).context("broadcasting weights")?;
                }
            }
            Acting::LockStep(l) => {
                l.version = w.version;
                let w = Arc::new(w);
                for a in &mut l.actors {
                    a.set_weights(w.clone())?;
                }
            }
        }
        Ok(())
    }

    /// Between episodes: reports the loop's counters, restarts dead actor
    /// processes, notices dead actor threads.
    pub(crate) fn tick(&mut self, loop_stats: impl FnOnce() -> StatsSnapshot) -> Result<()> {
        if let Acting::Fleet(f) = self {
            f.stats.set(loop_stats());
            for c in &mut f.children {
                c.supervise()?;
            }
            if f.threads.iter().any(|h| h.is_finished()) && !f.shutdown.is_triggered() {
                bail!("an actor thread stopped unexpectedly");
            }
        }
        Ok(())
    }

    /// The next episode: one played now (lock-step), or one that arrives
    /// within 50 ms; `None` if none did, or the gate refused the one played.
    pub(crate) fn next_episode(&mut self) -> Result<Option<Arrival>> {
        match self {
            Acting::Fleet(f) => Ok(f.queue.as_mut().and_then(|q| q.recv(Duration::from_millis(50)))),
            Acting::LockStep(l) => {
                let i = l.next;
                l.next = (i + 1) % l.actors.len();
                let episode: Episode = l.actors[i].episode()?;
                l.seq += 1;
                if let Some(refused) = l.rules.judge(&episode, l.version, Judging::Played, |_| {}) {
                    tracing::warn!(verdict = ?refused, "dropping an episode the gate refused");
                    return Ok(None);
                }
                let origin = Origin { actor: i as u32, incarnation: l.incarnation, seq: l.seq };
                Ok(Some(Arrival { envelope: Envelope { origin, episode }, via: TransportKind::InProcess, logged: None }))
            }
        }
    }

    /// Episodes the ingest has acknowledged over the run, if there is one.
    pub(crate) fn acknowledged(&self) -> Option<u64> {
        match self {
            Acting::Fleet(f) => Some(f.ingest.acknowledged()),
            Acting::LockStep(_) => None,
        }
    }

    /// The checkpoint at `mark` is written: older log segments may go.
    pub(crate) fn checkpointed(&self, mark: LogMark) -> Result<()> {
        if let Acting::Fleet(f) = self {
            f.ingest.retire_log_before(mark)?;
        }
        Ok(())
    }

    /// Stops every actor and server. What the ingest acknowledges
    /// meanwhile stays in the replay log for the run's resume.
    pub(crate) fn stop(&mut self) -> Result<()> {
        let Acting::Fleet(f) = self else { return Ok(()) };
        // Actors elsewhere (`serve`) are answered Retry from now on and keep
        // what they send for the next learner. This learner's own actors
        // flush their spools (bounded) before the ingest closes, so a normal
        // end leaves none of them holding an unanswered episode.
        let own_actors = !f.children.is_empty() || !f.threads.is_empty();
        if !own_actors {
            f.ingest.close();
        }
        f.shutdown.trigger();
        for c in &mut f.children {
            c.terminate();
        }
        // Drain while they wind down, so an ingest blocked on the full
        // queue finishes its submit. What was acknowledged is in the log
        // but not taken in: the loop makes no more updates, so an episode
        // taken now would count toward the stage budgets without the
        // updates it implies. The checkpoint's log mark stays before it,
        // and a resume trains on it.
        let deadline = Instant::now() + Duration::from_secs(10);
        let mut left = 0u64;
        while Instant::now() < deadline {
            match f.queue.as_mut().and_then(|q| q.recv(Duration::from_millis(100))) {
                Some(_) => left += 1,
                None => {
                    let children_done = f.children.iter_mut().all(|c| c.exited());
                    let threads_done = f.threads.iter().all(|h| h.is_finished());
                    if children_done && threads_done {
                        break;
                    }
                }
            }
        }
        f.ingest.close();
        // What is still queued is in the log for the next session.
        f.queue = None;
        if left > 0 {
            tracing::info!(episodes = left, "arrived while stopping: in the replay log, trained on when the run resumes");
        }
        for c in &mut f.children {
            c.stop();
        }
        for h in f.threads.drain(..) {
            match h.join() {
                Ok(Ok(_)) => {}
                Ok(Err(e)) => tracing::warn!(error = %e, "actor stopped with an error"),
                Err(_) => tracing::warn!("actor thread panicked"),
            }
        }
        f.servers.trigger();
        f.endpoints.stop();
        Ok(())
    }
}
