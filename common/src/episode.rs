//! The compact episode record: the only thing that carries training data
//! from an actor to the learner (DESIGN invariant 2).
//!
//! An [`Episode`] keeps the world, the goals, every agent's position at every
//! timestep, the actions chosen and both rewards of every step, and nothing
//! rendered: the learner re-renders observations with the same
//! [`crate::obs::Observer`] the actor used (invariant 1). Both the individual
//! and the team reward are stored, so every curriculum stage can train on
//! the same records (invariant 4).
//!
//! # Indexing
//!
//! With `k` agents and `T` steps, `positions[t * k + i]` is agent `i` at
//! timestep `t` for `t` in `0..=T` (`t = 0` are the starts); `actions`,
//! `rewards` are `T * k` with `actions[t * k + i]` the action agent `i`
//! chose at step `t`, the transition from timestep `t` to `t + 1`;
//! `team_rewards[t]` is that step's team reward. "Step `t`" in an
//! [`EpisodeError`] means this: a position error names the timestep, an
//! action or reward error the transition.
//!
//! Episodes arrive from other processes: [`Episode::validate`] is the
//! boundary check, and the learner's replay runs it on every push.

use crate::env::{Env, VertexRule};
use crate::grid::{Action, Cell, Grid, UNREACHABLE};
use crate::world::{Instance, MAX_SIDE};

/// One finished (or cut) episode, as the actor played it.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Version of the weights whose policy chose the actions.
    pub weights_version: u64,
    /// Curriculum stage (1..=3) the actor was in. The stored data does not
    /// depend on it: it is provenance, for statistics and filtering.
    pub stage: u8,
    pub grid: Grid,
    /// One goal per agent (`k`).
    pub goals: Vec<Cell>,
    /// `(T + 1) * k`: timestep-major, timestep 0 is the starts.
    pub positions: Vec<Cell>,
    /// `T * k`, as chosen by the policy, before collision resolution.
    pub actions: Vec<Action>,
    /// `T * k` individual rewards (Table I).
    pub rewards: Vec<f32>,
    /// `T` team rewards.
    pub team_rewards: Vec<f32>,
    /// Every agent stood on its goal at once: the episode ended there, a
    /// true terminal, unless it lingered on (stage 1, see [`Env::linger`]);
    /// its last step is terminal only if they all still do. `false`: it was
    /// cut (at the step cap, or by the actor stopping), and the last
    /// transition must bootstrap.
    pub success: bool,
    /// The episode ran on after it was solved ([`Env::linger`], stage 1
    /// only): solved at the first timestep with every agent on its goal,
    /// the steps after that show what the agents did once arrived.
    pub lingered: bool,
}

