//! `cpl-learner`: trains CPL policies, embedded or as a service.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use cpl_common::transport::Shutdown;
use cpl_learner::config::TrainConfig;
use cpl_learner::endpoints::Access;
use cpl_learner::sources::Mode;
use cpl_learner::train::{TrainOptions, train};

#[derive(Parser)]
#[command(name = "cpl-learner", version, about = "cpl learner: DQN/QMIX updates and the CPL curriculum")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct RunArgs {
    /// TOML config (see configs/); defaults apply to anything left out.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override run.out_dir.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue from the checkpoint in the output directory, if any.
    #[arg(long)]
    resume: bool,
    /// Override run.time_limit_secs.
    #[arg(long)]
    time_limit: Option<u64>,
}

#[derive(Subcommand)]
enum Command {
    /// Train with local actors (the embedded default): `run.actors` actor
    /// processes over `transport.kind` (iceoryx2 unless set otherwise).
    Train {
        #[command(flatten)]
        run: RunArgs,
    },
    /// Run the learner alone and train on what actors that join send.
    Serve {
        #[command(flatten)]
        run: RunArgs,
        /// Listen for gRPC actors (and stats) here, e.g. 0.0.0.0:50051.
        #[arg(long)]
        grpc: Option<String>,
        /// Serve iceoryx2 actors on this host under this run name.
        #[arg(long)]
        shm: Option<String>,
        /// A file holding the token actors must present (or set CPL_TOKEN).
        #[arg(long)]
        token_file: Option<PathBuf>,
        /// PEM certificate for gRPC over TLS (with --tls-key).
        #[arg(long, requires = "tls_key")]
        tls_cert: Option<PathBuf>,
        /// PEM private key for gRPC over TLS.
        #[arg(long, requires = "tls_cert")]
        tls_key: Option<PathBuf>,
    },
    /// Print a learner's training stats.
    Stats {
        /// The learner's gRPC address.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        addr: String,
        /// Keep printing as the stats change.
        #[arg(long)]
        watch: bool,
        /// PEM certificate to trust for an https:// learner.
        #[arg(long)]
        tls_ca: Option<PathBuf>,
    },
    /// Ask a learner's gRPC health service whether it is serving; exits 0
    /// if so and 1 if not (a container's healthcheck or probe).
    Health {
        /// The learner's gRPC address.
        #[arg(long, default_value = "http://127.0.0.1:50051")]
        addr: String,
        /// The service to ask about: "" (the whole server), cpl.v1.Learner
        /// or cpl.v1.Stats.
        #[arg(long, default_value = "")]
        service: String,
        /// PEM certificate to trust for an https:// learner.
        #[arg(long)]
        tls_ca: Option<PathBuf>,
        /// Seconds to wait for an answer.
        #[arg(long, default_value_t = 3)]
        timeout: u64,
    },
    /// Say what a run folder's replay log holds: records on disk, retired
    /// ones, duplicates and torn tails, beside the checkpoint's counts.
    Log {
        /// The run folder (run.out_dir).
        #[arg(long)]
        run: PathBuf,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Print the default config as TOML.
    DefaultConfig,
    /// One actor process, as `cpl-actor run` (what `train` starts).
    #[command(hide = true)]
    RunActor(cpl_actor::serve::RunArgs),
}

fn main() -> ExitCode {
    cpl_common::nets::single_threaded_candle_pool();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not into log files.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn load(args: &RunArgs) -> Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(p) => TrainConfig::load(p)?,
        None => TrainConfig::default(),
    };
    if let Some(o) = &args.out {
        cfg.run.out_dir = o.clone();
    }
    if let Some(t) = args.time_limit {
        cfg.run.time_limit_secs = t;
    }
    cfg.validate()?;
    Ok(cfg)
}


fn train_with(cfg: TrainConfig, opts: TrainOptions) -> Result<()> {
    let shutdown = Shutdown::new();
    shutdown.on_signals().context("installing the signal handler")?;
    let summary = train(cfg.clone(), &opts, shutdown.clone()).context("training")?;
    tracing::info!(
        episodes = summary.progress.episodes,
        updates = summary.progress.updates,
        stage = summary.stage,
        finished = summary.finished,
        checkpoint = %summary.checkpoint.display(),
        "stopped"
    );
    if cfg.run.final_eval_worlds > 0 && !shutdown.is_triggered() {
        let table = cpl_learner::final_eval::final_eval(&cfg, &summary.checkpoint, summary.stage)?;
        println!("{table}");
    }
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train { run } => {
            let cfg = load(&run)?;
            train_with(cfg, TrainOptions { resume: run.resume, mode: Mode::Embedded })?;
        }
        Command::Serve { run, grpc, shm, token_file, tls_cert, tls_key } => {
            let cfg = load(&run)?;
            if grpc.is_none() && shm.is_none() {
                anyhow::bail!("serve needs somewhere to listen: --grpc ADDR, --shm NAME, or both");
            }
            let token = cpl_common::transport::read_token(token_file.as_deref())?;
            let access = Access { token, tls: tls_cert.zip(tls_key) };
            train_with(cfg, TrainOptions { resume: run.resume, mode: Mode::Serve { grpc, shm, access } })?;
        }
        Command::Stats { addr, watch, tls_ca } => {
            let opts = cpl_common::transport::grpc::GrpcClientOptions { tls_ca_pem: tls_ca, ..Default::default() };
            cpl_learner::stats_cli::print(&addr, watch, &opts)?
        }
        Command::Health { addr, service, tls_ca, timeout } => {
            let opts = cpl_common::transport::grpc::GrpcClientOptions {
                tls_ca_pem: tls_ca,
                request_timeout: std::time::Duration::from_secs(timeout.max(1)),
                ..Default::default()
            };
            let serving = cpl_common::transport::grpc::check_health(&addr, &service, &opts)?;
            let what = if service.is_empty() { "the server".to_string() } else { service };
            if !serving {
                anyhow::bail!("{addr}: {what} is not serving");
            }
            println!("{addr}: {what} is serving");
        }
        Command::Log { run, json } => cpl_learner::run_dir::print_log_summary(&run, json)?,
        Command::RunActor(args) => cpl_actor::serve::run_command(args)?,
        Command::DefaultConfig => print!("{}", toml::to_string(&TrainConfig::default())?),
    }
    Ok(())
}
