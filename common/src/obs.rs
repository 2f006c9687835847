//! Observations: each agent's local window and goal vector, and the global
//! state the QMIX mixer reads.
//!
//! Rendering is a pure function of (grid, positions, goals, agent index mode):
//! actor and learner call this same code, so a replay can keep states and
//! re-render exactly what the actor saw.
//!
//! # Agent observation
//!
//! A window of `fov x fov` cells centred on the agent (`fov` odd, 11 by
//! default), four channels, row-major, `window[c][wy][wx]` where window cell
//! `(wx, wy)` is map cell `(x - r + wx, y - r + wy)` and `r = fov / 2`:
//!
//! 0. obstacles, with cells off the map counted as obstacles;
//! 1. the other agents;
//! 2. the goals of the agents shown in channel 1;
//! 3. the agent's own goal.
//!
//! A goal outside the window is projected onto the window's border along the
//! ray from the agent to the goal: offset `(dx, dy)` with
//! `m = max(|dx|, |dy|) > r` is drawn at `(round(dx * r / m), round(dy * r / m))`, halves rounded away
//! from zero. Projection applies to channel 2 and channel 3 alike.
//!
//! With [`ObsLayout::heuristic_channels`] on (a departure from the paper,
//! after DHC, Ma et al. 2021) four more channels follow, one per move in
//! action order (up, down, left, right):
//!
//! 4. to 7. 1.0 on a free cell from which that move steps onto a cell
//!    strictly closer to the agent's own goal by shortest path; 0.0 on
//!    obstacles, off the map, on the goal and where the goal cannot be
//!    reached.
//!
//! They show the way around obstacles the window holds and those beyond
//! it; without them a lone agent solved 0-2 of 43 worlds needing a detour
//! of 6+ (experiments/2026-12-15-stage1-detours).
//!
//! The vector input is `[ux, uy, dist, arrived, index...]`: the unit vector
//! from the agent to its goal (`x` right, `y` down; zero on the goal), the
//! Euclidean distance to it in cells, 1.0 once the agent has stood on its goal
//! this episode ([`crate::Env::arrived`]), and a one-hot agent index of width
//! `index_width` (all zeros in single-agent training).
//!
//! With [`ObsLayout::heuristic_vector`] on (not in the paper either) four
//! entries come after `dist`, before `arrived`: the heuristic channels' values
//! at the agent's own cell, in action order (up, down, left, right): 1.0 for
//! each move that gets strictly closer to the goal by shortest path. The
//! window shows them too, at its centre, but only through the convolutions
//! and max-pools, which mix the centre with its neighbours; a lone agent that
//! fails oscillates between two cells, so at least one of its moves goes
//! against its own cell's channels (docs/learning.md).
//!
//! With [`ObsLayout::stopped_vector`] on (not in the paper) one entry comes
//! just before `arrived`: 1.0 when the agent's last action was a move that
//! did not happen ([`crate::Outcome::stopped`]: another agent stopped it,
//! as the actors' masks leave no illegal move), 0.0 otherwise and at an
//! episode's first step. [`Observer::encode`]
//! writes 0.0 there and [`Observer::encode_stopped`] sets it. Two agents
//! asking for one cell see the same window step after step; without it a
//! greedy network asks again forever (experiments/2026-12-22-greedy-standoffs;
//! the entry measured: experiments/2026-12-24-stopped-entry).
//!
//! The `arrived` entry is not in the paper's list. Table I pays +20 only for
//! the *first* arrival, so without it an agent next to its goal cannot tell
//! a +20 step from a -0.3 one: its value is not a function of what it sees.
//! With k agents most steps come after an agent's arrival, and a network
//! from stage 1 (where episodes end at the arrival) valued them near +20;
//! measured in docs/learning.md.
//!
//! # Global state
//!
//! `STATE_CHANNELS x H x W`: obstacles, agent positions, goal positions.