/// Where an [`Episode`] is inconsistent. Each message names the field, and
/// the step and agent where there is one.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EpisodeError {
    #[error("stage is {0}: expected 1, 2 or 3")]
    Stage(u8),
    #[error("grid is {width}x{height}: each side must be 1..={MAX_SIDE}")]
    GridSize { width: u32, height: u32 },
    #[error("goals is empty: an episode has at least one agent")]
    NoAgents,
    #[error(
        "{field} holds {got} entries, expected {expected} = {shape} \
         (T = {steps} steps from team_rewards, k = {agents} agents from goals)"
    )]
    Length { field: &'static str, got: usize, expected: usize, shape: &'static str, steps: usize, agents: usize },
    #[error("goals[{agent}] is cell {cell}, outside the {width}x{height} grid")]
    GoalOutside { agent: usize, cell: Cell, width: u32, height: u32 },
    #[error("goals[{agent}] is cell ({x},{y}), an obstacle")]
    GoalBlocked { agent: usize, x: u32, y: u32 },
    #[error("goals[{agent}] and goals[{other}] are both cell ({x},{y}): goals must be distinct")]
    GoalShared { agent: usize, other: usize, x: u32, y: u32 },
    #[error("positions at timestep {step}, agent {agent}: cell {cell} is outside the {width}x{height} grid")]
    PositionOutside { step: usize, agent: usize, cell: Cell, width: u32, height: u32 },
    #[error("positions at timestep {step}, agent {agent}: cell ({x},{y}) is an obstacle")]
    PositionBlocked { step: usize, agent: usize, x: u32, y: u32 },
    #[error("positions at timestep {step}: agents {agent} and {other} are both on cell ({x},{y})")]
    PositionShared { step: usize, agent: usize, other: usize, x: u32, y: u32 },
    #[error(
        "positions, agent {agent}: from ({}, {}) at timestep {step} to ({}, {}) at timestep {}: \
         not a stay or a move to a 4-neighbour", from.0, from.1, to.0, to.1, step + 1
    )]
    Jump { step: usize, agent: usize, from: (u32, u32), to: (u32, u32) },
    #[error(
        "actions at step {step}, agent {agent}: chose {action:?} but moved from ({}, {}) to ({}, {})",
        from.0, from.1, to.0, to.1
    )]
    NotChosen { step: usize, agent: usize, action: Action, from: (u32, u32), to: (u32, u32) },
    #[error("positions at step {step}: agents {agent} and {other} swap cells, which the rules forbid")]
    Swap { step: usize, agent: usize, other: usize },
    #[error("rewards at step {step}, agent {agent} is {value}: expected a finite number")]
    Reward { step: usize, agent: usize, value: f32 },
    #[error("team_rewards at step {step} is {value}: expected a finite number")]
    TeamReward { step: usize, value: f32 },
    #[error(
        "success is {success}, but at the last timestep (T = {steps}) {on_goal} of {agents} agents \
         stand on their goals"
    )]
    Success { success: bool, steps: usize, on_goal: usize, agents: usize },
    #[error(
        "positions at timestep {step}: every agent stands on its goal, so the episode ends there, \
         but it goes on to T = {steps}"
    )]
    EarlyEnd { step: usize, steps: usize },
    #[error(
        "the episode lingered after it was solved, which only a solved stage-1 episode does, but its stage is \
         {stage} and {solved}"
    )]
    Linger { stage: u8, solved: &'static str },
    #[error("the episode has no steps: an episode solved at reset holds nothing to learn from")]
    Empty,
    #[error(
        "{field} at step {step}{}: the episode says {claimed}, the rules give {derived} \
         (replayed from its starts with its actions under the {rule} vertex rule)",
        agent.map_or(String::new(), |a| format!(", agent {a}"))
    )]
    Rules { field: &'static str, step: usize, agent: Option<usize>, claimed: String, derived: String, rule: VertexRule },
}

const NONE: u32 = u32::MAX;

impl Episode {
    /// `k`.
    pub fn num_agents(&self) -> usize {
        self.goals.len()
    }

    /// `T`, the number of steps (transitions).
    pub fn len(&self) -> usize {
        self.team_rewards.len()
    }

    /// No step was taken (an instance solved at reset).
    pub fn is_empty(&self) -> bool {
        self.team_rewards.is_empty()
    }

    /// Positions at timestep `t` (`0..=T`).
    pub fn positions_at(&self, t: usize) -> &[Cell] {
        let k = self.num_agents();
        &self.positions[t * k..(t + 1) * k]
    }

    /// Actions chosen at step `t` (`0..T`).
    pub fn actions_at(&self, t: usize) -> &[Action] {
        let k = self.num_agents();
        &self.actions[t * k..(t + 1) * k]
    }

    /// Individual rewards of step `t` (`0..T`).
    pub fn rewards_at(&self, t: usize) -> &[f32] {
        let k = self.num_agents();
        &self.rewards[t * k..(t + 1) * k]
    }

    /// Per agent, at timestep `t` (`0..=T`): was its last move stopped
    /// ([`crate::Outcome::stopped`]: it asked to move at step `t - 1` and is
    /// where it was)? No agent is at `t = 0`. Fills `out`, one entry per agent.
    pub fn stopped_at(&self, t: usize, out: &mut Vec<bool>) {
        out.clear();
        if t == 0 {
            out.resize(self.num_agents(), false);
            return;
        }
        let (before, now) = (self.positions_at(t - 1), self.positions_at(t));
        let asked = self.actions_at(t - 1).iter().map(|&a| a != Action::Stay);
        out.extend(asked.zip(before.iter().zip(now)).map(|(asked, (p, q))| asked && p == q));
    }

    /// CA of the episode: the moves another agent stopped, one per agent
    /// and step (a legal move whose agent did not change cell).
    pub fn blocked_moves(&self) -> usize {
        (0..self.len())
            .map(|t| {
                let (now, next) = (self.positions_at(t), self.positions_at(t + 1));
                let moves = self.actions_at(t).iter().zip(now.iter().zip(next));
                moves.filter(|(a, (p, q))| p == q && self.grid.apply(**p, **a).is_some_and(|to| to != **p)).count()
            })
            .sum()
    }

