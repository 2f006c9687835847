//! Policies: what chooses each agent's action at every step.
//!
//! Every policy, rule-based or learned, sits behind [`Policy`], so the
//! evaluation harness and the acting loop do not know which one runs.
//! [`PolicySpec`] parses the names the command line accepts.

mod distance;
mod greedy;
mod guided;
mod lacam;
mod learned;
pub mod network;
mod pibt;
mod random;
pub mod yielding;

use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;

use cpl_common::{Action, Env};

pub use distance::DistanceTables;
pub use greedy::Greedy;
pub use guided::{GuideOrder, Guided};
pub use lacam::{GUIDED_LACAM_ORDER, Lacam, SearchReport};
pub use learned::{Learned, LearnedError};
pub use pibt::Pibt;
pub use random::RandomLegal;

/// Chooses the joint action of a team, one step at a time.
pub trait Policy: Send {
    /// Prepares for a new episode on `env` (freshly reset). `seed` drives
    /// any randomness, so an episode is reproducible.
    fn reset(&mut self, env: &Env, seed: u64);

    /// Writes one action per agent into `actions` for the current state.
    fn act(&mut self, env: &Env, actions: &mut [Action]);

    /// The largest team this policy can drive, if it has a limit (a learned
    /// network's one-hot agent index has a fixed width).
    fn max_agents(&self) -> Option<usize> {
        None
    }
}

/// A policy named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySpec {
    Random,
    Greedy,
    Pibt,
    /// A learned network from a checkpoint (`checkpoint:PATH`).
    Checkpoint(PathBuf),
    /// A learned network's preferences inside PIBT (`guided:PATH`).
    Guided(PathBuf),
    /// LaCAM's search with PIBT's own order (`lacam`), planning each world
    /// within `budget`.
    Lacam { budget: std::time::Duration },
    /// LaCAM with guided PIBT as its configuration generator
    /// (`guided-lacam:PATH`).
    GuidedLacam { path: PathBuf, budget: std::time::Duration },
}

impl PolicySpec {
    pub const NAMES: &'static str = "random, greedy, pibt, lacam, checkpoint:PATH, guided:PATH, guided-lacam:PATH";

    /// The network file of a learned policy.
    pub fn network(&self) -> Option<&std::path::Path> {
        match self {
            PolicySpec::Checkpoint(p) | PolicySpec::Guided(p) | PolicySpec::GuidedLacam { path: p, .. } => Some(p),
            _ => None,
        }
    }

    /// A fresh policy of this kind; `learned` applies to a learned policy
    /// and is ignored by the others.
    pub fn build(&self, learned: LearnedOptions) -> Result<Box<dyn Policy>, LearnedError> {
        Ok(match self {
            PolicySpec::Random => Box::new(RandomLegal::default()),
            PolicySpec::Greedy => Box::new(Greedy::default()),
            PolicySpec::Pibt => Box::new(Pibt::default()),
            PolicySpec::Checkpoint(path) => Box::new(Learned::load(path, learned)?),
            PolicySpec::Guided(path) => Box::new(Guided::load(path, learned)?),
            PolicySpec::Lacam { budget } => Box::new(Lacam::new(*budget)),
            PolicySpec::GuidedLacam { path, budget } => Box::new(Lacam::guided(path, learned, *budget)?),
        })
    }

    /// The guide order this policy plays with when none is named: guided
    /// LaCAM's ([`GUIDED_LACAM_ORDER`]) or guided play's ([`GuideOrder`]'s
    /// default).
    pub fn default_guide(&self) -> GuideOrder {
        match self {
            PolicySpec::GuidedLacam { .. } => GUIDED_LACAM_ORDER,
            _ => GuideOrder::default(),
        }
    }

    /// This spec with a search policy's budget per world set to `budget`
    /// (the others have none).
    pub fn with_time_budget(self, budget: std::time::Duration) -> PolicySpec {
        match self {
            PolicySpec::Lacam { .. } => PolicySpec::Lacam { budget },
            PolicySpec::GuidedLacam { path, .. } => PolicySpec::GuidedLacam { path, budget },
            other => other,
        }
    }
}

