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
//! ray from the agent to the goal: offset `(dx, dy)` with `m = max(|dx|, |dy|)
//! > r` is drawn at `(round(dx * r / m), round(dy * r / m))`, halves rounded away
//! from zero. Projection applies to channel 2 and channel 3 alike.
//!
//! The vector input is `[ux, uy, dist, index...]`: the unit vector from the
//! agent to its goal (`x` right, `y` down; zero on the goal), the Euclidean
//! distance to it in cells, and a one-hot agent index of width
//! `index_width` (all zeros in single-agent training).
//!
//! # Global state
//!
//! `STATE_CHANNELS x H x W`: obstacles, agent positions, goal positions.

use crate::grid::{Cell, Grid};

/// Channels of the agent window.
pub const OBS_CHANNELS: usize = 4;
/// Channels of the global state.
pub const STATE_CHANNELS: usize = 3;
/// Entries of the vector input before the one-hot index.
pub const VECTOR_BASE: usize = 3;

/// Shapes of the agent observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsLayout {
    /// Window side, odd.
    pub fov: usize,
    /// Width of the one-hot agent index.
    pub index_width: usize,
}

impl Default for ObsLayout {
    fn default() -> Self {
        ObsLayout { fov: 11, index_width: 8 }
    }
}

impl ObsLayout {
    /// Floats per agent window.
    pub fn window_len(&self) -> usize {
        OBS_CHANNELS * self.fov * self.fov
    }

    /// Floats per agent vector input.
    pub fn vector_len(&self) -> usize {
        VECTOR_BASE + self.index_width
    }

    pub fn validate(&self) -> Result<(), ObsError> {
        if self.fov % 2 == 0 || self.fov > 255 {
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
    #[error("{positions} positions but {goals} goals")]
    Agents { positions: usize, goals: usize },
}

const NONE: u32 = u32::MAX;

/// Renders observations for one grid. Holds the grid padded by the window
/// radius, so a window row is one copy; build one per grid and reuse it.
#[derive(Clone, Debug)]
pub struct Observer {
    layout: ObsLayout,
    width: usize,
    height: usize,
    padded_width: usize,
    /// 1.0 for obstacles and for the off-map border.
    obstacles: Vec<f32>,
    /// Agent id per padded cell during an `encode` call, `NONE` otherwise.
    occupant: Vec<u32>,
}

impl Observer {
    pub fn new(grid: &Grid, layout: ObsLayout) -> Result<Observer, ObsError> {
        layout.validate()?;
        let r = layout.fov / 2;
        let (w, h) = (grid.width() as usize, grid.height() as usize);
        let pw = w + 2 * r;
        let ph = h + 2 * r;
        let mut obstacles = vec![1.0f32; pw * ph];
        for y in 0..h {
            for x in 0..w {
                let blocked = grid.is_blocked((y * w + x) as Cell);
                obstacles[(y + r) * pw + x + r] = if blocked { 1.0 } else { 0.0 };
            }
        }
        Ok(Observer {
            layout,
            width: w,
            height: h,
            padded_width: pw,
            obstacles,
            occupant: vec![NONE; pw * ph],
        })
    }

    pub fn layout(&self) -> ObsLayout {
        self.layout
    }

    /// Renders every agent's window into `windows` (`k * window_len`) and
    /// vector input into `vectors` (`k * vector_len`).
    pub fn encode(
        &mut self,
        positions: &[Cell],
        goals: &[Cell],
        index: AgentIndex,
        windows: &mut [f32],
        vectors: &mut [f32],
    ) -> Result<(), ObsError> {
        let k = positions.len();
        let lay = self.layout;
        check_len("window", windows.len(), k * lay.window_len())?;
        check_len("vector", vectors.len(), k * lay.vector_len())?;
        if goals.len() != k {
            return Err(ObsError::Agents { positions: k, goals: goals.len() });
        }
        if index == AgentIndex::OneHot && k > lay.index_width {
            return Err(ObsError::IndexWidth { agents: k, width: lay.index_width });
        }
        let (fov, r, pw, w) = (lay.fov, lay.fov / 2, self.padded_width, self.width);
        let area = fov * fov;
        let xy = |c: Cell| ((c as usize % w) as i32, (c as usize / w) as i32);
        for (i, &p) in positions.iter().enumerate() {
            let (x, y) = xy(p);
            self.occupant[(y as usize + r) * pw + x as usize + r] = i as u32;
        }
        for (i, (&p, &g)) in positions.iter().zip(goals).enumerate() {
            let (x, y) = xy(p);
            let (x, y) = (x as usize, y as usize);
            let win = &mut windows[i * lay.window_len()..(i + 1) * lay.window_len()];
            let (obst, rest) = win.split_at_mut(area);
            let (agents, rest) = rest.split_at_mut(area);
            let (their_goals, own_goal) = rest.split_at_mut(area);
            // In padded coordinates the window's top-left cell is (x, y).
            for wy in 0..fov {
                let row = (y + wy) * pw + x;
                obst[wy * fov..(wy + 1) * fov].copy_from_slice(&self.obstacles[row..row + fov]);
            }
            agents.fill(0.0);
            their_goals.fill(0.0);
            own_goal.fill(0.0);
            for wy in 0..fov {
                let row = (y + wy) * pw + x;
                for (wx, &j) in self.occupant[row..row + fov].iter().enumerate() {
                    if j != NONE && j as usize != i {
                        agents[wy * fov + wx] = 1.0;
                        let (gx, gy) = xy(goals[j as usize]);
                        their_goals[window_index(gx - x as i32, gy - y as i32, r)] = 1.0;
                    }
                }
            }
            let (gx, gy) = xy(g);
            let (dx, dy) = (gx - x as i32, gy - y as i32);
            own_goal[window_index(dx, dy, r)] = 1.0;

            let v = &mut vectors[i * lay.vector_len()..(i + 1) * lay.vector_len()];
            let dist = ((dx * dx + dy * dy) as f32).sqrt();
            let (ux, uy) = if dist > 0.0 { (dx as f32 / dist, dy as f32 / dist) } else { (0.0, 0.0) };
            v[0] = ux;
            v[1] = uy;
            v[2] = dist;
            let onehot = &mut v[VECTOR_BASE..];
            onehot.fill(0.0);
            if index == AgentIndex::OneHot {
                onehot[i] = 1.0;
            }
        }
        for &p in positions {
            let (x, y) = xy(p);
            self.occupant[(y as usize + r) * pw + x as usize + r] = NONE;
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