    /// Hindsight relabelling (Andrychowicz et al. 2017) of a one-agent
    /// episode that did not succeed: the same start and the same actions,
    /// with the goal moved to the cell the agent reached that lies farthest
    /// from its start by shortest path (the first such), cut at the step
    /// that first reaches it, and the rewards [`Env`] gives for that goal.
    /// The result is an episode the agent solved, valid as any recorded
    /// one. `None` for a solved episode, one of several agents (moving one
    /// agent's goal changes what the others see and earn), or one whose
    /// agent never left its start.
    pub fn hindsight(&self) -> Option<Episode> {
        if self.num_agents() != 1 || self.success || self.is_empty() {
            return None;
        }
        let start = self.positions[0];
        let from_start = self.grid.distances(start);
        let mut goal_at = 0;
        for t in 1..=self.len() {
            let d = from_start[self.positions[t] as usize];
            if d != UNREACHABLE && d > from_start[self.positions[goal_at] as usize] {
                goal_at = t;
            }
        }
        if goal_at == 0 {
            return None;
        }
        let goal = self.positions[goal_at];
        let instance = Instance { grid: self.grid.clone(), starts: vec![start], goals: vec![goal] };
        let mut env = Env::new(&instance, goal_at as u32);
        let mut recorder = EpisodeRecorder::new(&env, self.weights_version, self.stage);
        for t in 0..goal_at {
            let step = env.step(self.actions_at(t));
            recorder.record(self.actions_at(t), &env, step.team_reward);
            // One agent, the same actions: the same cells (no other agent
            // can stop it), or the record was not what the environment does.
            if env.positions() != self.positions_at(t + 1) {
                return None;
            }
        }
        Some(recorder.finish(&env))
    }

    /// Memory held: the struct itself plus its heap buffers (by capacity).
    pub fn bytes(&self) -> usize {
        use std::mem::size_of;
        size_of::<Episode>()
            + self.grid.num_cells() * size_of::<bool>()
            + self.goals.capacity() * size_of::<Cell>()
            + self.positions.capacity() * size_of::<Cell>()
            + self.actions.capacity() * size_of::<Action>()
            + self.rewards.capacity() * size_of::<f32>()
            + self.team_rewards.capacity() * size_of::<f32>()
    }

    /// Releases spare capacity (a recorder reserves for the step cap).
    pub fn shrink_to_fit(&mut self) {
        self.goals.shrink_to_fit();
        self.positions.shrink_to_fit();
        self.actions.shrink_to_fit();
        self.rewards.shrink_to_fit();
        self.team_rewards.shrink_to_fit();
    }

    /// Replays the episode through the environment's rules (Table I and the
    /// team reward, collisions settled by `rule`) from its starts with its
    /// chosen actions, and checks that every position, individual reward
    /// and team reward it claims is what the rules give, bit for bit: the
    /// learner trusts no number an actor can make up (DESIGN invariant 7).
    /// An episode with no steps is refused too. Call after
    /// [`Episode::validate`], which checks the shapes this relies on.
    pub fn check_rules(&self, rule: VertexRule) -> Result<(), EpisodeError> {
        let steps = self.len();
        if steps == 0 {
            return Err(EpisodeError::Empty);
        }
        let instance = Instance { grid: self.grid.clone(), starts: self.positions_at(0).to_vec(), goals: self.goals.clone() };
        let mut env = Env::new(&instance, steps as u32).with_vertex_rule(rule);
        let differs = |field, step, agent, claimed: String, derived: String| {
            Err(EpisodeError::Rules { field, step, agent, claimed, derived, rule })
        };
        for t in 0..steps {
            if env.is_done() {
                // Solved before its last step: only a lingering episode gets
                // here (`validate` refuses an early end otherwise).
                env.linger((steps - t) as u32);
            }
            let step = env.step(self.actions_at(t));
            let (claimed, derived) = (self.positions_at(t + 1), env.positions());
            if let Some(a) = (0..claimed.len()).find(|&a| claimed[a] != derived[a]) {
                return differs("positions", t, Some(a), format!("cell {}", claimed[a]), format!("cell {}", derived[a]));
            }
            let (claimed, derived) = (self.rewards_at(t), env.rewards());
            if let Some(a) = (0..claimed.len()).find(|&a| claimed[a].to_bits() != derived[a].to_bits()) {
                return differs("rewards", t, Some(a), claimed[a].to_string(), derived[a].to_string());
            }
            if self.team_rewards[t].to_bits() != step.team_reward.to_bits() {
                return differs("team_rewards", t, None, self.team_rewards[t].to_string(), step.team_reward.to_string());
            }
        }
        if env.solved() != self.success {
            return differs("success", steps, None, self.success.to_string(), env.solved().to_string());
        }
        Ok(())
    }

