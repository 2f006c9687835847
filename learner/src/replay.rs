//! The replay: a FIFO of whole [`Episode`]s, cut into fixed-length sequences
//! and re-rendered at sample time.
//!
//! Nothing rendered is stored. A batch's windows, vectors, legal-action masks
//! and global states are drawn at sample time by the same
//! [`cpl_common::obs::Observer`] the actor used (DESIGN invariant 1), so an
//! episode costs its positions, actions and rewards (about 20 kB for 8
//! agents x 256 steps, see `docs/replay.md`) instead of its observations
//! (about 4 MB). Both rewards are stored per step, so the data does not
//! depend on the stage that trains on it (invariant 4).
//!
//! # Storage
//!
//! Episodes are kept oldest first up to a capacity in episodes (the paper's
//! 5,000) and, optionally, a cap on their total steps; a push evicts the
//! oldest until both hold, but always keeps the episode just pushed. Every
//! push runs [`Episode::validate`]: episodes come from other processes, and
//! sampling relies on their consistency. An episode with no steps (solved
//! at reset) holds no transition and is not stored.
//!
//! # Sampling
//!
//! With `t = burn_in + seq_len`, each batch row draws one stored step
//! uniformly over all steps of the batch's [`Shape`] (so an episode is drawn
//! in proportion to its length): episode `e` with `T` steps and start `a` in
//! `0..T`. The row covers steps `a..a + t`; observation slot `j` (`0..=t`)
//! is timestep `a + j`, slot `t` being the next observation of the last step.
//!
//! - Steps `a + j >= T` are *padding*: `loss_mask` 0, `terminal` 0, action
//!   `Stay` (0), rewards 0, and their observations repeat timestep `T` (the
//!   last real one, whose masks are real, so a max over next actions stays
//!   finite).
//! - The first `burn_in` steps only warm up the LSTM (`loss_mask` 0), unless
//!   `a == 0`: the LSTM's zero initial state is then exactly the actor's, and
//!   every real step counts.
//! - `terminal` is 1 on step `T - 1` of an episode that ended with success
//!   (every agent on its goal at timestep `T`), the only true terminal. A cut episode's last step bootstraps from
//!   timestep `T`, which is always in the batch.
//! - `on_goal` is 1 where an agent stands on its own goal after the step
//!   (the trainer's individual targets may use the known value there, see
//!   `LearnConfig::bootstrap_on_goal`); 0 on padding.
//!
//! One batch has one shape (agent count and grid size), since its tensors
//! do. [`Replay::sample`] draws the first row over all stored steps and the
//! rest from episodes of that row's shape; each row is then, on its own,
//! uniform over all stored steps. [`Replay::sample_shape`] fixes the shape.

use std::collections::VecDeque;

use cpl_common::episode::{Episode, EpisodeError};
use cpl_common::grid::UNREACHABLE;
use cpl_common::obs::{ObsError, STATE_CHANNELS};
use cpl_common::{Action, AgentIndex, Cell, ObsLayout, Observer, Rng};

/// What one batch has in common: its tensors' agent and grid dimensions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shape {
    pub agents: usize,
    pub width: u32,
    pub height: u32,
}

impl Shape {
    pub fn of(episode: &Episode) -> Shape {
        Shape { agents: episode.num_agents(), width: episode.grid.width(), height: episode.grid.height() }
    }
}

/// How to cut a batch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleSpec {
    /// Rows (sequences) per batch.
    pub batch: usize,
    /// Steps at the start of a row that only warm up the LSTM.
    pub burn_in: usize,
    /// Steps after them that carry a loss. At least 1.
    pub seq_len: usize,
    /// One-hot agent index (stages 2 and 3) or zeros (stage 1).
    pub index: AgentIndex,
    pub layout: ObsLayout,
    /// Added to each agent's individual reward per step: this times the
    /// shortest-path distance to its goal before the step minus after it
    /// (`train.progress_reward`; 0 leaves the recorded Table I rewards).
    pub progress_reward: f32,
    /// The team reward gains the sum of the agents' progress terms too.
    pub progress_in_team_reward: bool,
}

/// Where a batch row came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Origin {
    /// Push order of the episode among those stored, from 0.
    pub seq: u64,
    pub weights_version: u64,
    pub stage: u8,
    /// The episode's step count `T`.
    pub len: usize,
    /// First step of the row, `a`.
    pub start: usize,
}

