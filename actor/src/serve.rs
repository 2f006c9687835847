//! `cpl-actor run`: one actor process. It joins a learner (over gRPC or
//! iceoryx2), takes the run's spec from it, and plays `envs` environments
//! on threads of its own, sending every episode and acting with the
//! newest weights, until it is told to stop. The transport's client
//! reconnects by itself, with backoff, when the learner goes away, and
//! resends what the learner had not answered.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use cpl_common::Rng;
use cpl_common::episode::Episode;
use cpl_common::transport::{
    ActorLink, EpisodeSink, JoinReply, JoinRequest, LinkError, Shutdown, Weights, WeightsSource, new_incarnation,
};

use cpl_common::transport::grpc::{GrpcActor, GrpcClientOptions};
use cpl_common::transport::shm::{ShmActor, ShmActorConfig};

use crate::acting::{ActingConfig, Actor, ActorStats};

/// Where the learner is.
#[derive(Clone, Debug)]
pub enum LearnerAddr {
    /// A gRPC URL (`http://host:port`, or `https://` for TLS).
    Grpc { url: String, token: Option<String>, tls_ca: Option<std::path::PathBuf> },
    /// An iceoryx2 run name on this host.
    Shm { run: String },
}

#[derive(Clone, Debug)]
pub struct ActorOptions {
    pub learner: LearnerAddr,
    /// Shown in the learner's stats.
    pub name: String,
    /// Environments played at once, each on its own thread.
    pub envs: usize,
    /// Episodes kept unanswered before the actor waits.
    pub spool: usize,
}

/// `cpl-actor run`'s flags (also `cpl-learner run-actor`'s, so `train`
/// can start actors from its own binary).
#[derive(Clone, Debug, clap::Args)]
pub struct RunArgs {
    /// The learner's gRPC address (http://host:port, https:// for TLS).
    #[arg(long, conflicts_with = "shm", required_unless_present = "shm")]
    pub learner: Option<String>,
    /// The learner's iceoryx2 run name (same host).
    #[arg(long)]
    pub shm: Option<String>,
    /// Environments played at once, each on a thread.
    #[arg(long, default_value_t = 1)]
    pub envs: usize,
    /// Shown in the learner's stats (default: <hostname>-<pid>).
    #[arg(long)]
    pub name: Option<String>,
    /// Episodes kept unanswered before the actor waits.
    #[arg(long, default_value_t = 8)]
    pub spool: usize,
    /// A file holding the learner's token (or set CPL_TOKEN).
    #[arg(long)]
    pub token_file: Option<std::path::PathBuf>,
    /// PEM certificate to trust for an https:// learner.
    #[arg(long)]
    pub tls_ca: Option<std::path::PathBuf>,
}

impl RunArgs {
    pub fn options(self) -> Result<ActorOptions> {
        let token = cpl_common::transport::read_token(self.token_file.as_deref())?;
        let learner = match (self.learner, self.shm) {
            (Some(url), None) => LearnerAddr::Grpc { url, token, tls_ca: self.tls_ca },
            (None, Some(run)) => LearnerAddr::Shm { run },
            _ => bail!("give the learner as --learner URL or --shm NAME"),
        };
        let name = self.name.unwrap_or_else(default_name);
        Ok(ActorOptions { learner, name, envs: self.envs, spool: self.spool })
    }
}

/// The whole command: parse, install the signal handler, play until told
/// to stop.
pub fn run_command(args: RunArgs) -> Result<()> {
    let opts = args.options()?;
    let shutdown = Shutdown::new();
    shutdown.on_signals().context("installing the signal handler")?;
    let stats = run(&opts, shutdown)?;
    tracing::info!(episodes = stats.episodes, steps = stats.steps, "stopped");
    Ok(())
}

/// A connection shared by the process's environment threads.
struct Shared(Arc<Mutex<Box<dyn ActorLink>>>);

