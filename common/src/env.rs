//! The MAPF environment of the CPL paper: simultaneous moves, collision rules,
//! Table I rewards, the team reward, and episode metrics.
//!
//! # Movement rules
//!
//! All agents move at once. Each step resolves the joint action in this order;
//! the rules are judged on the *intended* moves first, then the stops cascade:
//!
//! 1. **Illegal move.** A move off the map or into an obstacle is not made:
//!    the agent stays and one obstacle collision (CO) is counted. (Policies
//!    that respect [`Env::legal_actions`] never do this.)
//! 2. **Vertex conflict.** Two or more agents trying to enter the same cell all
//!    stay. (With [`VertexRule::LowestIndex`], an option, the lowest-indexed
//!    of them goes on to rules 3-4 and only the others stay.)
//! 3. **Edge conflict.** Two agents trying to swap cells both stay.
//! 4. **Blocked.** An agent trying to enter a cell whose occupant stays (by
//!    choice, or because a rule stopped it) stays too; this repeats along
//!    chains until nothing changes.
//!
//! Following an agent that leaves its cell in the same step is allowed, and so
//! is a rotation of three or more agents. Each agent stopped by rules 2-4
//! counts one agent collision (CA) in that step. Under the default rule 2 the
//! result does not depend on agent order; under either rule the executed
//! trajectory never has a vertex or an edge conflict.
//!
//! # Rewards (Table I)
//!
//! Per agent and step: first arrival on its own goal +20; stopped by rules 2-4
//! -2; any other executed move -0.3; staying (by choice, or after an illegal
//! move) off the goal -0.5, on the goal 0. The team reward of a step is the sum
//! of the agents' rewards without the +20 terms, plus `20 * k` on the step at
//! whose end all `k` agents stand on their goals. Both are produced on every
//! step, so one episode record serves every curriculum stage.
//!
//! # Episodes
//!
//! An episode ends with success when all agents stand on their goals at the
//! same time, or at the step cap. An instance whose agents all start on their
//! goals is solved at reset, with makespan 0.

use crate::grid::{Action, Cell, Grid};
use crate::metrics::EpisodeMetrics;
use crate::world::Instance;

/// Table I of the paper, and the team bonus.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rewards {
    /// Moving onto the own goal for the first time in the episode.
    pub first_arrival: f32,
    /// Being stopped by another agent (rules 2-4).
    pub agent_collision: f32,
    /// Any other executed move.
    pub moving: f32,
    /// Staying while not on the own goal.
    pub stay_off_goal: f32,
    /// Staying on the own goal.
    pub stay_on_goal: f32,
    /// Team bonus per agent when all agents stand on their goals.
    pub team_success_per_agent: f32,
}

impl Default for Rewards {
    fn default() -> Self {
        Rewards {
            first_arrival: 20.0,
            agent_collision: -2.0,
            moving: -0.3,
            stay_off_goal: -0.5,
            stay_on_goal: 0.0,
            team_success_per_agent: 20.0,
        }
    }
}

/// How rule 2 settles two or more agents asking for one cell. The paper does
/// not say; PRIMAL's environment, whose rewards it takes, applies the agents'
/// moves one after another, so the first to ask takes the cell.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VertexRule {
    /// All of them stay.
    #[default]
    StopAll,
    /// The one with the lowest agent index goes on to rules 3-4 (it still
    /// stays if the cell's occupant does, or if it asked to swap); the
    /// others stay and each counts a collision. Mirror-image agents that a
    /// deterministic policy sends at one free cell then part.
    LowestIndex,
}

impl VertexRule {
    /// The name in configs, command lines and result files.
    pub fn name(self) -> &'static str {
        match self {
            VertexRule::StopAll => "stop-all",
            VertexRule::LowestIndex => "lowest-index",
        }
    }
}

impl std::fmt::Display for VertexRule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for VertexRule {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "stop-all" => Ok(VertexRule::StopAll),
            "lowest-index" => Ok(VertexRule::LowestIndex),
            _ => Err(format!("unknown vertex rule '{s}': expected stop-all or lowest-index")),
        }
    }
}

/// Default step cap of the paper's evaluation.
pub const DEFAULT_MAX_STEPS: u32 = 256;

