//! MAPF instances and seeded random worlds.
//!
//! A random world follows the CPL paper (and PICO, whose test worlds it
//! evaluates on): every cell is an obstacle with probability `density`, and
//! the agents' starts and goals are drawn from one 4-connected free region
//! (the largest), so every agent can reach its goal alone. Starts are distinct,
//! goals are distinct, and no agent starts on its own goal.

use crate::grid::{Cell, Grid};
use crate::rng::Rng;

/// A grid with one start and one goal per agent.
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    pub grid: Grid,
    pub starts: Vec<Cell>,
    pub goals: Vec<Cell>,
}

impl Instance {
    /// An instance from `(x, y)` starts and goals; for tests and examples.
    /// Panics on coordinates outside the grid.
    pub fn from_xy(grid: Grid, starts: &[(u32, u32)], goals: &[(u32, u32)]) -> Instance {
        let cell = |&(x, y): &(u32, u32)| {
            assert!(x < grid.width() && y < grid.height(), "({x},{y}) is outside the grid");
            grid.cell(x, y)
        };
        let starts = starts.iter().map(cell).collect();
        let goals = goals.iter().map(cell).collect();
        Instance { grid, starts, goals }
    }

    pub fn num_agents(&self) -> usize {
        self.starts.len()
    }
}

/// What a random world looks like.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldSpec {
    pub width: u32,
    pub height: u32,
    /// Probability that a cell is an obstacle, in `[0, 1)`.
    pub density: f64,
    pub agents: usize,
}

/// Largest grid side accepted; keeps cell indices and buffers sane.
pub const MAX_SIDE: u32 = 1024;

/// How many obstacle layouts are tried before giving up on a spec whose free
/// region is too small for its agents.
const ATTEMPTS: u32 = 1000;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum WorldError {
    #[error("grid size {width}x{height} is out of range: each side must be 1..={MAX_SIDE}")]
    Size { width: u32, height: u32 },
    #[error("obstacle density {0} is out of range: expected a number in [0, 1)")]
    Density(f64),
    #[error("agent count {0} is out of range: expected at least 1")]
    NoAgents(usize),
    #[error(
        "no {width}x{height} world at density {density} had a free region with room for {agents} agents \
         in {ATTEMPTS} attempts; use fewer agents or a lower density"
    )]
    Crowded { width: u32, height: u32, density: f64, agents: usize },
}

impl WorldSpec {
    pub fn validate(&self) -> Result<(), WorldError> {
        let side_ok = |s: u32| (1..=MAX_SIDE).contains(&s);
        if !side_ok(self.width) || !side_ok(self.height) {
            return Err(WorldError::Size { width: self.width, height: self.height });
        }
        if !(0.0..1.0).contains(&self.density) {
            return Err(WorldError::Density(self.density));
        }
        if self.agents == 0 {
            return Err(WorldError::NoAgents(self.agents));
        }
        Ok(())
    }

    /// Draws a world. The same spec and generator state give the same world
    /// on every machine.
    pub fn generate(&self, rng: &mut Rng) -> Result<Instance, WorldError> {
        self.validate()?;
        let n = self.width as usize * self.height as usize;
        // Room for k distinct starts and k distinct goals with goal != start.
        let needed = self.agents as u32 + 1;
        for _ in 0..ATTEMPTS {
            let blocked: Vec<bool> = (0..n).map(|_| rng.unit_f64() < self.density).collect();
            let grid = Grid::new(self.width, self.height, blocked);
            let (labels, sizes) = grid.regions();
            // Largest region; the first one on ties, so the choice is deterministic.
            let Some((region, &size)) = sizes.iter().enumerate().rev().max_by_key(|(_, s)| **s) else {
                continue;
            };
            if size < needed {
                continue;
            }
            let mut cells: Vec<Cell> =
                (0..n as Cell).filter(|&c| labels[c as usize] == region as u32).collect();
            let (starts, goals) = place_agents(&mut cells, self.agents, rng);
            return Ok(Instance { grid, starts, goals });
        }
        Err(WorldError::Crowded {
            width: self.width,
            height: self.height,
            density: self.density,
            agents: self.agents,
        })
    }
}