/// A re-rendered batch, every tensor row-major in the order its comment
/// gives, `t = burn_in + seq_len`. Reused across samples: buffers only grow.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Batch {
    pub b: usize,
    pub t: usize,
    pub k: usize,
    /// `[b, t + 1, k, layout.channels(), fov, fov]`.
    pub windows: Vec<f32>,
    /// `[b, t + 1, k, vector_len]`.
    pub vectors: Vec<f32>,
    /// `[b, t + 1, k, 5]`: 1.0 where the action is legal.
    pub masks: Vec<f32>,
    /// `[b, t + 1, STATE_CHANNELS, H, W]`.
    pub states: Vec<f32>,
    /// `[b, t, k]`, action indices.
    pub actions: Vec<u32>,
    /// `[b, t, k]` individual rewards, the progress reward included.
    pub rewards: Vec<f32>,
    /// `[b, t, k]` the progress reward's part of `rewards` (0 where it is
    /// off), so Table I's own terms can be read back.
    pub progress: Vec<f32>,
    /// `[b, t]`.
    pub team_rewards: Vec<f32>,
    /// `[b, t]`: 1.0 where the step ends the episode with success (no
    /// bootstrap).
    pub terminal: Vec<f32>,
    /// `[b, t]`: 1.0 where the step is real and not burn-in.
    pub loss_mask: Vec<f32>,
    /// `[b, t, k]`: 1.0 where the agent stands on its own goal at the end
    /// of the (real) step.
    pub on_goal: Vec<f32>,
    /// `(H, W)`.
    pub grid_hw: (usize, usize),
    /// `[b]`: which episode and start each row is.
    pub origins: Vec<Origin>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ReplayError {
    #[error("episode refused by the replay: {0}")]
    Episode(#[from] EpisodeError),
    #[error("the replay holds no steps to sample from")]
    Empty,
    #[error("the replay holds no episode with {} agents on a {}x{} grid", .0.agents, .0.width, .0.height)]
    NoShape(Shape),
    #[error("sample spec: batch is 0, expected at least 1")]
    NoRows,
    #[error("sample spec: seq_len is 0, expected at least 1")]
    NoSteps,
    #[error("sample spec: {batch} rows of {steps} steps of {agents} agents do not fit in memory")]
    TooLarge { batch: usize, steps: usize, agents: usize },
    #[error("rendering a sampled episode: {0}")]
    Obs(#[from] ObsError),
}

/// The episodes of one shape, for sampling: each with its first step's
/// offset in a running count of this shape's steps.
#[derive(Debug)]
struct Group {
    shape: Shape,
    /// `(offset, seq)` per episode, oldest first.
    entries: VecDeque<(u64, u64)>,
    /// Offset one past the newest episode's last step.
    end: u64,
}

impl Group {
    fn steps(&self) -> u64 {
        self.entries.front().map_or(0, |&(offset, _)| self.end - offset)
    }
}

/// Bytes of the sampling index per episode.
const INDEX_BYTES: usize = std::mem::size_of::<(u64, u64)>();

#[derive(Debug)]
pub struct Replay {
    capacity: usize,
    max_steps: usize,
    /// Oldest first; `episodes[i]` has sequence number `first_seq + i`.
    episodes: VecDeque<Episode>,
    first_seq: u64,
    groups: Vec<Group>,
    steps: usize,
    bytes: usize,
}

impl Replay {
    /// Keeps at most `capacity` episodes (at least the newest one), with no
    /// cap on their steps.
    pub fn new(capacity: usize) -> Replay {
        Replay {
            capacity: capacity.max(1),
            max_steps: usize::MAX,
            episodes: VecDeque::new(),
            first_seq: 0,
            groups: Vec::new(),
            steps: 0,
            bytes: 0,
        }
    }

    /// Also caps the total steps stored; the newest episode is kept even if
    /// it alone is longer.
    pub fn with_max_steps(mut self, max_steps: usize) -> Replay {
        self.max_steps = max_steps;
        self
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn max_steps(&self) -> usize {
        self.max_steps
    }

    /// Episodes stored.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Steps (transitions) stored, over all episodes.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Memory held by the stored episodes ([`Episode::bytes`]) and the
    /// sampling index.
    pub fn bytes(&self) -> usize {
        self.bytes + self.episodes.len() * INDEX_BYTES
    }

    /// The stored episodes, oldest first.
    pub fn iter(&self) -> impl ExactSizeIterator<Item = &Episode> {
        self.episodes.iter()
    }

    /// Each shape stored, with its episode and step counts.
    pub fn shapes(&self) -> impl Iterator<Item = (Shape, usize, usize)> + '_ {
        self.groups.iter().map(|g| (g.shape, g.entries.len(), g.steps() as usize))
    }

    pub fn clear(&mut self) {
        self.first_seq += self.episodes.len() as u64;
        self.episodes.clear();
        self.groups.clear();
        self.steps = 0;
        self.bytes = 0;
    }

    /// Validates and stores `episode`, evicting the oldest as needed.
    pub fn push(&mut self, mut episode: Episode) -> Result<(), ReplayError> {
        episode.validate()?;
        if episode.is_empty() {
            return Ok(());
        }
        episode.shrink_to_fit();
        let shape = Shape::of(&episode);
        let seq = self.first_seq + self.episodes.len() as u64;
        let steps = episode.len();
        let g = match self.groups.iter().position(|g| g.shape == shape) {
            Some(g) => g,
            None => {
                self.groups.push(Group { shape, entries: VecDeque::new(), end: 0 });
                self.groups.len() - 1
            }
        };
        let group = &mut self.groups[g];
        group.entries.push_back((group.end, seq));
        group.end += steps as u64;
        self.steps += steps;
        self.bytes += episode.bytes();
        self.episodes.push_back(episode);
        while self.episodes.len() > 1 && (self.episodes.len() > self.capacity || self.steps > self.max_steps) {
            self.evict_oldest();
        }
        Ok(())
    }

    fn evict_oldest(&mut self) {
        let Some(episode) = self.episodes.pop_front() else { return };
        self.first_seq += 1;
        let shape = Shape::of(&episode);
        if let Some(g) = self.groups.iter().position(|g| g.shape == shape) {
            // Within a shape, order is push order: the oldest is in front.
            self.groups[g].entries.pop_front();
            if self.groups[g].entries.is_empty() {
                self.groups.remove(g);
            }
        }
        self.steps -= episode.len();
        self.bytes -= episode.bytes();
    }

    /// Fills `out` with `spec.batch` sequences; the batch's shape is that of
    /// its first row, drawn over all stored steps (see the module doc). On
    /// an error `out` holds nothing usable.
    pub fn sample(&self, spec: &SampleSpec, rng: &mut Rng, out: &mut Batch) -> Result<(), ReplayError> {
        check_spec(spec)?;
        if self.steps == 0 {
            return Err(ReplayError::Empty);
        }
        let mut u = below(rng, self.steps as u64);
        for (g, group) in self.groups.iter().enumerate() {
            let steps = group.steps();
            if u < steps {
                return self.fill(g, Some(u), spec, rng, out);
            }
            u -= steps;
        }
        unreachable!("group steps add up to the replay's steps");
    }

    /// Like [`Replay::sample`], from episodes of `shape` only.
    pub fn sample_shape(
        &self,
        shape: Shape,
        spec: &SampleSpec,
        rng: &mut Rng,
        out: &mut Batch,
    ) -> Result<(), ReplayError> {
        check_spec(spec)?;
        let g = self.groups.iter().position(|g| g.shape == shape).ok_or(ReplayError::NoShape(shape))?;
        self.fill(g, None, spec, rng, out)
    }

    /// Step `u` of group `g` (counted from its oldest step): the episode,
    /// its sequence number and the step within it.
    fn locate(&self, g: usize, u: u64) -> (&Episode, u64, usize) {
        let group = &self.groups[g];
        let at = group.entries[0].0 + u;
        let i = group.entries.partition_point(|&(offset, _)| offset <= at) - 1;
        let (offset, seq) = group.entries[i];
        (&self.episodes[(seq - self.first_seq) as usize], seq, (at - offset) as usize)
    }

    fn fill(
        &self,
        g: usize,
        first: Option<u64>,
        spec: &SampleSpec,
        rng: &mut Rng,
        out: &mut Batch,
    ) -> Result<(), ReplayError> {
        let shape = self.groups[g].shape;
        let (b, k) = (spec.batch, shape.agents);
        let t = spec.burn_in.saturating_add(spec.seq_len);
        let lay = spec.layout;
        lay.validate()?;
        if spec.index == AgentIndex::OneHot && k > lay.index_width {
            return Err(ObsError::IndexWidth { agents: k, width: lay.index_width }.into());
        }
        let (h, w) = (shape.height as usize, shape.width as usize);
        let cells = h * w;
        // Floats per observation slot, per agent or for the state.
        let (win, vec, state) = (lay.window_len(), lay.vector_len(), STATE_CHANNELS * cells);
        let too_large = || ReplayError::TooLarge { batch: b, steps: t, agents: k };
        let slots = t.checked_add(1).and_then(|t1| t1.checked_mul(b)).ok_or_else(too_large)?;
        let per_slot = k.checked_mul(win + vec + Action::COUNT).and_then(|f| f.checked_add(state));
        per_slot.and_then(|f| f.checked_mul(slots)).filter(|&f| f <= isize::MAX as usize / 4).ok_or_else(too_large)?;

        // Grow with `try_reserve`, so a spec too large for memory is an error
        // rather than an abort.
        let n = slots * k;
        grow(&mut out.windows, n * win, 0.0).ok_or_else(too_large)?;
        grow(&mut out.vectors, n * vec, 0.0).ok_or_else(too_large)?;
        grow(&mut out.masks, n * Action::COUNT, 0.0).ok_or_else(too_large)?;
        grow(&mut out.states, slots * state, 0.0).ok_or_else(too_large)?;
        grow(&mut out.actions, b * t * k, 0).ok_or_else(too_large)?;
        grow(&mut out.rewards, b * t * k, 0.0).ok_or_else(too_large)?;
        grow(&mut out.progress, b * t * k, 0.0).ok_or_else(too_large)?;
        grow(&mut out.team_rewards, b * t, 0.0).ok_or_else(too_large)?;
        grow(&mut out.terminal, b * t, 0.0).ok_or_else(too_large)?;
        grow(&mut out.loss_mask, b * t, 0.0).ok_or_else(too_large)?;
        grow(&mut out.on_goal, b * t * k, 0.0).ok_or_else(too_large)?;
        out.origins.clear();
        out.origins.try_reserve(b).ok().ok_or_else(too_large)?;
        out.b = b;
        out.t = t;
        out.k = k;
        out.grid_hw = (h, w);

        let group = &self.groups[g];
        let group_steps = group.steps();
        // One observer per call, switched to each row's grid.
        let oldest = &self.episodes[(group.entries[0].1 - self.first_seq) as usize];
        let mut observer = Observer::new(&oldest.grid, lay)?;
        // Which agents have stood on their goal by the timestep rendered.
        let mut arrived = vec![false; k];
        // Whose last move was stopped, where the layout shows it.
        let mut stopped = Vec::new();
        // Each agent's shortest-path distances to its goal, for the progress
        // reward; a row's k tables are filled from its episode's grid.
        let shaping = spec.progress_reward != 0.0;
        let mut distances = vec![Vec::new(); if shaping { k } else { 0 }];
        let mut queue = VecDeque::new();
        let mark = |arrived: &mut [bool], positions: &[Cell], goals: &[Cell]| {
            for ((done, p), g) in arrived.iter_mut().zip(positions).zip(goals) {
                *done |= p == g;
            }
        };
        for row in 0..b {
            let u = match (row, first) {
                (0, Some(u)) => u,
                _ => below(rng, group_steps),
            };
            let (episode, seq, a) = self.locate(g, u);
            observer.reset(&episode.grid);
            out.origins.push(Origin {
                seq,
                weights_version: episode.weights_version,
                stage: episode.stage,
                len: episode.len(),
                start: a,
            });
            let len = episode.len();
            for (d, &goal) in distances.iter_mut().zip(&episode.goals) {
                episode.grid.distances_into(goal, d, &mut queue);
            }
            arrived.fill(false);
            for time in 0..a {
                mark(&mut arrived, episode.positions_at(time), &episode.goals);
            }
            for j in 0..=t {
                let slot = row * (t + 1) + j;
                let time = (a + j).min(len);
                if j > 0 && a + j > len {
                    // Padding repeats the last timestep: copy, don't re-render.
                    let prev = slot - 1;
                    copy_slot(&mut out.windows, k * win, prev);
                    copy_slot(&mut out.vectors, k * vec, prev);
                    copy_slot(&mut out.masks, k * Action::COUNT, prev);
                    copy_slot(&mut out.states, state, prev);
                } else {
                    let positions = episode.positions_at(time);
                    mark(&mut arrived, positions, &episode.goals);
                    observer.encode(
                        positions,
                        &episode.goals,
                        &arrived,
                        spec.index,
                        &mut out.windows[slot * k * win..(slot + 1) * k * win],
                        &mut out.vectors[slot * k * vec..(slot + 1) * k * vec],
                    )?;
                    if lay.stopped_vector {
                        episode.stopped_at(time, &mut stopped);
                        observer.encode_stopped(&stopped, &mut out.vectors[slot * k * vec..(slot + 1) * k * vec])?;
                    }
                    observer.encode_state(
                        positions,
                        &episode.goals,
                        &mut out.states[slot * state..(slot + 1) * state],
                    )?;
                    let masks = &mut out.masks[slot * k * Action::COUNT..(slot + 1) * k * Action::COUNT];
                    // What `Env::legal_actions` gives: moves on the map and off obstacles.
                    for (m, &c) in masks.chunks_exact_mut(Action::COUNT).zip(positions) {
                        for (m, action) in m.iter_mut().zip(Action::ALL) {
                            *m = if episode.grid.apply(c, action).is_some() { 1.0 } else { 0.0 };
                        }
                    }
                }
                if j == t {
                    break;
                }
                let step = a + j;
                let at = row * t + j;
                let agents = at * k..(at + 1) * k;
                if step < len {
                    for (dst, action) in out.actions[agents.clone()].iter_mut().zip(episode.actions_at(step)) {
                        *dst = action.index() as u32;
                    }
                    out.rewards[agents.clone()].copy_from_slice(episode.rewards_at(step));
                    out.progress[agents.clone()].fill(0.0);
                    if shaping {
                        let moves = episode.positions_at(step).iter().zip(episode.positions_at(step + 1));
                        let shaped = out.rewards[agents.clone()].iter_mut().zip(&mut out.progress[agents.clone()]);
                        for (((r, p), d), (&from, &to)) in shaped.zip(&distances).zip(moves) {
                            *p = spec.progress_reward * progress(d, from, to);
                            *r += *p;
                        }
                    }
                    let next = episode.positions_at(step + 1).iter().zip(&episode.goals);
                    for (dst, (p, g)) in out.on_goal[agents.clone()].iter_mut().zip(next) {
                        *dst = if p == g { 1.0 } else { 0.0 };
                    }
                    out.team_rewards[at] = episode.team_rewards[step];
                    if spec.progress_in_team_reward {
                        out.team_rewards[at] += out.progress[agents].iter().sum::<f32>();
                    }
                    let ends_solved = step + 1 == len && episode.success && {
                        // A lingering episode may end with an agent off its goal.
                        episode.positions_at(len).iter().zip(&episode.goals).all(|(p, g)| p == g)
                    };
                    out.terminal[at] = if ends_solved { 1.0 } else { 0.0 };
                    out.loss_mask[at] = if a == 0 || j >= spec.burn_in { 1.0 } else { 0.0 };
                } else {
                    out.actions[agents.clone()].fill(Action::Stay.index() as u32);
                    out.rewards[agents.clone()].fill(0.0);
                    out.progress[agents.clone()].fill(0.0);
                    out.on_goal[agents].fill(0.0);
                    out.team_rewards[at] = 0.0;
                    out.terminal[at] = 0.0;
                    out.loss_mask[at] = 0.0;
                }
            }
        }
        Ok(())
    }
}

fn check_spec(spec: &SampleSpec) -> Result<(), ReplayError> {
    if spec.batch == 0 {
        return Err(ReplayError::NoRows);
    }
    if spec.seq_len == 0 {
        return Err(ReplayError::NoSteps);
    }
    Ok(())
}

/// Steps gained toward the goal by moving `from -> to` under the distance
/// table `d`: 1 closer, -1 farther, 0 for a stay or where either end cannot
/// reach the goal.
fn progress(d: &[u32], from: Cell, to: Cell) -> f32 {
    match (d[from as usize], d[to as usize]) {
        (UNREACHABLE, _) | (_, UNREACHABLE) => 0.0,
        (a, b) => a as f32 - b as f32,
    }
}

/// Resizes `v` to `len`, `None` if the memory cannot be had.
fn grow<T: Clone>(v: &mut Vec<T>, len: usize, value: T) -> Option<()> {
    v.try_reserve(len.saturating_sub(v.len())).ok()?;
    v.resize(len, value);
    Some(())
}

/// Copies observation slot `prev` (of `len` floats) over slot `prev + 1`.
fn copy_slot(buf: &mut [f32], len: usize, prev: usize) {
    buf.copy_within(prev * len..(prev + 1) * len, (prev + 1) * len);
}

/// Uniform in `0..n`, `n > 0`.
fn below(rng: &mut Rng, n: u64) -> u64 {
    if let Ok(n) = u32::try_from(n) {
        return rng.below(n) as u64;
    }
    // Lemire's multiply-shift rejection, on 64 bits.
    let threshold = n.wrapping_neg() % n;
    loop {
        let m = rng.next_u64() as u128 * n as u128;
        if m as u64 >= threshold {
            return (m >> 64) as u64;
        }
    }
}
