//! Running the shared agent network for a team, one step at a time: each
//! agent's own observation in, its Q-values out, batched over the agents,
//! with one LSTM state per agent carried through the episode.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use cpl_common::nets::{AgentNet, AgentNetConfig, LstmState};
use cpl_common::{Action, AgentIndex, Env, ObsLayout, Observer, Rng};

/// The network plus everything needed to feed it from an `Env`.
pub struct NetworkDriver {
    net: AgentNet,
    layout: ObsLayout,
    device: Device,
    observer: Option<Observer>,
    state: Option<LstmState>,
    /// Start every agent's state afresh every this many steps (`None`:
    /// carry it through the episode).
    lstm_reset: Option<u32>,
    /// Steps taken since [`NetworkDriver::reset`].
    steps: u32,
    windows: Vec<f32>,
    vectors: Vec<f32>,
    /// Per agent: was its last move stopped (the observation's `stopped`
    /// entry, where the layout has it).
    stopped: Vec<bool>,
    q: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
    #[error("observation: {0}")]
    Obs(#[from] cpl_common::obs::ObsError),
}

impl NetworkDriver {
    /// A driver for weights in safetensors form, named `agent.*`.
    pub fn from_safetensors(bytes: &[u8], cfg: &AgentNetConfig, layout: ObsLayout) -> Result<Self, NetworkError> {
        let device = Device::Cpu;
        let tensors = candle_core::safetensors::load_buffer(bytes, &device)?;
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &device);
        let net = AgentNet::new(vb.pp("agent"), cfg, layout)?;
        Ok(NetworkDriver {
            net,
            layout,
            device,
            observer: None,
            state: None,
            lstm_reset: None,
            steps: 0,
            windows: Vec::new(),
            vectors: Vec::new(),
            stopped: Vec::new(),
            q: Vec::new(),
        })
    }

    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    /// From the next step on, every agent's LSTM state starts afresh every
    /// `every` steps of an episode (`None` or 0: never, the paper's
    /// execution).
    pub fn set_lstm_reset(&mut self, every: Option<u32>) {
        self.lstm_reset = every.filter(|&n| n > 0);
    }

    /// Starts an episode on `env`: a fresh LSTM state per agent.
    pub fn reset(&mut self, env: &Env) -> Result<(), NetworkError> {
        match &mut self.observer {
            Some(o) => o.reset(env.grid()),
            None => self.observer = Some(Observer::new(env.grid(), self.layout)?),
        }
        self.state = Some(self.net.initial_state(env.num_agents(), &self.device)?);
        self.steps = 0;
        Ok(())
    }

    /// Q-values of every agent for the current state, `Action::COUNT` per
    /// agent, advancing the LSTM states (after zeroing them, when a reset
    /// is due).
    pub fn q_values(&mut self, env: &Env, index: AgentIndex) -> Result<&[f32], NetworkError> {
        let k = env.num_agents();
        if let Some(n) = self.lstm_reset
            && self.steps > 0
            && self.steps.is_multiple_of(n)
        {
            self.state = Some(self.net.initial_state(k, &self.device)?);
        }
        self.steps += 1;
        self.stopped.clear();
        self.stopped.extend(env.outcomes().iter().map(|o| o.stopped()));
        // Out of `self` for the step (which borrows it whole), then back.
        let stopped = std::mem::take(&mut self.stopped);
        let state = self.state.clone().expect("reset before q_values");
        let stepped = self.step_at(env.positions(), env.goals(), env.arrived(), &stopped, index, &state);
        self.stopped = stopped;
        self.state = Some(stepped?);
        Ok(&self.q)
    }

    /// A fresh LSTM state for `agents` agents.
    pub fn initial_state(&self, agents: usize) -> Result<LstmState, NetworkError> {
        Ok(self.net.initial_state(agents, &self.device)?)
    }

    /// Q-values of every agent at any configuration (`positions`, with
    /// `arrived` and `stopped` as the environment would have them), from
    /// the LSTM states `state`: into [`NetworkDriver::last_q`], and the
    /// states after this step returned. The episode's own state is not
    /// touched: a search keeps one per configuration it expands.
    pub fn step_at(
        &mut self,
        positions: &[cpl_common::Cell],
        goals: &[cpl_common::Cell],
        arrived: &[bool],
        stopped: &[bool],
        index: AgentIndex,
        state: &LstmState,
    ) -> Result<LstmState, NetworkError> {
        let k = positions.len();
        let lay = self.layout;
        self.windows.resize(k * lay.window_len(), 0.0);
        self.vectors.resize(k * lay.vector_len(), 0.0);
        let observer = self.observer.as_mut().expect("reset before a step");
        observer.encode(positions, goals, arrived, index, &mut self.windows, &mut self.vectors)?;
        if lay.stopped_vector {
            observer.encode_stopped(stopped, &mut self.vectors)?;
        }
        let w = Tensor::from_slice(&self.windows, (k, lay.channels(), lay.fov, lay.fov), &self.device)?;
        let v = Tensor::from_slice(&self.vectors, (k, lay.vector_len()), &self.device)?;
        let (q, next) = self.net.step(&w, &v, state)?;
        self.q = q.flatten_all()?.to_vec1::<f32>()?;
        Ok(next)
    }

    /// The Q-values of the last step, `Action::COUNT` per agent.
    pub fn last_q(&self) -> &[f32] {
        &self.q
    }
}

/// The legal action with the highest Q-value (the first on ties).
pub fn greedy_legal(q: &[f32], legal: &[bool; Action::COUNT]) -> Action {
    let mut best = Action::Stay;
    let mut best_q = f32::NEG_INFINITY;
    for (a, (&qa, &ok)) in Action::ALL.into_iter().zip(q.iter().zip(legal)) {
        if ok && qa > best_q {
            best_q = qa;
            best = a;
        }
    }
    best
}

/// A legal action, each as likely (staying is always legal): the explorer's
/// and the unsticker's pick. One draw of `rng`.
pub fn random_legal(rng: &mut Rng, legal: &[bool; Action::COUNT]) -> Action {
    uniform(rng, Action::ALL.into_iter().filter(|a| legal[a.index()])).unwrap_or(Action::Stay)
}

/// One of `moves`, each as likely; none, and no draw of `rng`, if there are
/// none.
pub fn uniform(rng: &mut Rng, moves: impl Iterator<Item = Action> + Clone) -> Option<Action> {
    let n = moves.clone().count() as u32;
    if n == 0 {
        return None;
    }
    let pick = rng.below(n) as usize;
    moves.into_iter().nth(pick)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn greedy_skips_illegal_actions() {
        let q = [0.0, 5.0, 1.0, -1.0, 2.0];
        assert_eq!(greedy_legal(&q, &[true; 5]), Action::Up);
        assert_eq!(greedy_legal(&q, &[true, false, true, true, true]), Action::Right);
        assert_eq!(greedy_legal(&q, &[true, false, false, false, false]), Action::Stay);
    }
}
