//! The `cpl-actor` command line, here rather than in the binary so tests
//! can parse what deploy/ runs with the real parser.

use std::path::PathBuf;

use clap::builder::RangedU64ValueParser;
use clap::{Parser, Subcommand};

use cpl_common::transport::MAX_YIELD_RADIUS;
use cpl_common::{DEFAULT_MAX_STEPS, VertexRule};

use crate::render::RenderArgs;
use crate::serve::RunArgs;

#[derive(Parser)]
#[command(name = "cpl-actor", version, about = "cpl actor: MAPF instances, policies and the evaluation harness")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
    /// Play for a learner: join it, act with its newest weights, send it
    /// every episode, reconnect when it goes away.
    Run(RunArgs),
    /// Write seeded random worlds as MovingAI .map/.scen pairs named {agents}_{density}_{id}.
    #[command(allow_negative_numbers = true)]
    Generate {
        /// Grid side (square worlds).
        #[arg(long, default_value_t = 20)]
        size: u32,
        /// Obstacle probability per cell, in [0, 1).
        #[arg(long, default_value_t = 0.0)]
        density: f64,
        #[arg(long, default_value_t = 8)]
        agents: usize,
        #[arg(long, default_value_t = 100)]
        count: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
    },
    /// Run a policy on every selected instance and write result files and summaries.
    // Negative numbers are values, so `--agents -3` is refused as an invalid
    // number rather than as an unknown flag.
    #[command(allow_negative_numbers = true)]
    Eval {
        /// random, greedy, pibt, lacam (LaCAM's search, PIBT's order), checkpoint:PATH (a learned
        /// policy), guided:PATH (a learned policy's preferences inside PIBT) or guided-lacam:PATH
        /// (LaCAM with guided PIBT generating its configurations).
        #[arg(long)]
        policy: String,
        /// How long lacam or guided-lacam: may search one world, in seconds (default 5, the budget of
        /// shared/benchmarks/pico-20x20-lacam.csv); a world not solved in time counts as unsolved.
        #[arg(long, value_name = "SECS")]
        time_budget: Option<f64>,
        /// Exploration rate of a checkpoint: policy, in [0, 1] (default 0: greedy); for a guided:
        /// policy, how often an agent's preferences are a random order.
        #[arg(long)]
        epsilon: Option<f64>,
        /// How a guided: or guided-lacam: policy orders an agent's next cells: margin[=M] (by Q-value,
        /// but the cells within M of the best in PIBT's order; guided:'s default, M = 5), q (by Q-value
        /// alone),
        /// q-dist[=TIE] (Q minus TIE times the distance to the goal; 0.01), dist-q (PIBT's order,
        /// Q-values breaking its ties; guided-lacam:'s default).
        #[arg(long, value_name = "ORDER")]
        guide: Option<crate::policy::GuideOrder>,
        /// Start a checkpoint: policy's LSTM states afresh every N steps
        /// (training sees replay.seq_len-step sequences; this measures
        /// whether the network leans on longer memory).
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
        lstm_reset: Option<u32>,
        /// A checkpoint: policy's agent that another agent has stopped N steps running takes one
        /// random legal action (not the paper's: it breaks the deadlocks greedy agents can fall
        /// into; experiments/2026-12-18-greedy-deadlocks-unstick measures it).
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
        unstick: Option<u32>,
        /// A checkpoint: policy's agent that has stood on its goal with an agent off its own goal
        /// within --yield-radius, N steps running, steps aside with one random legal move (not the
        /// paper's: it measures how many failures are agents walled in by arrived ones;
        /// experiments/2026-12-23-arrived-agents-yield).
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
        yield_after: Option<u32>,
        /// How near, in grid steps, an agent off its goal makes an arrived one yield (1: the four
        /// neighbours; 5: the window's reach).
        #[arg(long, value_name = "R", default_value_t = 1, requires = "yield_after",
              value_parser = clap::value_parser!(u32).range(1..=i64::from(MAX_YIELD_RADIUS)))]
        yield_radius: u32,
        /// Directory of {agents}_{density}_{id}.map/.scen pairs.
        #[arg(long)]
        instances: PathBuf,
        /// Keep only these agent counts (repeatable).
        #[arg(long = "agents")]
        agents: Vec<usize>,
        /// Keep only these densities (repeatable).
        #[arg(long = "density")]
        densities: Vec<f64>,
        /// Where result files and summary.csv / summary.md go; it must hold no earlier results.
        #[arg(long)]
        out: PathBuf,
        /// Clear the result files and summaries an earlier eval left in --out (only those) first.
        #[arg(long)]
        overwrite: bool,
        /// Report invalid instance files (on standard error, in summary.md and skipped.csv) and
        /// evaluate the rest, instead of stopping before anything runs.
        #[arg(long)]
        skip_invalid: bool,
        /// A CSV of reference results (instance,...,solved,makespan,...) to compare with.
        #[arg(long)]
        reference: Option<PathBuf>,
        /// Step cap per episode.
        #[arg(long, default_value_t = DEFAULT_MAX_STEPS)]
        max_steps: u32,
        /// How the environment settles agents asking for one cell: stop-all (all of them stay)
        /// or lowest-index (the lowest-indexed one may enter; not the paper's, which does not
        /// say; experiments/2026-12-22-lowest-index-rule measures it). Result files made with lowest-index say so.
        #[arg(long, default_value_t = VertexRule::StopAll)]
        vertex_rule: VertexRule,
        /// Base seed of the policy's randomness (tie-breaking).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Worker threads, at least 1 (default: one per core).
        #[arg(long, value_parser = RangedU64ValueParser::<usize>::new().range(1..))]
        threads: Option<usize>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Also draw the first N episodes as animated SVGs, in `<out>/render/`
        /// (what `cpl-actor render` draws from a result file).
        #[arg(long, value_name = "N")]
        render: Option<usize>,
    },
    /// Draw one episode (a map and a result file) as an animated SVG, and optionally PNG stills.
    Render(RenderArgs),
}

/// What both binaries (`cpl-actor`, `cpl-learner`) do before parsing their
/// command line: candle's element-wise ops on one thread (rayon's pool is
/// the one that runs), freed memory kept instead of given back each step,
/// and logs (`RUST_LOG`, `info` by default) to `writer`, coloured only for
/// a person at a terminal.
pub fn init_process<W>(writer: W)
where
    W: for<'w> tracing_subscriber::fmt::MakeWriter<'w> + Send + Sync + 'static,
{
    // Started as a probe of shm services (see probe_main): do that, exit.
    cpl_common::transport::shm::probe_main();
    cpl_common::nets::single_threaded_candle_pool();
    cpl_common::nets::keep_freed_memory();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(writer)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}

/// A binary's exit: success, or the error's whole chain on stderr and a
/// failure code.
pub fn exit_code(result: anyhow::Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", cpl_common::report::chain(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}