/// How a learned policy acts.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LearnedOptions {
    /// Exploration rate (0: greedy).
    pub epsilon: f64,
    /// Start every agent's LSTM state afresh every this many steps (None:
    /// one state through the episode). Training sees sequences of
    /// `replay.seq_len` steps; this measures whether the network relies on
    /// memory longer than that.
    pub lstm_reset: Option<u32>,
    /// An agent that another agent has stopped in each of its last N steps
    /// takes one uniformly random legal action, then counts afresh (None:
    /// never). Not the paper's: a decentralised way out of the symmetric
    /// deadlocks greedy agents fall into (two agents asking for the same
    /// cell at every step), which the 5 % random actions of epsilon-greedy
    /// acting break by chance. Each agent needs only its own last outcome.
    pub unstick: Option<u32>,
    /// An agent standing on its goal with an agent that is not on its own
    /// goal within `yield_radius` (grid distance), in each of its last N
    /// steps, takes one uniformly random legal move (never `Stay`), then
    /// counts afresh (None: never). Not the paper's: it measures how many
    /// failures are agents walled in by agents that have already arrived
    /// (experiments/2026-12-23-arrived-agents-yield). Each agent needs the
    /// cells of the agents near it, which its window shows, and whether each
    /// stands on its own goal, one bit the observation does not carry exactly.
    pub yield_after: Option<u32>,
    /// See `yield_after`; 1 (the four neighbours) by default, at most 5 (the
    /// window's reach).
    pub yield_radius: u32,
    /// How a guided policy turns Q-values into preferences.
    pub guide: GuideOrder,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("unknown policy '{0}': expected one of {names}", names = PolicySpec::NAMES)]
pub struct UnknownPolicy(pub String);

impl FromStr for PolicySpec {
    type Err = UnknownPolicy;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "random" => Ok(PolicySpec::Random),
            "greedy" => Ok(PolicySpec::Greedy),
            "pibt" => Ok(PolicySpec::Pibt),
            "lacam" => Ok(PolicySpec::Lacam { budget: lacam::DEFAULT_BUDGET }),
            other => match (other.strip_prefix("checkpoint:"), other.strip_prefix("guided:"), other.strip_prefix("guided-lacam:")) {
                (Some(path), _, _) if !path.is_empty() => Ok(PolicySpec::Checkpoint(PathBuf::from(path))),
                (_, Some(path), _) if !path.is_empty() => Ok(PolicySpec::Guided(PathBuf::from(path))),
                (_, _, Some(path)) if !path.is_empty() => {
                    Ok(PolicySpec::GuidedLacam { path: PathBuf::from(path), budget: lacam::DEFAULT_BUDGET })
                }
                _ => Err(UnknownPolicy(other.to_string())),
            },
        }
    }
}

impl fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PolicySpec::Random => f.write_str("random"),
            PolicySpec::Greedy => f.write_str("greedy"),
            PolicySpec::Pibt => f.write_str("pibt"),
            PolicySpec::Checkpoint(p) => write!(f, "checkpoint:{}", p.display()),
            PolicySpec::Guided(p) => write!(f, "guided:{}", p.display()),
            PolicySpec::Lacam { .. } => f.write_str("lacam"),
            PolicySpec::GuidedLacam { path, .. } => write!(f, "guided-lacam:{}", path.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_refused() {
        for name in ["random", "greedy", "pibt", "lacam", "checkpoint:models/x.safetensors", "guided:models/x.safetensors", "guided-lacam:models/x.safetensors"] {
            assert_eq!(name.parse::<PolicySpec>().unwrap().to_string(), name);
        }
        let err = "astar".parse::<PolicySpec>().unwrap_err();
        assert_eq!(err.to_string(), "unknown policy 'astar': expected one of random, greedy, pibt, lacam, checkpoint:PATH, guided:PATH, guided-lacam:PATH");
        assert!("checkpoint:".parse::<PolicySpec>().is_err());
        assert!("guided:".parse::<PolicySpec>().is_err());
    }
}