impl EpisodeSink for Shared {
    fn send(&mut self, episode: Episode) -> Result<(), LinkError> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).send(episode)
    }

    fn flush(&mut self, timeout: Duration) -> usize {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).flush(timeout)
    }

    fn playing(&mut self, version: u64) {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).playing(version)
    }
}

impl WeightsSource for Shared {
    fn latest(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).latest(have)
    }
}

fn connect(opts: &ActorOptions, request: JoinRequest, shutdown: &Shutdown) -> Result<(Box<dyn ActorLink>, JoinReply)> {
    match &opts.learner {
        LearnerAddr::Grpc { url, token, tls_ca } => {
            let o = GrpcClientOptions {
                token: token.clone(),
                tls_ca_pem: tls_ca.clone(),
                spool_capacity: opts.spool,
                ..GrpcClientOptions::default()
            };
            let link = GrpcActor::connect(url, request, o, shutdown.clone())
                .with_context(|| format!("joining the learner at {url}"))?;
            let reply = link.reply().clone();
            Ok((Box::new(link), reply))
        }
        LearnerAddr::Shm { run } => {
            let mut c = ShmActorConfig::new(run.clone());
            c.spool_capacity = opts.spool;
            c.probe = cpl_common::transport::shm::own_probe();
            let link = ShmActor::connect(c, request, shutdown.clone())
                .with_context(|| format!("joining run {run:?} over iceoryx2"))?;
            let reply = link.reply().clone();
            Ok((Box::new(link), reply))
        }
    }
}

/// Plays for the learner until `shutdown`; then waits briefly for the
/// learner to answer what is in flight.
pub fn run(opts: &ActorOptions, shutdown: Shutdown) -> Result<ActorStats> {
    if opts.envs == 0 {
        bail!("--envs 0: an actor plays at least one environment");
    }
    let request = JoinRequest::new(opts.name.clone(), new_incarnation());
    let (link, reply) = connect(opts, request.clone(), &shutdown)?;
    tracing::info!(actor = reply.actor, run = %reply.spec.run, envs = opts.envs, "joined");
    let link = Arc::new(Mutex::new(link));
    let mut handles = Vec::new();
    for env in 0..opts.envs {
        let seed = Rng::derive(reply.spec.seed ^ request.incarnation, (reply.actor as u64) << 16 | env as u64).next_u64();
        let acting = ActingConfig::from_spec(&reply.spec, seed);
        let mut shared = Shared(link.clone());
        let stop = shutdown.clone();
        // One single-thread pool per environment: candle's matmuls go to
        // the current rayon pool, and the threads must not queue behind
        // each other there.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).thread_name(move |_| format!("env-{env}")).build()?;
        handles.push(
            std::thread::Builder::new()
                .name(format!("env-{env}-main"))
                .spawn(move || pool.install(|| Actor::new(acting).run(&mut shared, &stop)))?,
        );
    }
    let mut total = ActorStats::default();
    let mut failure = None;
    for h in handles {
        match h.join() {
            Ok(Ok(s)) => {
                total.episodes += s.episodes;
                total.steps += s.steps;
                total.successes += s.successes;
            }
            Ok(Err(e)) => {
                // One environment failing stops the others.
                shutdown.trigger();
                failure.get_or_insert(e);
            }
            Err(_) => {
                shutdown.trigger();
                failure.get_or_insert(crate::acting::ActingError::NoWeights);
            }
        }
    }
    let left = link.lock().unwrap_or_else(|e| e.into_inner()).flush(Duration::from_secs(3));
    if left > 0 {
        tracing::warn!(unanswered = left, "stopping with episodes the learner has not answered");
    }
    if let Some(e) = failure {
        return Err(e).context("acting");
    }
    Ok(total)
}

/// `<hostname>-<pid>`: unique on a host, and in a container (where every
/// actor may be pid 7) the hostname tells the containers apart.
fn default_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    match host.trim() {
        "" => format!("actor-{}", std::process::id()),
        host => format!("{host}-{}", std::process::id()),
    }
}