/// What happened to one agent in the last step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Outcome {
    /// Stayed as asked.
    #[default]
    Stayed,
    /// Moved as asked.
    Moved,
    /// Asked to move off the map or into an obstacle; stayed (rule 1).
    Illegal,
    /// Asked to move; stopped by another agent (rules 2-4).
    Blocked,
}

impl Outcome {
    /// Asked to move and did not: what the observation's `stopped` entry
    /// says (cpl_common::obs). A replay tells it from the action and the
    /// positions alone.
    pub fn stopped(self) -> bool {
        matches!(self, Outcome::Illegal | Outcome::Blocked)
    }
}

/// The team's view of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub team_reward: f32,
    /// The episode is over (success or cap).
    pub done: bool,
    /// All agents stand on their goals.
    pub success: bool,
}

const NONE: u32 = u32::MAX;
const CONFLICT: u32 = u32::MAX - 1;

/// One MAPF episode in progress. Buffers are sized at [`Env::new`] and reused by
/// [`Env::reset`] and [`Env::step`], which allocate nothing once the grid size
/// and agent count are stable.
#[derive(Clone, Debug)]
pub struct Env {
    grid: Grid,
    goals: Vec<Cell>,
    pos: Vec<Cell>,
    max_steps: u32,
    rewards_cfg: Rewards,
    vertex_rule: VertexRule,
    t: u32,
    done: bool,
    /// All agents have stood on their goals at once at some step.
    solved: bool,
    /// Whether that ends the episode (false while lingering).
    ends_on_success: bool,
    on_goal: usize,
    ca: u32,
    co: u32,
    tm: u32,
    /// Whether each agent has stood on its goal yet this episode.
    arrived: Vec<bool>,
    rewards: Vec<f32>,
    outcomes: Vec<Outcome>,
    // Scratch for collision resolution.
    occupant: Vec<u32>,
    claim: Vec<u32>,
    target: Vec<Cell>,
    worklist: Vec<u32>,
}

impl Env {
    pub fn new(instance: &Instance, max_steps: u32) -> Env {
        let mut env = Env {
            grid: Grid::open(1, 1),
            goals: Vec::new(),
            pos: Vec::new(),
            max_steps,
            rewards_cfg: Rewards::default(),
            vertex_rule: VertexRule::default(),
            t: 0,
            done: false,
            solved: false,
            ends_on_success: true,
            on_goal: 0,
            ca: 0,
            co: 0,
            tm: 0,
            arrived: Vec::new(),
            rewards: Vec::new(),
            outcomes: Vec::new(),
            occupant: Vec::new(),
            claim: Vec::new(),
            target: Vec::new(),
            worklist: Vec::new(),
        };
        env.reset(instance);
        env
    }

    /// Replaces the reward table (the default is Table I).
    pub fn with_rewards(mut self, rewards: Rewards) -> Env {
        self.rewards_cfg = rewards;
        self
    }

    /// Replaces rule 2 (the default is [`VertexRule::StopAll`]); it holds
    /// across resets.
    pub fn with_vertex_rule(mut self, rule: VertexRule) -> Env {
        self.vertex_rule = rule;
        self
    }

    pub fn vertex_rule(&self) -> VertexRule {
        self.vertex_rule
    }

