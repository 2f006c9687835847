//! `cpl-learner`: replay, DQN/QMIX updates and the curriculum.
//!
//! The learning core is the next piece of work (see the project's issue on
//! networks, DQN/QMIX and the curriculum). Until it lands this binary says so
//! and exits with an error, rather than pretending to train.

use std::process::ExitCode;

use clap::Parser;

#[derive(Parser)]
#[command(name = "cpl-learner", version, about = "cpl learner: replay, DQN/QMIX updates and the curriculum")]
struct Cli {
    /// Subcommand (`train`, `serve`, `stats` once the learning core lands).
    command: Option<String>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let what = cli.command.as_deref().unwrap_or("train");
    eprintln!(
        "error: cpl-learner {what}: the learning core is not built yet; \
         today cpl-actor generates instances and evaluates the rule-based policies"
    );
    ExitCode::from(2)
}