    /// Checks everything the learner relies on: lengths agree, every cell is
    /// inside the grid and free, goals are distinct, positions at each
    /// timestep are distinct, each agent either stays or makes the move it
    /// chose, no two agents swap, rewards are finite, and `success` matches
    /// the last timestep (and no earlier timestep had every agent home).
    pub fn validate(&self) -> Result<(), EpisodeError> {
        if !(1..=3).contains(&self.stage) {
            return Err(EpisodeError::Stage(self.stage));
        }
        let (width, height) = (self.grid.width(), self.grid.height());
        if !(1..=MAX_SIDE).contains(&width) || !(1..=MAX_SIDE).contains(&height) {
            return Err(EpisodeError::GridSize { width, height });
        }
        let k = self.num_agents();
        if k == 0 {
            return Err(EpisodeError::NoAgents);
        }
        let steps = self.len();
        if self.lingered && (self.stage != 1 || !self.success) {
            let solved = if self.success { "it was solved" } else { "it is not marked solved" };
            return Err(EpisodeError::Linger { stage: self.stage, solved });
        }
        // A lingering episode ends where it was first solved; what follows
        // is checked like any other step.
        let mut solved_at = None;
        let length = |field, got, expected, shape| {
            if got == expected {
                Ok(())
            } else {
                Err(EpisodeError::Length { field, got, expected, shape, steps, agents: k })
            }
        };
        length("positions", self.positions.len(), (steps + 1) * k, "(T + 1) * k")?;
        length("actions", self.actions.len(), steps * k, "T * k")?;
        length("rewards", self.rewards.len(), steps * k, "T * k")?;

        let grid = &self.grid;
        let n = grid.num_cells();
        let xy = |c: Cell| grid.xy(c);
        // Agent per cell at the previous and the current timestep.
        let mut prev = vec![NONE; n];
        let mut cur = vec![NONE; n];
        for (agent, &g) in self.goals.iter().enumerate() {
            if g as usize >= n {
                return Err(EpisodeError::GoalOutside { agent, cell: g, width, height });
            }
            let (x, y) = xy(g);
            if grid.is_blocked(g) {
                return Err(EpisodeError::GoalBlocked { agent, x, y });
            }
            if cur[g as usize] != NONE {
                return Err(EpisodeError::GoalShared { agent: cur[g as usize] as usize, other: agent, x, y });
            }
            cur[g as usize] = agent as u32;
        }
        for &g in &self.goals {
            cur[g as usize] = NONE;
        }

        for step in 0..=steps {
            let here = self.positions_at(step);
            let mut on_goal = 0;
            for (agent, &c) in here.iter().enumerate() {
                if c as usize >= n {
                    return Err(EpisodeError::PositionOutside { step, agent, cell: c, width, height });
                }
                let (x, y) = xy(c);
                if grid.is_blocked(c) {
                    return Err(EpisodeError::PositionBlocked { step, agent, x, y });
                }
                if cur[c as usize] != NONE {
                    let other = cur[c as usize] as usize;
                    return Err(EpisodeError::PositionShared { step, agent: other, other: agent, x, y });
                }
                cur[c as usize] = agent as u32;
                on_goal += (c == self.goals[agent]) as usize;
            }
            if step > 0 {
                let t = step - 1;
                let before = self.positions_at(t);
                for (agent, ((&from, &to), &action)) in before.iter().zip(here).zip(self.actions_at(t)).enumerate() {
                    if from == to {
                        continue;
                    }
                    let moved = Action::between(xy(from), xy(to));
                    if moved.is_none() {
                        return Err(EpisodeError::Jump { step: t, agent, from: xy(from), to: xy(to) });
                    }
                    if grid.apply(from, action) != Some(to) {
                        return Err(EpisodeError::NotChosen { step: t, agent, action, from: xy(from), to: xy(to) });
                    }
                    let other = prev[to as usize];
                    if other != NONE && here[other as usize] == from {
                        let (a, b) = (agent.min(other as usize), agent.max(other as usize));
                        return Err(EpisodeError::Swap { step: t, agent: a, other: b });
                    }
                }
                for &c in before {
                    prev[c as usize] = NONE;
                }
            }
            if on_goal == k && solved_at.is_none() {
                solved_at = Some(step);
            }
            if !self.lingered {
                if step < steps && on_goal == k {
                    return Err(EpisodeError::EarlyEnd { step, steps });
                }
                if step == steps && self.success != (on_goal == k) {
                    return Err(EpisodeError::Success { success: self.success, steps, on_goal, agents: k });
                }
            }
            std::mem::swap(&mut prev, &mut cur);
        }
        if self.lingered && solved_at.is_none() {
            return Err(EpisodeError::Linger { stage: self.stage, solved: "no timestep has every agent on its goal" });
        }

        for (i, &value) in self.rewards.iter().enumerate() {
            if !value.is_finite() {
                return Err(EpisodeError::Reward { step: i / k, agent: i % k, value });
            }
        }
        for (step, &value) in self.team_rewards.iter().enumerate() {
            if !value.is_finite() {
                return Err(EpisodeError::TeamReward { step, value });
            }
        }
        Ok(())
    }
}