    /// Starts a new episode on `instance`, reusing buffers.
    ///
    /// The instance must be valid (free, distinct starts and goals inside the
    /// grid): [`crate::movingai`] and [`crate::world`] only build valid ones.
    pub fn reset(&mut self, instance: &Instance) {
        let k = instance.num_agents();
        let n = instance.grid.num_cells();
        debug_assert_eq!(instance.goals.len(), k);
        self.grid.clone_from(&instance.grid);
        self.goals.clone_from(&instance.goals);
        self.pos.clone_from(&instance.starts);
        self.t = 0;
        self.ca = 0;
        self.co = 0;
        self.tm = 0;
        self.arrived.clear();
        self.arrived.extend(self.pos.iter().zip(&self.goals).map(|(p, g)| p == g));
        self.on_goal = self.arrived.iter().filter(|&&a| a).count();
        self.done = self.on_goal == k;
        self.solved = self.done;
        self.ends_on_success = true;
        self.rewards.clear();
        self.rewards.resize(k, 0.0);
        self.outcomes.clear();
        self.outcomes.resize(k, Outcome::Stayed);
        self.occupant.clear();
        self.occupant.resize(n, NONE);
        for (i, &p) in self.pos.iter().enumerate() {
            self.occupant[p as usize] = i as u32;
        }
        self.claim.clear();
        self.claim.resize(n, NONE);
        self.target.clear();
        self.target.resize(k, 0);
        self.worklist.clear();
        self.worklist.reserve(k);
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn positions(&self) -> &[Cell] {
        &self.pos
    }

    pub fn goals(&self) -> &[Cell] {
        &self.goals
    }

    /// Per agent: has it stood on its goal at any step of this episode
    /// (from the start position on)? It decides whether reaching the goal
    /// still pays the first-arrival reward, so the observation carries it.
    pub fn arrived(&self) -> &[bool] {
        &self.arrived
    }

    pub fn num_agents(&self) -> usize {
        self.pos.len()
    }

    /// Steps taken so far.
    pub fn t(&self) -> u32 {
        self.t
    }

    pub fn max_steps(&self) -> u32 {
        self.max_steps
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    pub fn all_on_goal(&self) -> bool {
        self.on_goal == self.pos.len()
    }

    /// All agents have stood on their goals at the same time at some step
    /// of this episode (for an episode that did not linger: at its end).
    pub fn solved(&self) -> bool {
        self.solved
    }

    /// The episode was solved and runs on ([`Env::linger`]).
    pub fn lingering(&self) -> bool {
        !self.ends_on_success
    }

    /// Training only: runs a solved episode on for `steps` more steps, so a
    /// learner sees what agents do once they have arrived. The episode is
    /// no longer done, ends only at the new cap `t + steps`, and pays no
    /// further team bonus (the team task is complete); individual rewards
    /// follow Table I as always (no second +20). Does nothing unless the
    /// episode is done with success. [`Env::metrics`] then describes the
    /// lingering steps too, so evaluation never lingers.
    pub fn linger(&mut self, steps: u32) {
        if self.done && self.solved && self.all_on_goal() && steps > 0 {
            self.done = false;
            self.ends_on_success = false;
            self.max_steps = self.t + steps;
        }
    }

    /// The individual rewards of the last step.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// What happened to each agent in the last step.
    pub fn outcomes(&self) -> &[Outcome] {
        &self.outcomes
    }

    /// Legal actions of `agent` in action order: moves that stay on the map
    /// and off obstacles. `Stay` is always legal.
    pub fn legal_actions(&self, agent: usize) -> [bool; Action::COUNT] {
        let c = self.pos[agent];
        Action::ALL.map(|a| self.grid.apply(c, a).is_some())
    }

    /// Legal-action masks of all agents, `Action::COUNT` per agent, into `out`.
    pub fn legal_actions_into(&self, out: &mut [bool]) {
        assert_eq!(out.len(), self.pos.len() * Action::COUNT, "mask buffer size");
        for (i, chunk) in out.chunks_exact_mut(Action::COUNT).enumerate() {
            chunk.copy_from_slice(&self.legal_actions(i));
        }
    }

    /// The metrics so far; final once [`Env::is_done`].
    pub fn metrics(&self) -> EpisodeMetrics {
        let success = self.all_on_goal();
        EpisodeMetrics {
            agents: self.pos.len() as u32,
            ca: self.ca,
            co: self.co,
            success,
            makespan: if success { self.t } else { self.t.max(self.max_steps) },
            tm: self.tm,
        }
    }

    /// Executes one joint action (`actions[i]` for agent `i`).
    ///
    /// Panics if `actions` does not have one entry per agent. After the
    /// episode is done a step changes nothing and rewards nothing.
    pub fn step(&mut self, actions: &[Action]) -> Step {
        let k = self.pos.len();
        assert_eq!(actions.len(), k, "one action per agent");
        if self.done {
            self.rewards.fill(0.0);
            self.outcomes.fill(Outcome::Stayed);
            return Step { team_reward: 0.0, done: true, success: self.all_on_goal() };
        }
        self.resolve(actions);

        // Execute: vacate every old cell first, so followers and rotations work.
        for i in 0..k {
            if self.outcomes[i] == Outcome::Moved {
                self.occupant[self.pos[i] as usize] = NONE;
            }
        }
        let r = self.rewards_cfg;
        let mut team = 0.0f32;
        for i in 0..k {
            let was_on_goal = self.pos[i] == self.goals[i];
            let reward = match self.outcomes[i] {
                Outcome::Moved => {
                    let c = self.target[i];
                    self.pos[i] = c;
                    self.occupant[c as usize] = i as u32;
                    self.tm += 1;
                    let now_on_goal = c == self.goals[i];
                    self.on_goal = self.on_goal + now_on_goal as usize - was_on_goal as usize;
                    if now_on_goal && !self.arrived[i] {
                        self.arrived[i] = true;
                        self.rewards[i] = r.first_arrival;
                        // The team reward leaves out the arrival bonus.
                        continue;
                    }
                    r.moving
                }
                Outcome::Blocked => r.agent_collision,
                Outcome::Stayed | Outcome::Illegal if was_on_goal => r.stay_on_goal,
                Outcome::Stayed | Outcome::Illegal => r.stay_off_goal,
            };
            self.rewards[i] = reward;
            team += reward;
        }
        self.t += 1;
        let success = self.all_on_goal();
        if success && self.ends_on_success {
            team += r.team_success_per_agent * k as f32;
        }
        self.solved |= success;
        self.done = (success && self.ends_on_success) || self.t >= self.max_steps;
        Step { team_reward: team, done: self.done, success }
    }

    /// Applies rules 1-4, leaving each agent's outcome in `outcomes` and the
    /// cell it asked for in `target`.
    fn resolve(&mut self, actions: &[Action]) {
        let k = self.pos.len();
        self.worklist.clear();
        // Rule 1, and the intended targets.
        for (i, &action) in actions.iter().enumerate() {
            let here = self.pos[i];
            match self.grid.apply(here, action) {
                None => {
                    self.co += 1;
                    self.target[i] = here;
                    self.outcomes[i] = Outcome::Illegal;
                    self.worklist.push(i as u32);
                }
                Some(c) if c == here => {
                    self.target[i] = here;
                    self.outcomes[i] = Outcome::Stayed;
                    self.worklist.push(i as u32);
                }
                Some(c) => {
                    self.target[i] = c;
                    self.outcomes[i] = Outcome::Moved;
                }
            }
        }
        // Rule 2: claims on target cells; a second claimant stops both (or,
        // lowest index first, only itself: agents are visited in index order).
        let first_wins = self.vertex_rule == VertexRule::LowestIndex;
        for i in 0..k {
            if self.outcomes[i] != Outcome::Moved && self.outcomes[i] != Outcome::Blocked {
                continue;
            }
            let c = self.target[i] as usize;
            match self.claim[c] {
                NONE => self.claim[c] = i as u32,
                CONFLICT => self.block(i),
                _ if first_wins => self.block(i),
                j => {
                    self.block(j as usize);
                    self.block(i);
                    self.claim[c] = CONFLICT;
                }
            }
        }
        // Rule 3, judged on intended moves: both sides of a swap stop.
        for i in 0..k {
            if !matches!(self.outcomes[i], Outcome::Moved | Outcome::Blocked) {
                continue;
            }
            let j = self.occupant[self.target[i] as usize];
            if j != NONE {
                let j = j as usize;
                let j_moves = matches!(self.outcomes[j], Outcome::Moved | Outcome::Blocked);
                if j_moves && self.target[j] == self.pos[i] {
                    self.block(i);
                }
            }
        }
        // Rule 4: whoever asked for the cell of an agent that stays, stays.
        while let Some(j) = self.worklist.pop() {
            let c = self.pos[j as usize] as usize;
            let i = self.claim[c];
            if i != NONE && i != CONFLICT && i != j && self.outcomes[i as usize] == Outcome::Moved {
                self.block(i as usize);
            }
        }
        for i in 0..k {
            if matches!(self.outcomes[i], Outcome::Moved | Outcome::Blocked) {
                self.claim[self.target[i] as usize] = NONE;
            }
        }
    }

    /// Stops a mover (once), counting one agent collision.
    fn block(&mut self, i: usize) {
        if self.outcomes[i] == Outcome::Moved {
            self.outcomes[i] = Outcome::Blocked;
            self.ca += 1;
            self.worklist.push(i as u32);
        }
    }
}
