//! `cpl-learner`: trains CPL policies.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use cpl_learner::config::TrainConfig;
use cpl_learner::train::train;

#[derive(Parser)]
#[command(name = "cpl-learner", version, about = "cpl learner: DQN/QMIX updates and the CPL curriculum")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train with local actor threads (the embedded default).
    Train {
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
    },
    /// Print the default config as TOML.
    DefaultConfig,
}

fn main() -> ExitCode {
    cpl_common::nets::single_threaded_candle_pool();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train { config, out, resume, time_limit } => {
            let mut cfg = match &config {
                Some(p) => TrainConfig::load(p)?,
                None => TrainConfig::default(),
            };
            if let Some(o) = out {
                cfg.run.out_dir = o;
            }
            if let Some(t) = time_limit {
                cfg.run.time_limit_secs = t;
            }
            cfg.validate()?;
            let shutdown = Arc::new(AtomicBool::new(false));
            // The first SIGINT or SIGTERM stops the loop, which checkpoints
            // on its way out; a second one exits at once.
            for signal in signal_hook::consts::TERM_SIGNALS {
                signal_hook::flag::register_conditional_shutdown(*signal, 130, Arc::clone(&shutdown))
                    .context("installing the signal handler")?;
                signal_hook::flag::register(*signal, Arc::clone(&shutdown)).context("installing the signal handler")?;
            }
            let summary = train(cfg, resume, shutdown).context("training")?;
            tracing::info!(
                episodes = summary.progress.episodes,
                updates = summary.progress.updates,
                stage = summary.stage,
                finished = summary.finished,
                checkpoint = %summary.checkpoint.display(),
                "stopped"
            );
        }
        Command::DefaultConfig => print!("{}", toml::to_string(&TrainConfig::default())?),
    }
    Ok(())
}
