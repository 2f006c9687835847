//! `cpl-actor`: generate instances and evaluate policies on them.

use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Parser;
use cpl_actor::cli::{Cli, Command};
use cpl_actor::eval::{EvalOptions, evaluate};
use cpl_actor::generate::generate;
use cpl_actor::instances::{Filter, discover};
use cpl_actor::policy::PolicySpec;
use cpl_actor::summary::{Reference, summarize, write_summaries};
use cpl_common::WorldSpec;

fn main() -> ExitCode {
    cpl_common::nets::single_threaded_candle_pool();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not into log files.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cpl_common::report::chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}


fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run(args) => cpl_actor::serve::run_command(args)?,
        Command::Render(args) => cpl_actor::render::run_command(args)?,
        Command::Generate { size, density, agents, count, seed, out } => {
            let spec = WorldSpec { width: size, height: size, density, agents };
            let maps = generate(&spec, count, seed, &out).context("generating instances")?;
            tracing::info!(count = maps.len(), out = %out.display(), "wrote instances");
        }
        Command::Eval {
            policy,
            epsilon,
            instances,
            agents,
            densities,
            out,
            reference,
            max_steps,
            seed,
            threads,
            quiet,
        } => {
            let policy: PolicySpec = policy.parse()?;
            if max_steps == 0 {
                bail!("--max-steps must be at least 1");
            }
            if let Some(n) = threads {
                rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("starting worker threads")?;
            }
            let reference = reference.map(|p| Reference::read(&p)).transpose().context("reading the reference")?;
            let files = discover(&instances, &Filter { agents, densities })?;
            tracing::info!(instances = files.len(), policy = %policy, "evaluating");
            if !(0.0..=1.0).contains(&epsilon) {
                bail!("--epsilon {epsilon}: expected a number in [0, 1]");
            }
            let opts = EvalOptions { policy: policy.clone(), max_steps, seed, epsilon, progress: !quiet };
            let started = std::time::Instant::now();
            let results = evaluate(&files, &opts, &out)?;
            let cells = summarize(&results, reference.as_ref());
            let title = format!("{policy} on {}", instances.display());
            write_summaries(&out, &title, &cells, reference.as_ref())?;
            let solved = results.iter().filter(|r| r.metrics.success).count();
            tracing::info!(
                solved,
                instances = results.len(),
                seconds = format!("{:.2}", started.elapsed().as_secs_f64()),
                out = %out.display(),
                "done"
            );
        }
    }
    Ok(())
}
