//! The learned policy: the shared agent network, each agent acting on its
//! own observation only (decentralised execution), greedy over its legal
//! actions, or epsilon-greedy when asked, and with the unsticking rule of
//! [`LearnedOptions::unstick`] when asked.

use std::path::Path;

use cpl_common::{Action, AgentIndex, Env, Outcome, Rng};

use super::{LearnedOptions, Policy};
use super::network::{NetworkDriver, greedy_legal, random_legal};
use super::yielding::Yielder;
use cpl_common::checkpoint::{CheckpointError, read_checkpoint};

pub struct Learned {
    driver: NetworkDriver,
    index: AgentIndex,
    opts: LearnedOptions,
    rng: Rng,
    /// Per agent: how many steps running another agent has stopped it.
    blocked: Vec<u32>,
    /// [`LearnedOptions::yield_after`]'s rule, when asked.
    yielder: Option<Yielder>,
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
        let (driver, index) = load_network(path, opts)?;
        Ok(Learned { driver, index, opts, rng: Rng::new(0), blocked: Vec::new(), yielder: None })
    }
}

/// The agent network of the checkpoint at `path`, ready to drive a team,
/// and how it reads the agent index (a stage-1 network saw none).
pub(super) fn load_network(path: &Path, opts: LearnedOptions) -> Result<(NetworkDriver, AgentIndex), LearnedError> {
    let (sidecar, bytes) = read_checkpoint(path)?;
    let mut driver = NetworkDriver::from_safetensors(&bytes, &sidecar.model, sidecar.layout())
        .map_err(|source| LearnedError::Network { path: path.display().to_string(), source })?;
    driver.set_lstm_reset(opts.lstm_reset);
    let index = if sidecar.stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot };
    Ok((driver, index))
}

impl Policy for Learned {
    fn reset(&mut self, env: &Env, seed: u64) {
        self.rng = Rng::new(seed);
        self.blocked = vec![0; env.num_agents()];
        self.yielder = self.opts.yield_after.map(|after| Yielder::new(after, self.opts.yield_radius, env.num_agents()));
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
            if let Some(step_aside) = self.yielder.as_mut().and_then(|y| y.act(env, i, &legal, &mut self.rng)) {
                *a = step_aside;
                continue;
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