use std::collections::{HashMap, VecDeque};

use crate::grid::{Action, Cell, Grid, UNREACHABLE};

/// Channels of the agent window as the paper has it.
pub const OBS_CHANNELS: usize = 4;
/// Channels the heuristic adds, one per move.
pub const HEURISTIC_CHANNELS: usize = 4;
/// Version of what a rendered observation means (channels, their order,
/// the vector entries). Actor and learner must render alike, so an actor
/// process of another encoding is refused at join; bump it with any change
/// to [`Observer`]'s output.
pub const ENCODING_VERSION: u32 = 4;
/// Window channel of the other agents.
pub const OTHER_AGENTS_CHANNEL: usize = 1;
/// Window channel of the other agents' goals.
pub const OTHER_GOALS_CHANNEL: usize = 2;
/// Channels of the global state.
pub const STATE_CHANNELS: usize = 3;
/// Entries of the vector input before the one-hot index, in the paper's
/// layout ([`ObsLayout::vector_base`] in general).
pub const VECTOR_BASE: usize = 4;
/// The widest window a run trains with: the learner's config and the run
/// spec an actor is sent both hold to it (a window up to 255 still renders,
/// for evaluation).
pub const MAX_TRAINING_FOV: usize = 63;

/// Shapes of the agent observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsLayout {
    /// Window side, odd.
    pub fov: usize,
    /// Width of the one-hot agent index.
    pub index_width: usize,
    /// Whether the window carries the four shortest-path heuristic channels
    /// (not in the paper; see the module docs).
    #[serde(default)]
    pub heuristic_channels: bool,
    /// Whether the vector input carries the heuristic's four values at the
    /// agent's own cell (not in the paper; see the module docs).
    #[serde(default)]
    pub heuristic_vector: bool,
    /// Whether the vector input says that the agent's last move was stopped
    /// (not in the paper; see the module docs).
    #[serde(default)]
    pub stopped_vector: bool,
}

impl Default for ObsLayout {
    fn default() -> Self {
        ObsLayout::new(11, 8)
    }
}

impl ObsLayout {
    /// The paper's window (no heuristic channels).
    pub fn new(fov: usize, index_width: usize) -> ObsLayout {
        ObsLayout { fov, index_width, heuristic_channels: false, heuristic_vector: false, stopped_vector: false }
    }

    /// Channels of an agent window.
    pub fn channels(&self) -> usize {
        OBS_CHANNELS + if self.heuristic_channels { HEURISTIC_CHANNELS } else { 0 }
    }

    /// Floats per agent window.
    pub fn window_len(&self) -> usize {
        self.channels() * self.fov * self.fov
    }

    /// Entries of the vector input before the one-hot index; `arrived` is
    /// the last of them.
    pub fn vector_base(&self) -> usize {
        VECTOR_BASE + if self.heuristic_vector { HEURISTIC_CHANNELS } else { 0 } + self.stopped_vector as usize
    }

    /// Where the `stopped` entry sits in the vector input, if it has one:
    /// just before `arrived`.
    pub fn stopped_entry(&self) -> Option<usize> {
        self.stopped_vector.then(|| self.vector_base() - 2)
    }

    /// Floats per agent vector input.
    pub fn vector_len(&self) -> usize {
        self.vector_base() + self.index_width
    }

    /// Whether observations need the shortest-path distance tables.
    fn guided(&self) -> bool {
        self.heuristic_channels || self.heuristic_vector
    }

    pub fn validate(&self) -> Result<(), ObsError> {
        if self.fov.is_multiple_of(2) || self.fov > 255 {
            return Err(ObsError::Fov(self.fov));
        }
        Ok(())
    }
}

