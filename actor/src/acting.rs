//! The acting loop: draw a random world, roll the current policy out with
//! epsilon-greedy exploration, record the episode, hand it to the learner,
//! pick up new weights between episodes.

use std::sync::Arc;

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::transport::{ActorLink, LinkError, RunSpec, Shutdown, Weights};
use cpl_common::{Action, AgentIndex, Env, Rng, WorldSpec};

use crate::policy::network::{NetworkDriver, NetworkError, greedy_legal};

/// What an actor needs to know besides the weights it is sent: the run's
/// spec (world sizes and densities, step cap, observation layout, net,
/// stage 1's linger, which keeps an arrived agent playing so the network
/// learns what the arrived flag means), and this actor's own seed.
#[derive(Clone, Debug)]
pub struct ActingConfig {
    pub spec: RunSpec,
    /// Seed of this actor's worlds and exploration.
    pub seed: u64,
}

impl ActingConfig {
    /// What the learner's run spec says, with this actor's own seed.
    pub fn from_spec(spec: &RunSpec, seed: u64) -> ActingConfig {
        ActingConfig { spec: spec.clone(), seed }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ActingError {
    #[error(transparent)]
    Link(#[from] LinkError),
    #[error("weights version {version}: {source}")]
    Network { version: u64, source: NetworkError },
    #[error(transparent)]
    World(#[from] cpl_common::world::WorldError),
    #[error("no weights yet: an episode needs the learner's first broadcast")]
    NoWeights,
}

/// Counters an actor reports when it stops.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ActorStats {
    pub episodes: u64,
    pub steps: u64,
    pub successes: u64,
}

/// One actor: rolls episodes until the learner says stop (or goes away).
pub struct Actor {
    cfg: ActingConfig,
    rng: Rng,
    weights: Option<Arc<Weights>>,
    driver: Option<NetworkDriver>,
    actions: Vec<Action>,
}

impl Actor {
    pub fn new(cfg: ActingConfig) -> Actor {
        let rng = Rng::new(cfg.seed);
        Actor { cfg, rng, weights: None, driver: None, actions: Vec::new() }
    }

    /// Plays and sends episodes until `shutdown`. The sink keeps what the
    /// learner has not answered, so stopping loses nothing it accepted.
    pub fn run(&mut self, link: &mut dyn ActorLink, shutdown: &Shutdown) -> Result<ActorStats, ActingError> {
        let mut stats = ActorStats::default();
        while !shutdown.is_triggered() {
            match self.refresh(link) {
                Ok(()) => {}
                // A link that ends because this actor is stopping is the
                // end, not a failure.
                Err(ActingError::Link(_)) if shutdown.is_triggered() => break,
                Err(ActingError::Link(LinkError::Shutdown)) => break,
                Err(e) => return Err(e),
            }
            let episode = self.episode()?;
            stats.episodes += 1;
            stats.steps += episode.len() as u64;
            stats.successes += episode.success as u64;
            link.playing(episode.weights_version);
            match link.send(episode) {
                Ok(()) => {}
                Err(LinkError::Shutdown) => break,
                Err(_) if shutdown.is_triggered() => break,
                Err(e) => return Err(e.into()),
            }
        }
        Ok(stats)
    }

    /// Swaps in newer weights, if any (waiting for the first ones).
    fn refresh(&mut self, source: &mut dyn ActorLink) -> Result<(), ActingError> {
        let have = self.weights.as_ref().map(|w| w.version);
        if let Some(w) = source.latest(have)? {
            self.set_weights(w)?;
        }
        Ok(())
    }

    /// Acts with `w` from the next episode on (what [`Actor::run`] does
    /// with each new broadcast; a caller that drives [`Actor::episode`]
    /// itself hands weights over here).
    pub fn set_weights(&mut self, w: Arc<Weights>) -> Result<(), ActingError> {
        let driver = NetworkDriver::from_safetensors(&w.safetensors, &self.cfg.spec.model, self.cfg.spec.layout)
            .map_err(|source| ActingError::Network { version: w.version, source })?;
        self.driver = Some(driver);
        self.weights = Some(w);
        Ok(())
    }

    /// One episode with the current weights (see [`Actor::set_weights`]).
    pub fn episode(&mut self) -> Result<Episode, ActingError> {
        let (Some(w), Some(driver)) = (self.weights.clone(), self.driver.as_mut()) else {
            return Err(ActingError::NoWeights);
        };
        let density = self.cfg.spec.density_min + (self.cfg.spec.density_max - self.cfg.spec.density_min) * self.rng.unit_f64();
        let spec = WorldSpec { width: self.cfg.spec.size, height: self.cfg.spec.size, density, agents: w.agents };
        let instance = spec.generate(&mut self.rng)?;
        let mut env = Env::new(&instance, self.cfg.spec.max_steps);
        let net_err = |source| ActingError::Network { version: w.version, source };
        driver.reset(&env).map_err(net_err)?;
        let index = if w.stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot };
        let mut recorder = EpisodeRecorder::new(&env, w.version, w.stage);
        self.actions.resize(w.agents, Action::Stay);
        let mut lingered = false;
        loop {
            if env.is_done() && w.stage == 1 && env.solved() && !lingered {
                env.linger(self.cfg.spec.stage1_linger);
                lingered = true;
            }
            if env.is_done() {
                break;
            }
            let q = driver.q_values(&env, index).map_err(net_err)?;
            for (i, a) in self.actions.iter_mut().enumerate() {
                let legal = env.legal_actions(i);
                *a = if self.rng.unit_f64() < w.epsilon as f64 {
                    let n = legal.iter().filter(|&&l| l).count() as u32;
                    let pick = self.rng.below(n) as usize;
                    Action::ALL.into_iter().filter(|a| legal[a.index()]).nth(pick).unwrap_or(Action::Stay)
                } else {
                    greedy_legal(&q[i * Action::COUNT..(i + 1) * Action::COUNT], &legal)
                };
            }
            let step = env.step(&self.actions);
            recorder.record(&self.actions, &env, step.team_reward);
        }
        Ok(recorder.finish(&env))
    }
}