/// Most steps a recorder reserves room for up front; longer episodes grow.
const RESERVE_STEPS_MAX: usize = 1024;

/// Builds an [`Episode`] alongside the acting loop:
///
/// ```
/// # use cpl_common::{Action, Env, Instance, Grid};
/// # use cpl_common::episode::EpisodeRecorder;
/// # let instance = Instance::from_xy(Grid::open(3, 1), &[(0, 0)], &[(2, 0)]);
/// let mut env = Env::new(&instance, 256);
/// let mut recorder = EpisodeRecorder::new(&env, 7, 1);
/// while !env.is_done() {
///     let actions = [Action::Right]; // the policy's choice
///     let step = env.step(&actions);
///     recorder.record(&actions, &env, step.team_reward);
/// }
/// let episode = recorder.finish(&env);
/// assert!(episode.success && episode.len() == 2);
/// ```
#[derive(Debug)]
pub struct EpisodeRecorder {
    episode: Episode,
}

impl EpisodeRecorder {
    /// Starts recording at `env`'s current (reset) state, reserving room for
    /// its step cap.
    pub fn new(env: &Env, weights_version: u64, stage: u8) -> EpisodeRecorder {
        debug_assert_eq!(env.t(), 0, "start recording right after Env::reset");
        let k = env.num_agents();
        let steps = (env.max_steps() as usize).min(RESERVE_STEPS_MAX);
        let mut positions = Vec::with_capacity((steps + 1) * k);
        positions.extend_from_slice(env.positions());
        EpisodeRecorder {
            episode: Episode {
                weights_version,
                stage,
                grid: env.grid().clone(),
                goals: env.goals().to_vec(),
                positions,
                actions: Vec::with_capacity(steps * k),
                rewards: Vec::with_capacity(steps * k),
                team_rewards: Vec::with_capacity(steps),
                success: false,
                lingered: false,
            },
        }
    }

    /// Records one step: the joint action given to [`Env::step`], the
    /// environment after it, and the team reward it returned.
    pub fn record(&mut self, actions: &[Action], env: &Env, team_reward: f32) {
        assert_eq!(actions.len(), self.episode.goals.len(), "one action per agent");
        let e = &mut self.episode;
        e.actions.extend_from_slice(actions);
        e.positions.extend_from_slice(env.positions());
        e.rewards.extend_from_slice(env.rewards());
        e.team_rewards.push(team_reward);
    }

    /// Steps recorded so far.
    pub fn len(&self) -> usize {
        self.episode.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }

    /// The episode, with `success` read from `env` (all agents stood on
    /// their goals at once; see [`Env::solved`]) and spare capacity released.
    pub fn finish(mut self, env: &Env) -> Episode {
        debug_assert_eq!(env.t() as usize, self.episode.len(), "every step was recorded");
        self.episode.success = env.solved();
        self.episode.lingered = env.lingering();
        self.episode.shrink_to_fit();
        self.episode
    }
}
