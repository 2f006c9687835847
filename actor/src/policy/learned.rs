//! The learned policy: the shared agent network, each agent acting on its
//! own observation only (decentralised execution), greedy over its legal
//! actions, or epsilon-greedy when asked, and with the unsticking rule of
//! [`LearnedOptions::unstick`] when asked.

use std::path::Path;

use cpl_common::{Action, AgentIndex, Env, Outcome, Rng};

use super::{LearnedOptions, Policy};
use super::network::{NetworkDriver, greedy_legal, random_legal, uniform};
use cpl_common::checkpoint::{CheckpointError, read_checkpoint};

pub struct Learned {
    driver: NetworkDriver,
    index: AgentIndex,
    opts: LearnedOptions,
    rng: Rng,
    /// Per agent: how many steps running another agent has stopped it.
    blocked: Vec<u32>,
    /// Per agent: how many steps running it has stood on its goal beside an
    /// agent off its own ([`LearnedOptions::yield_after`]).
    crowded: Vec<u32>,
}

#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("{path}: {source}")]
    Network { path: String, source: super::network::NetworkError },
}

impl Learned {
    pub fn load(path: &Path, opts: LearnedOptions) -> Result<Learned, LearnedError> {
        let (sidecar, bytes) = read_checkpoint(path)?;
        let mut driver = NetworkDriver::from_safetensors(&bytes, &sidecar.model, sidecar.layout())
            .map_err(|source| LearnedError::Network { path: path.display().to_string(), source })?;
        driver.set_lstm_reset(opts.lstm_reset);
        let index = if sidecar.stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot };
        Ok(Learned { driver, index, opts, rng: Rng::new(0), blocked: Vec::new(), crowded: Vec::new() })
    }

}

impl Policy for Learned {
    fn reset(&mut self, env: &Env, seed: u64) {
        self.rng = Rng::new(seed);
        self.blocked = vec![0; env.num_agents()];
        self.crowded = vec![0; env.num_agents()];
        // The harness checks team sizes before running (see `eval`), so a
        // failure here is a bug, not bad input.
        self.driver.reset(env).expect("observer for a validated instance");
    }

    fn act(&mut self, env: &Env, actions: &mut [Action]) {
        let epsilon = self.opts.epsilon;
        let q = self.driver.q_values(env, self.index).expect("network step on validated shapes");
        for (i, a) in actions.iter_mut().enumerate() {
            let legal = env.legal_actions(i);
            // Before the first step every outcome is `Stayed`.
            self.blocked[i] = if env.outcomes()[i] == Outcome::Blocked { self.blocked[i] + 1 } else { 0 };
            let unstick = self.opts.unstick.is_some_and(|n| self.blocked[i] >= n);
            if unstick {
                self.blocked[i] = 0;
            }
            if let Some(n) = self.opts.yield_after {
                self.crowded[i] = if beside_unfinished(env, i, self.opts.yield_radius) { self.crowded[i] + 1 } else { 0 };
                if self.crowded[i] >= n {
                    self.crowded[i] = 0;
                    if let Some(step_aside) = uniform(&mut self.rng, Action::ALL[1..].iter().copied().filter(|m| legal[m.index()])) {
                        *a = step_aside;
                        continue;
                    }
                }
            }
            *a = if unstick || (epsilon > 0.0 && self.rng.unit_f64() < epsilon) {
                random_legal(&mut self.rng, &legal)
            } else {
                greedy_legal(&q[i * Action::COUNT..(i + 1) * Action::COUNT], &legal)
            };
        }
    }

    /// The widest team the network's one-hot index admits.
    fn max_agents(&self) -> Option<usize> {
        Some(self.driver.layout().index_width)
    }
}

/// Whether agent `i` stands on its goal with an agent that is off its own
/// goal within `radius` steps of grid distance (1: on one of its four
/// neighbouring cells), obstacles not counted.
fn beside_unfinished(env: &Env, i: usize, radius: u32) -> bool {
    let (pos, goals, grid) = (env.positions(), env.goals(), env.grid());
    let (x, y) = grid.xy(pos[i]);
    pos[i] == goals[i]
        && (0..pos.len()).any(|j| {
            let (u, v) = grid.xy(pos[j]);
            j != i && pos[j] != goals[j] && x.abs_diff(u) + y.abs_diff(v) <= radius
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::Instance;
    use cpl_common::grid::Grid;

    fn env(starts: &[(u32, u32)], goals: &[(u32, u32)]) -> Env {
        Env::new(&Instance::from_xy(Grid::from_ascii(&["....", "..@.", "...."]), starts, goals), 16)
    }

    #[test]
    fn only_an_arrived_agent_beside_an_unfinished_one_is_crowded() {
        // Agent 0 on its goal, agent 1 beside it and off its own.
        let e = env(&[(1, 1), (0, 1)], &[(1, 1), (3, 0)]);
        assert!(beside_unfinished(&e, 0, 1));
        assert!(!beside_unfinished(&e, 1, 1), "agent 1 is off its goal");
        // The neighbour stands on its own goal.
        let e = env(&[(1, 1), (0, 1)], &[(1, 1), (0, 1)]);
        assert!(!beside_unfinished(&e, 0, 1));
        // Diagonal is two steps away, and so is an agent behind an obstacle.
        let e = env(&[(1, 1), (0, 0), (3, 1)], &[(1, 1), (3, 2), (0, 2)]);
        assert!(!beside_unfinished(&e, 0, 1));
        assert!(beside_unfinished(&e, 0, 2));
        let e = env(&[(1, 1), (3, 1)], &[(1, 1), (0, 2)]);
        assert!(!beside_unfinished(&e, 0, 1) && beside_unfinished(&e, 0, 2));
    }
}