/// Distinct starts, distinct goals, `goals[i] != starts[i]`, all from `cells`
/// (which must hold more than `k` cells).
fn place_agents(cells: &mut [Cell], k: usize, rng: &mut Rng) -> (Vec<Cell>, Vec<Cell>) {
    // Partial Fisher-Yates: the first k cells become the starts.
    for i in 0..k {
        let j = i + rng.below((cells.len() - i) as u32) as usize;
        cells.swap(i, j);
    }
    let starts = cells[..k].to_vec();
    let mut goals = Vec::with_capacity(k);
    let mut used = std::collections::HashSet::with_capacity(k);
    for &start in &starts {
        // At most k cells are excluded (earlier goals and this start), and
        // there are more than k cells, so this ends.
        loop {
            let c = cells[rng.below(cells.len() as u32) as usize];
            if c != start && !used.contains(&c) {
                used.insert(c);
                goals.push(c);
                break;
            }
        }
    }
    (starts, goals)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(density: f64, agents: usize) -> WorldSpec {
        WorldSpec { width: 20, height: 20, density, agents }
    }

    #[test]
    fn same_seed_same_world() {
        let a = spec(0.2, 16).generate(&mut Rng::new(5)).unwrap();
        let b = spec(0.2, 16).generate(&mut Rng::new(5)).unwrap();
        let c = spec(0.2, 16).generate(&mut Rng::new(6)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn pinned_world_fingerprint() {
        // A change to the generator (draw order, region choice, placement)
        // silently changes every world; pin one world exactly. The values
        // were observed, not derived: update them only on purpose.
        let w = spec(0.3, 4).generate(&mut Rng::new(2024)).unwrap();
        // FNV-1a over the obstacle mask, one byte (0 or 1) per cell.
        let fnv = w
            .grid
            .blocked_mask()
            .iter()
            .fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3));
        assert_eq!(w.grid.obstacle_count(), 123);
        assert_eq!(fnv, 0x4d7d_a477_6105_cc30);
        assert_eq!(w.starts, vec![384, 265, 31, 182]);
        assert_eq!(w.goals, vec![193, 14, 253, 266]);
    }

    #[test]
    fn placement_rules_hold() {
        for seed in 0..50 {
            for &(d, k) in &[(0.0, 64), (0.1, 32), (0.3, 64), (0.3, 8)] {
                let w = spec(d, k).generate(&mut Rng::new(seed)).unwrap();
                let (labels, _) = w.grid.regions();
                let region = labels[w.starts[0] as usize];
                let mut starts = w.starts.clone();
                let mut goals = w.goals.clone();
                for i in 0..k {
                    assert!(w.grid.is_free(w.starts[i]) && w.grid.is_free(w.goals[i]));
                    assert_ne!(w.starts[i], w.goals[i]);
                    assert_eq!(labels[w.starts[i] as usize], region);
                    assert_eq!(labels[w.goals[i] as usize], region);
                }
                starts.sort();
                starts.dedup();
                goals.sort();
                goals.dedup();
                assert_eq!((starts.len(), goals.len()), (k, k));
            }
        }
    }

    #[test]
    fn density_is_roughly_respected() {
        let mut total = 0.0;
        for seed in 0..100 {
            total += spec(0.2, 1).generate(&mut Rng::new(seed)).unwrap().grid.density();
        }
        let mean = total / 100.0;
        assert!((mean - 0.2).abs() < 0.01, "{mean}");
    }

    #[test]
    fn bad_specs_are_refused() {
        let mut r = Rng::new(0);
        assert_eq!(spec(1.0, 1).generate(&mut r), Err(WorldError::Density(1.0)));
        assert_eq!(spec(-0.1, 1).generate(&mut r), Err(WorldError::Density(-0.1)));
        assert_eq!(spec(0.1, 0).generate(&mut r), Err(WorldError::NoAgents(0)));
        let tiny = WorldSpec { width: 2, height: 2, density: 0.0, agents: 4 };
        assert!(matches!(tiny.generate(&mut r), Err(WorldError::Crowded { .. })));
        let zero = WorldSpec { width: 0, height: 5, density: 0.0, agents: 1 };
        assert!(matches!(zero.generate(&mut r), Err(WorldError::Size { .. })));
    }
}
