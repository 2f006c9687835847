//! The acting loop: draw a random world, roll the current policy out with
//! epsilon-greedy exploration, record the episode, hand it to the learner,
//! pick up new weights between episodes.

use std::sync::Arc;

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::transport::{ActorLink, LinkError, RunSpec, Shutdown, Weights};
use cpl_common::{Action, AgentIndex, Env, Rng, WorldSpec};

use crate::policy::network::{NetworkDriver, NetworkError, greedy_legal, random_legal, uniform};
use crate::policy::yielding::Yielder;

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
        let mut driver = NetworkDriver::from_safetensors(&w.safetensors, &self.cfg.spec.model, self.cfg.spec.layout)
            .map_err(|source| ActingError::Network { version: w.version, source })?;
        driver.set_lstm_reset(Some(self.cfg.spec.lstm_reset));
        self.driver = Some(driver);
        self.weights = Some(w);
        Ok(())
    }

    /// One episode with the current weights (see [`Actor::set_weights`]).
    pub fn episode(&mut self) -> Result<Episode, ActingError> {
        let (Some(w), Some(driver)) = (self.weights.clone(), self.driver.as_mut()) else {
            return Err(ActingError::NoWeights);
        };
        let run = &self.cfg.spec;
        let (lo, hi) =
            if w.stage == 1 { (run.stage1_density_min, run.stage1_density_max) } else { (run.density_min, run.density_max) };
        let density = lo + (hi - lo) * self.rng.unit_f64();
        let world = WorldSpec { width: run.size, height: run.size, density, agents: w.agents };
        let instance = world.generate(&mut self.rng)?;
        let mut env = Env::new(&instance, run.max_steps).with_vertex_rule(run.vertex_rule);
        let net_err = |source| ActingError::Network { version: w.version, source };
        driver.reset(&env).map_err(net_err)?;
        let index = if w.stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot };
        let mut recorder = EpisodeRecorder::new(&env, w.version, w.stage);
        self.actions.resize(w.agents, Action::Stay);
        let mut lingered = false;
        // Guided exploration's shortest-path distances, one table per goal.
        let guide = run.explore_guide;
        let distances: Vec<Vec<u32>> =
            if guide > 0.0 { env.goals().iter().map(|&g| env.grid().distances(g)).collect() } else { Vec::new() };
        let mut yielder = (run.yield_after > 0).then(|| Yielder::new(run.yield_after, run.yield_radius, w.agents));
        loop {
            if env.is_done() && w.stage == 1 && env.solved() && !lingered {
                env.linger(run.stage1_linger);
                lingered = true;
            }
            if env.is_done() {
                break;
            }
            let q = driver.q_values(&env, index).map_err(net_err)?;
            for (i, a) in self.actions.iter_mut().enumerate() {
                let legal = env.legal_actions(i);
                if let Some(step_aside) = yielder.as_mut().and_then(|y| y.act(&env, i, &legal, &mut self.rng)) {
                    *a = step_aside;
                    continue;
                }
                *a = if self.rng.unit_f64() < w.epsilon as f64 {
                    // The draw for the guide only when it is on, so runs
                    // without it keep their random streams.
                    if guide > 0.0 && self.rng.unit_f64() < guide {
                        let (grid, at) = (env.grid(), env.positions()[i]);
                        let d = &distances[i];
                        let closer = |a: &Action| grid.apply(at, *a).is_some_and(|c| d[c as usize] < d[at as usize]);
                        uniform(&mut self.rng, Action::ALL.into_iter().filter(closer)).unwrap_or(Action::Stay)
                    } else {
                        random_legal(&mut self.rng, &legal)
                    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::checkpoint::read_checkpoint;

    fn shipped() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/cpl-8.safetensors")
    }

    /// An actor on the shipped model's weights, as if sent for `stage`.
    fn actor(spec: RunSpec, stage: u8, agents: usize) -> Actor {
        let (_, bytes) = read_checkpoint(&shipped()).unwrap();
        let mut a = Actor::new(ActingConfig::from_spec(&spec, 3));
        let w = Weights { version: 1, stage, agents, epsilon: 0.0, safetensors: Arc::new(bytes) };
        a.set_weights(Arc::new(w)).unwrap();
        a
    }

    /// A run of the shipped model's shapes.
    fn spec() -> RunSpec {
        let sidecar = cpl_common::checkpoint::read_sidecar(&shipped()).unwrap();
        RunSpec {
            density_max: 0.0,
            max_steps: 64,
            layout: sidecar.layout(),
            model: sidecar.model,
            stage1_density_min: 0.3,
            ..RunSpec::example("acting-test")
        }
    }

    /// Stage 1 draws its worlds from its own density range, stages 2 and 3
    /// from the run's.
    #[test]
    fn stage_one_worlds_come_from_its_own_density_range() {
        let mut alone = actor(spec(), 1, 1);
        let mut team = actor(spec(), 2, 8);
        // Cells are blocked one by one with the density's probability, so a
        // 20x20 world's share scatters around it (0.34 seen at 0.3).
        for _ in 0..3 {
            let d = alone.episode().unwrap().grid.density();
            assert!((0.2..0.4).contains(&d), "stage 1 at density {d}");
            assert_eq!(team.episode().unwrap().grid.obstacle_count(), 0, "stage 2 takes the run's range");
        }
    }

    /// `lstm_reset` starts the agents' memory afresh while they play: at
    /// the step cap it never fires, at every step it changes what they do.
    #[test]
    fn acting_lstm_reset_changes_only_what_it_reaches() {
        let play = |lstm_reset: u32| {
            let mut a = actor(RunSpec { lstm_reset, density_max: 0.1, ..spec() }, 2, 8);
            (0..6).map(|_| a.episode().unwrap().actions).collect::<Vec<_>>()
        };
        let plain = play(0);
        assert_eq!(play(64), plain, "a reset at the cap never happens");
        let every = play(1);
        assert!(every.iter().zip(&plain).filter(|(a, b)| a != b).count() >= 3, "no memory at all changes episodes");
    }

    /// `yield_after`: arrived agents step aside while the team plays. Past the
    /// step cap it never fires; at every crowded step it changes episodes.
    #[test]
    fn acting_yield_changes_only_what_it_reaches() {
        let play = |yield_after: u32| {
            let mut a = actor(RunSpec { yield_after, yield_radius: 5, size: 8, ..spec() }, 2, 8);
            (0..6).map(|_| a.episode().unwrap().actions).collect::<Vec<_>>()
        };
        let plain = play(0);
        assert_eq!(play(65), plain, "64 steps cannot hold 65 crowded ones");
        let every = play(1);
        assert!(every.iter().zip(&plain).filter(|(a, b)| a != b).count() >= 3, "arrived agents did not step aside");
    }

    /// Guided exploration: an agent that only explores (epsilon 1) and
    /// always takes the guided move walks a shortest path to its goal, on
    /// stage 1's 30 % worlds; with the guide off it walks at random.
    #[test]
    fn a_fully_guided_explorer_walks_a_shortest_path() {
        let play = |explore_guide: f64| {
            let mut a = actor(RunSpec { explore_guide, max_steps: 256, ..spec() }, 1, 1);
            let w = a.weights.clone().unwrap();
            a.set_weights(Arc::new(Weights { epsilon: 1.0, ..(*w).clone() })).unwrap();
            (0..10).map(|_| a.episode().unwrap()).collect::<Vec<_>>()
        };
        for e in play(1.0) {
            let shortest = e.grid.distances(e.goals[0])[e.positions[0] as usize];
            assert!(e.success, "a guided walk arrives");
            assert_eq!(e.len() as u32, shortest, "one step closer at every step");
        }
        let random = play(0.0);
        let longer = random.iter().filter(|e| e.len() as u32 > e.grid.distances(e.goals[0])[e.positions[0] as usize]);
        assert!(longer.count() >= 8, "a random walk is longer than the shortest path");
    }
}
