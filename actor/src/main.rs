//! `cpl-actor`: generate instances and evaluate policies on them.

use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::Parser;
use cpl_actor::cli::{Cli, Command};
use cpl_actor::eval::{EvalOptions, evaluate_into_fresh};
use cpl_actor::generate::generate;
use cpl_actor::instances::{Filter, select};
use cpl_actor::policy::{LearnedOptions, PolicySpec};
use cpl_actor::summary::{Reference, summarize, write_summaries};
use cpl_common::WorldSpec;

fn main() -> ExitCode {
    cpl_actor::cli::init_process(std::io::stderr);
    cpl_actor::cli::exit_code(run(Cli::parse()))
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
            time_budget,
            epsilon,
            guide,
            lstm_reset,
            unstick,
            yield_after,
            yield_radius,
            instances,
            agents,
            densities,
            out,
            overwrite,
            skip_invalid,
            reference,
            max_steps,
            vertex_rule,
            seed,
            threads,
            quiet,
            render,
        } => {
            let policy: PolicySpec = policy.parse()?;
            if max_steps == 0 {
                bail!("--max-steps must be at least 1");
            }
            let epsilon = match epsilon {
                None => 0.0,
                Some(_) if policy.network().is_none() => bail!(
                    "--epsilon applies only to checkpoint: and guided: policies (a learned network); {policy} does not explore"
                ),
                Some(e) if !(0.0..=1.0).contains(&e) => bail!("--epsilon {e}: expected a number in [0, 1]"),
                Some(e) => e,
            };
            if lstm_reset.is_some() && matches!(policy, PolicySpec::GuidedLacam { .. }) {
                bail!("--lstm-reset applies only to checkpoint: and guided: policies; guided-lacam: carries one state per configuration");
            }
            if lstm_reset.is_some() && policy.network().is_none() {
                bail!(
                    "--lstm-reset applies only to checkpoint: and guided: policies (a learned network); {policy} has no memory"
                );
            }
            let policy = match time_budget {
                None => policy,
                Some(_) if !matches!(policy, PolicySpec::Lacam { .. } | PolicySpec::GuidedLacam { .. }) => {
                    bail!("--time-budget applies only to lacam and guided-lacam: (a search); {policy} plans step by step")
                }
                Some(t) if !(t.is_finite() && t > 0.0 && t <= 3600.0) => {
                    bail!("--time-budget {t}: expected seconds in (0, 3600]")
                }
                Some(t) => policy.with_time_budget(std::time::Duration::from_secs_f64(t)),
            };
            if guide.is_some() && !matches!(policy, PolicySpec::Guided(_) | PolicySpec::GuidedLacam { .. }) {
                bail!("--guide applies only to guided: and guided-lacam: policies; {policy} is not guided");
            }
            if unstick.is_some() && !matches!(policy, PolicySpec::Checkpoint(_)) {
                bail!("--unstick applies only to checkpoint: policies (a learned network); {policy} has its own rules");
            }
            if yield_after.is_some() && !matches!(policy, PolicySpec::Checkpoint(_)) {
                bail!("--yield-after applies only to checkpoint: policies (a learned network); {policy} has its own rules");
            }
            if let Some(n) = threads {
                rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("starting worker threads")?;
            }
            let reference = reference.map(|p| Reference::read(&p)).transpose().context("reading the reference")?;
            let selection = select(&instances, &Filter { agents, densities }, skip_invalid)?;
            for e in &selection.invalid {
                tracing::warn!("skipping an invalid instance: {e}");
            }
            tracing::info!(instances = selection.instances.len(), policy = %policy, "evaluating");
            let guide = guide.unwrap_or(policy.default_guide());
            let learned = LearnedOptions { epsilon, lstm_reset, unstick, yield_after, yield_radius, guide };
            let opts = EvalOptions { policy: policy.clone(), max_steps, seed, learned, progress: !quiet, vertex_rule };
            let started = std::time::Instant::now();
            let results = evaluate_into_fresh(&selection.instances, &opts, &out, overwrite)?;
            if let Some(n) = render {
                render_first(&selection.instances, n, &out)?;
            }
            let cells = summarize(&results, reference.as_ref());
            let title = format!("{policy} on {}", instances.display());
            let skipped = skip_invalid.then_some(&selection.invalid[..]);
            write_summaries(&out, &title, &cells, reference.as_ref(), skipped)?;
            let solved = results.iter().filter(|r| r.metrics.success).count();
            tracing::info!(
                solved,
                instances = results.len(),
                skipped = selection.invalid.len(),
                seconds = format!("{:.2}", started.elapsed().as_secs_f64()),
                out = %out.display(),
                "done"
            );
        }
    }
    Ok(())
}

/// Draws the first `n` evaluated episodes (their result files in `out`) as
/// `out/render/{name}.svg`.
fn render_first(instances: &[cpl_actor::instances::LoadedInstance], n: usize, out: &std::path::Path) -> Result<()> {
    let dir = out.join("render");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let style = cpl_actor::render::Style::new(24, 300)?;
    for loaded in instances.iter().take(n) {
        let name = &loaded.file.name;
        let episode = cpl_actor::render::Episode::load(&loaded.file.map, &out.join(format!("{name}.txt")))?;
        let path = dir.join(format!("{name}.svg"));
        let svg = cpl_actor::render::animated_svg(&episode, &style);
        std::fs::write(&path, svg).with_context(|| format!("cannot write {}", path.display()))?;
    }
    tracing::info!(episodes = n.min(instances.len()), dir = %dir.display(), "rendered");
    Ok(())
}