/// Whether the vector input carries the agent's one-hot index.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentIndex {
    /// All zeros: curriculum stage 1, one agent.
    Zeros,
    /// Agent `i` sets entry `i`.
    OneHot,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ObsError {
    #[error("observation window side {0} is invalid: expected an odd number from 1 to 255")]
    Fov(usize),
    #[error("{what} buffer holds {got} floats, expected {expected}")]
    Buffer { what: &'static str, got: usize, expected: usize },
    #[error("{agents} agents do not fit a one-hot agent index of width {width}")]
    IndexWidth { agents: usize, width: usize },
    #[error("{positions} positions but {arrived} arrived flags")]
    Arrived { positions: usize, arrived: usize },
    #[error("{agents} agents' vector inputs but {stopped} stopped flags")]
    Stopped { agents: usize, stopped: usize },
    #[error("{positions} positions but {goals} goals")]
    Agents { positions: usize, goals: usize },
}

const NONE: u32 = u32::MAX;

/// Up to this many agents, the goals channel is filled by visiting every
/// other agent (branch-free); above it, by scanning the window's cells, so
/// the cost per agent stays bounded by the window size.
const DIRECT_GOALS_MAX_AGENTS: usize = 128;

/// Renders observations for one grid. Holds the grid padded by the window
/// radius, so a window row is one copy, and a table of projected goal cells;
/// build one per grid and reuse it.
#[derive(Clone, Debug)]
pub struct Observer {
    layout: ObsLayout,
    width: usize,
    height: usize,
    padded_width: usize,
    /// 1.0 for obstacles and for the off-map border.
    obstacles: Vec<f32>,
    /// 1.0 where an agent stands, during an `encode` call; 0.0 otherwise.
    agent_map: Vec<f32>,
    /// Agent id per padded cell during an `encode` call, `NONE` otherwise.
    occupant: Vec<u32>,
    /// Window cell of every goal offset `(dx, dy)` the grid allows,
    /// projected onto the border where needed: index
    /// `(dy + H - 1) * (2W - 1) + dx + W - 1`.
    projected: Vec<u16>,
    /// Agent coordinates of the current call.
    xs: Vec<i32>,
    ys: Vec<i32>,
    /// Goal coordinates of the current call (divisions hoisted out of the
    /// pairwise loop, where they dominated).
    gxs: Vec<i32>,
    gys: Vec<i32>,
    /// Agents in view of the agent being rendered (one spare slot).
    shown: Vec<u32>,
    /// Agents sorted by row: `by_row[row_start[y]..row_start[y + 1]]` are
    /// the agents in row `y`, `by_row_x` their columns.
    row_start: Vec<u32>,
    by_row: Vec<u32>,
    by_row_x: Vec<i32>,
    /// Next free slot of each row while sorting.
    row_fill: Vec<u32>,
    /// Heuristic channels: [`HEURISTIC_CHANNELS`] padded planes per goal
    /// seen since the last reset, slot `guide_slot[goal]`.
    guides: Vec<f32>,
    guide_slot: HashMap<Cell, u32>,
    /// Each agent's slot during an `encode` call.
    agent_guides: Vec<u32>,
    /// The current grid, for the heuristic's distance tables.
    grid: Grid,
    /// Breadth-first scratch: the distance table and its queue.
    distance: Vec<u32>,
    queue: VecDeque<Cell>,
}

impl Observer {
    pub fn new(grid: &Grid, layout: ObsLayout) -> Result<Observer, ObsError> {
        layout.validate()?;
        let mut observer = Observer {
            layout,
            width: 0,
            height: 0,
            padded_width: 0,
            obstacles: Vec::new(),
            agent_map: Vec::new(),
            occupant: Vec::new(),
            projected: Vec::new(),
            xs: Vec::new(),
            ys: Vec::new(),
            gxs: Vec::new(),
            gys: Vec::new(),
            shown: Vec::new(),
            row_start: Vec::new(),
            by_row: Vec::new(),
            by_row_x: Vec::new(),
            row_fill: Vec::new(),
            guides: Vec::new(),
            guide_slot: HashMap::new(),
            agent_guides: Vec::new(),
            grid: grid.clone(),
            distance: Vec::new(),
            queue: VecDeque::new(),
        };
        observer.reset(grid);
        Ok(observer)
    }

    /// Switches to another grid, reusing the buffers: no allocation when
    /// the new grid is no larger than the ones seen before.
    pub fn reset(&mut self, grid: &Grid) {
        let r = self.layout.fov / 2;
        let (w, h) = (grid.width() as usize, grid.height() as usize);
        let pw = w + 2 * r;
        let ph = h + 2 * r;
        (self.width, self.height, self.padded_width) = (w, h, pw);
        self.obstacles.clear();
        self.obstacles.resize(pw * ph, 1.0);
        for y in 0..h {
            for x in 0..w {
                let blocked = grid.is_blocked((y * w + x) as Cell);
                self.obstacles[(y + r) * pw + x + r] = if blocked { 1.0 } else { 0.0 };
            }
        }
        self.agent_map.clear();
        self.agent_map.resize(pw * ph, 0.0);
        self.occupant.clear();
        self.occupant.resize(pw * ph, NONE);
        self.projected.clear();
        for dy in -(h as i32 - 1)..=(h as i32 - 1) {
            for dx in -(w as i32 - 1)..=(w as i32 - 1) {
                self.projected.push(window_index(dx, dy, r) as u16);
            }
        }
        self.grid.clone_from(grid);
        self.guide_slot.clear();
    }

    /// Padded cells per plane.
    fn plane_len(&self) -> usize {
        self.obstacles.len()
    }

    /// The slot of `goal`'s heuristic planes, rendered on first use from
    /// the grid's distance table to the goal: per free cell and move,
    /// whether that move gets strictly closer.
    fn guide(&mut self, goal: Cell) -> u32 {
        if let Some(&slot) = self.guide_slot.get(&goal) {
            return slot;
        }
        let slot = self.guide_slot.len();
        self.guide_slot.insert(goal, slot as u32);
        self.grid.distances_into(goal, &mut self.distance, &mut self.queue);
        let (r, pw, w) = (self.layout.fov / 2, self.padded_width, self.width);
        let plane = self.plane_len();
        let end = (slot + 1) * HEURISTIC_CHANNELS * plane;
        if self.guides.len() < end {
            self.guides.resize(end, 0.0);
        }
        let planes = &mut self.guides[slot * HEURISTIC_CHANNELS * plane..end];
        planes.fill(0.0);
        for (c, &d) in self.distance.iter().enumerate() {
            if d == UNREACHABLE {
                continue;
            }
            let padded = (c / w + r) * pw + c % w + r;
            for (a, &action) in Action::ALL[1..].iter().enumerate() {
                if self.grid.apply(c as Cell, action).is_some_and(|n| self.distance[n as usize] < d) {
                    planes[a * plane + padded] = 1.0;
                }
            }
        }
        slot as u32
    }

    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    /// Renders every agent's window into `windows` (`k * window_len`) and
    /// vector input into `vectors` (`k * vector_len`); `arrived[i]` says
    /// whether agent `i` has stood on its goal yet this episode.
    pub fn encode(
        &mut self,
        positions: &[Cell],
        goals: &[Cell],
        arrived: &[bool],
        index: AgentIndex,
        windows: &mut [f32],
        vectors: &mut [f32],
    ) -> Result<(), ObsError> {
        self.encode_with(positions, goals, arrived, index, windows, vectors, DIRECT_GOALS_MAX_AGENTS)
    }

    #[allow(clippy::too_many_arguments)]
    fn encode_with(
        &mut self,
        positions: &[Cell],
        goals: &[Cell],
        arrived: &[bool],
        index: AgentIndex,
        windows: &mut [f32],
        vectors: &mut [f32],
        direct_goals_max_agents: usize,
    ) -> Result<(), ObsError> {
        let k = positions.len();
        let lay = self.layout;
        check_len("window", windows.len(), k * lay.window_len())?;
        check_len("vector", vectors.len(), k * lay.vector_len())?;
        if goals.len() != k {
            return Err(ObsError::Agents { positions: k, goals: goals.len() });
        }
        if arrived.len() != k {
            return Err(ObsError::Arrived { positions: k, arrived: arrived.len() });
        }
        if index == AgentIndex::OneHot && k > lay.index_width {
            return Err(ObsError::IndexWidth { agents: k, width: lay.index_width });
        }
        let (fov, r, pw, w, h) = (lay.fov, lay.fov / 2, self.padded_width, self.width, self.height);
        let area = fov * fov;
        let ri = r as i32;
        // Row stride of the projection table, and its entry for offset (0, 0).
        let stride = 2 * w as i32 - 1;
        let origin = (h as i32 - 1) * stride + w as i32 - 1;
        self.xs.clear();
        self.ys.clear();
        self.gxs.clear();
        self.gys.clear();
        for &g in goals {
            self.gxs.push((g as usize % w) as i32);
            self.gys.push((g as usize / w) as i32);
        }
        for (i, &p) in positions.iter().enumerate() {
            let (x, y) = (p as usize % w, p as usize / w);
            self.xs.push(x as i32);
            self.ys.push(y as i32);
            let padded = (y + r) * pw + x + r;
            self.occupant[padded] = i as u32;
            self.agent_map[padded] = 1.0;
        }
        if lay.guided() {
            // Bound the cache when one grid sees many goals without a reset.
            if self.guide_slot.len() > 4 * k + 64 {
                self.guide_slot.clear();
            }
            self.agent_guides.clear();
            for &g in goals {
                let slot = self.guide(g);
                self.agent_guides.push(slot);
            }
        }
        let plane = self.plane_len();
        let direct = k <= direct_goals_max_agents;
        if direct {
            // Counting sort of the agents by row.
            self.shown.resize(k + 1, 0);
            self.row_start.clear();
            self.row_start.resize(h + 1, 0);
            for &y in &self.ys {
                self.row_start[y as usize + 1] += 1;
            }
            for y in 0..h {
                self.row_start[y + 1] += self.row_start[y];
            }
            self.by_row.resize(k, 0);
            self.by_row_x.resize(k, 0);
            self.row_fill.clear();
            self.row_fill.extend_from_slice(&self.row_start[..h]);
            for (i, &y) in self.ys.iter().enumerate() {
                let at = self.row_fill[y as usize] as usize;
                self.row_fill[y as usize] += 1;
                self.by_row[at] = i as u32;
                self.by_row_x[at] = self.xs[i];
            }
        }
        for i in 0..k {
            let (xi, yi) = (self.xs[i], self.ys[i]);
            let (x, y) = (xi as usize, yi as usize);
            let win = &mut windows[i * lay.window_len()..(i + 1) * lay.window_len()];
            let (obst, rest) = win.split_at_mut(area);
            let (agents, rest) = rest.split_at_mut(area);
            rest.fill(0.0);
            let (their_goals, rest) = rest.split_at_mut(area);
            let (own_goal, heuristic) = rest.split_at_mut(area);
            // In padded coordinates the window's top-left cell is (x, y).
            for wy in 0..fov {
                let row = (y + wy) * pw + x;
                copy_row(&mut obst[wy * fov..(wy + 1) * fov], &self.obstacles[row..row + fov]);
                copy_row(&mut agents[wy * fov..(wy + 1) * fov], &self.agent_map[row..row + fov]);
            }
            if lay.heuristic_channels {
                let first = self.agent_guides[i] as usize * HEURISTIC_CHANNELS * plane;
                for (a, out) in heuristic.chunks_exact_mut(area).enumerate() {
                    let src = &self.guides[first + a * plane..first + (a + 1) * plane];
                    for wy in 0..fov {
                        let row = (y + wy) * pw + x;
                        copy_row(&mut out[wy * fov..(wy + 1) * fov], &src[row..row + fov]);
                    }
                }
            }
            agents[r * fov + r] = 0.0; // not the agent itself
            let goal_cell = |j: usize| {
                let (dx, dy) = (self.gxs[j] - xi, self.gys[j] - yi);
                self.projected[(origin + dy * stride + dx) as usize] as usize
            };
            if direct {
                // Only agents in the window's rows can be in view, and they
                // are one contiguous run of the row-sorted list. Among them,
                // a branch-free compaction of those in view, then plain
                // stores: a read-modify-write per agent would chain through
                // memory, since far goals project onto few border cells.
                let y0 = y.saturating_sub(r);
                let y1 = (y + r).min(h - 1);
                let run = self.row_start[y0] as usize..self.row_start[y1 + 1] as usize;
                let (ids, row_xs) = (&self.by_row[run.clone()], &self.by_row_x[run]);
                let shown = &mut self.shown[..=k];
                let mut n = 0;
                for (&j, &xj) in ids.iter().zip(row_xs) {
                    let visible = ((xj - xi).abs() <= ri) & (j as usize != i);
                    shown[n] = j;
                    n += visible as usize;
                }
                for &j in &shown[..n] {
                    let j = j as usize;
                    let (dx, dy) = (self.gxs[j] - xi, self.gys[j] - yi);
                    their_goals[self.projected[(origin + dy * stride + dx) as usize] as usize] = 1.0;
                }
            } else {
                for wy in 0..fov {
                    let row = (y + wy) * pw + x;
                    for &j in &self.occupant[row..row + fov] {
                        if j != NONE && j as usize != i {
                            their_goals[goal_cell(j as usize)] = 1.0;
                        }
                    }
                }
            }
            own_goal[goal_cell(i)] = 1.0;

            let (dx, dy) = (self.gxs[i] - xi, self.gys[i] - yi);
            let v = &mut vectors[i * lay.vector_len()..(i + 1) * lay.vector_len()];
            let dist = ((dx * dx + dy * dy) as f32).sqrt();
            let (ux, uy) = if dist > 0.0 { (dx as f32 / dist, dy as f32 / dist) } else { (0.0, 0.0) };
            v[0] = ux;
            v[1] = uy;
            v[2] = dist;
            if lay.heuristic_vector {
                let first = self.agent_guides[i] as usize * HEURISTIC_CHANNELS * plane;
                let own = (y + r) * pw + x + r;
                for a in 0..HEURISTIC_CHANNELS {
                    v[3 + a] = self.guides[first + a * plane + own];
                }
            }
            let base = lay.vector_base();
            if let Some(at) = lay.stopped_entry() {
                v[at] = 0.0;
            }
            v[base - 1] = if arrived[i] { 1.0 } else { 0.0 };
            let onehot = &mut v[base..];
            onehot.fill(0.0);
            if index == AgentIndex::OneHot {
                onehot[i] = 1.0;
            }
        }
        for i in 0..k {
            let padded = (self.ys[i] as usize + r) * pw + self.xs[i] as usize + r;
            self.occupant[padded] = NONE;
            self.agent_map[padded] = 0.0;
        }
        Ok(())
    }

    /// Sets the `stopped` entry of the vector inputs [`Observer::encode`]
    /// rendered (`stopped[i]`: agent `i`'s last move was stopped); nothing
    /// to do for a layout without it, so callers need not ask.
    pub fn encode_stopped(&self, stopped: &[bool], vectors: &mut [f32]) -> Result<(), ObsError> {
        let Some(at) = self.layout.stopped_entry() else { return Ok(()) };
        let len = self.layout.vector_len();
        if vectors.len() != stopped.len() * len {
            return Err(ObsError::Stopped { agents: vectors.len() / len, stopped: stopped.len() });
        }
        for (v, &s) in vectors.chunks_exact_mut(len).zip(stopped) {
            v[at] = if s { 1.0 } else { 0.0 };
        }
        Ok(())
    }

    /// Renders the global state (`STATE_CHANNELS * H * W` floats) into `out`.
    pub fn encode_state(&self, positions: &[Cell], goals: &[Cell], out: &mut [f32]) -> Result<(), ObsError> {
        let n = self.width * self.height;
        check_len("state", out.len(), STATE_CHANNELS * n)?;
        let r = self.layout.fov / 2;
        let (obst, rest) = out.split_at_mut(n);
        let (agents, goal_map) = rest.split_at_mut(n);
        for y in 0..self.height {
            let row = (y + r) * self.padded_width + r;
            obst[y * self.width..(y + 1) * self.width].copy_from_slice(&self.obstacles[row..row + self.width]);
        }
        agents.fill(0.0);
        goal_map.fill(0.0);
        for &p in positions {
            agents[p as usize] = 1.0;
        }
        for &g in goals {
            goal_map[g as usize] = 1.0;
        }
        Ok(())
    }
}

/// A window row is a few dozen bytes, and `copy_from_slice` of a length
/// unknown at compile time is a call to `memcpy`, which cost more than the
/// copy (measured: 11% of the step+obs benchmark). The default window side
/// gets a fixed-size copy the compiler inlines.
#[inline(always)]
fn copy_row(dst: &mut [f32], src: &[f32]) {
    const DEFAULT_FOV: usize = 11;
    match (<&mut [f32; DEFAULT_FOV]>::try_from(&mut *dst), <&[f32; DEFAULT_FOV]>::try_from(src)) {
        (Ok(d), Ok(s)) => *d = *s,
        _ => dst.copy_from_slice(src),
    }
}

fn check_len(what: &'static str, got: usize, expected: usize) -> Result<(), ObsError> {
    if got == expected { Ok(()) } else { Err(ObsError::Buffer { what, got, expected }) }
}

/// Window cell of offset `(dx, dy)` from the agent, projected onto the border
/// when it lies outside the window.
fn window_index(dx: i32, dy: i32, r: usize) -> usize {
    let (px, py) = project(dx, dy, r as i32);
    let fov = 2 * r + 1;
    (py + r as i32) as usize * fov + (px + r as i32) as usize
}

/// The offset itself inside the window, else its projection onto the border.
pub fn project(dx: i32, dy: i32, r: i32) -> (i32, i32) {
    let m = dx.abs().max(dy.abs());
    if m <= r {
        return (dx, dy);
    }
    // round(d * r / m), halves away from zero, in integers.
    let scale = |d: i32| d.signum() * ((2 * d.abs() * r + m) / (2 * m));
    (scale(dx), scale(dy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::world::WorldSpec;

    #[test]
    fn both_goal_channel_strategies_agree() {
        for seed in 0..20 {
            let spec = WorldSpec { width: 20, height: 17, density: 0.2, agents: 40 };
            let w = spec.generate(&mut Rng::new(seed)).unwrap();
            let layout = ObsLayout::new(11, 40);
            let mut obs = Observer::new(&w.grid, layout).unwrap();
            let k = w.num_agents();
            let mut out = [vec![0.0; k * layout.window_len()], vec![0.0; k * layout.window_len()]];
            let mut vec_out = [vec![0.0; k * layout.vector_len()], vec![0.0; k * layout.vector_len()]];
            for (n, limit) in [usize::MAX, 0].into_iter().enumerate() {
                let arrived: Vec<bool> = (0..k).map(|i| i % 3 == 0).collect();
                obs.encode_with(&w.starts, &w.goals, &arrived, AgentIndex::OneHot, &mut out[n], &mut vec_out[n], limit)
                    .unwrap();
            }
            assert_eq!(out[0], out[1], "seed {seed}");
            assert_eq!(vec_out[0], vec_out[1]);
        }
    }
}
