//! Policies: what chooses each agent's action at every step.
//!
//! Every policy, rule-based or learned, sits behind [`Policy`], so the
//! evaluation harness and the acting loop do not know which one runs.
//! [`PolicySpec`] parses the names the command line accepts.

mod distance;
mod greedy;
mod pibt;
mod random;

use std::fmt;
use std::str::FromStr;

use cpl_common::{Action, Env};

pub use distance::DistanceTables;
pub use greedy::Greedy;
pub use pibt::Pibt;
pub use random::RandomLegal;

/// Chooses the joint action of a team, one step at a time.
pub trait Policy: Send {
    /// Prepares for a new episode on `env` (freshly reset). `seed` drives
    /// any randomness, so an episode is reproducible.
    fn reset(&mut self, env: &Env, seed: u64);

    /// Writes one action per agent into `actions` for the current state.
    fn act(&mut self, env: &Env, actions: &mut [Action]);
}

/// A policy named on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicySpec {
    Random,
    Greedy,
    Pibt,
}

impl PolicySpec {
    pub const NAMES: &'static str = "random, greedy, pibt";

    /// A fresh policy of this kind.
    pub fn build(&self) -> Box<dyn Policy> {
        match self {
            PolicySpec::Random => Box::new(RandomLegal::default()),
            PolicySpec::Greedy => Box::new(Greedy::default()),
            PolicySpec::Pibt => Box::new(Pibt::default()),
        }
    }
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
            other => Err(UnknownPolicy(other.to_string())),
        }
    }
}

impl fmt::Display for PolicySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PolicySpec::Random => "random",
            PolicySpec::Greedy => "greedy",
            PolicySpec::Pibt => "pibt",
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_refused() {
        for name in ["random", "greedy", "pibt"] {
            assert_eq!(name.parse::<PolicySpec>().unwrap().to_string(), name);
        }
        let err = "astar".parse::<PolicySpec>().unwrap_err();
        assert_eq!(err.to_string(), "unknown policy 'astar': expected one of random, greedy, pibt");
    }
}
