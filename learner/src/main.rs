//! `cpl-learner`: trains CPL policies, embedded or as a service.

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Parser;
use cpl_learner::cli::{Cli, Command, RunArgs};
use cpl_common::transport::Shutdown;
use cpl_learner::config::TrainConfig;
use cpl_learner::endpoints::Access;
use cpl_learner::sources::Mode;
use cpl_learner::train::{Start, TrainOptions, train};

fn main() -> ExitCode {
    cpl_actor::cli::init_process(cpl_learner::progress::Stderr);
    cpl_actor::cli::exit_code(run(Cli::parse()))
}

fn load(args: &RunArgs) -> Result<TrainConfig> {
    let mut cfg = match &args.config {
        Some(path) => TrainConfig::load_with(Some(path), &args.set)?,
        None => TrainConfig::built_in_with(&args.set)?,
    };
    if let Some(o) = &args.out {
        cfg.run.out_dir = o.clone();
    }
    if let Some(seed) = args.seed {
        cfg.train.seed = seed;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// What `args` say to do with the run folder and how long to run.
fn options(args: &RunArgs, mode: Mode) -> TrainOptions {
    let start = match (args.resume, args.fresh) {
        (true, _) if args.branch => Start::Branch,
        (true, _) => Start::Resume,
        (_, true) => Start::Over,
        _ => Start::New,
    };
    TrainOptions { start, mode, session_limit: args.time_limit.map(std::time::Duration::from_secs) }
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

/// A command that only prints ends quietly when its reader goes away
/// (`cpl-learner stats | head`), as other Unix tools do, instead of
/// panicking on the broken pipe. Only for those: a server keeps Rust's
/// ignored SIGPIPE, so a peer that hangs up is an error on that socket.
fn quiet_on_broken_pipe() {
    // SAFETY: restoring a signal's default disposition before any thread
    // that could be writing is started.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn run(cli: Cli) -> Result<()> {
    if matches!(cli.command, Command::Stats { .. } | Command::Log { .. } | Command::DefaultConfig) {
        quiet_on_broken_pipe();
    }
    match cli.command {
        Command::Train { run } => {
            let cfg = load(&run)?;
            train_with(cfg, options(&run, Mode::Embedded))?;
        }
        Command::Serve { run, grpc, shm, token_file, tls_cert, tls_key } => {
            let cfg = load(&run)?;
            if grpc.is_none() && shm.is_none() {
                anyhow::bail!("serve needs somewhere to listen: --grpc ADDR, --shm NAME, or both");
            }
            let token = cpl_common::transport::read_token(token_file.as_deref())?;
            let access = Access { token, tls: tls_cert.zip(tls_key) };
            train_with(cfg, options(&run, Mode::Serve { grpc, shm, access }))?;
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
        Command::Plot { inputs, out } => {
            let curves = inputs.iter().map(|p| cpl_learner::plot::Curve::read(p)).collect::<Result<Vec<_>>>()?;
            let out = out.unwrap_or_else(|| cpl_learner::plot::default_out(&inputs[0]));
            cpl_common::checkpoint::write_atomic(&out, cpl_learner::plot::svg(&curves).as_bytes())
                .with_context(|| format!("writing {}", out.display()))?;
            println!("{}", out.display());
        }
        Command::DefaultConfig => print!("{}", TrainConfig::default().to_documented_toml()?),
    }
    Ok(())
}
