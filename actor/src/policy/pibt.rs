//! Priority Inheritance with Backtracking (Okumura et al., IJCAI 2019; AIJ
//! 2022), the classic fast rule-based MAPF planner, following the reference
//! implementation `pypibt` (Kei18) step for step:
//!
//! - Priorities start at `dist(start, goal) / |V|`; after each step an agent
//!   not on its goal gains 1, one on its goal drops to its fractional part.
//! - Agents decide in decreasing priority. An agent tries its current cell
//!   and its neighbours, shuffled (the tie-breaker) then stably sorted by
//!   distance to its goal; it takes the first cell nobody has reserved whose
//!   occupant is not moving into its own cell (no swaps), and an occupant
//!   still undecided must then find a cell itself (priority inheritance) or
//!   the candidate is dropped (backtracking).
//!
//! The resulting joint move is always free of vertex and edge conflicts, so
//! the environment executes it unchanged.

use cpl_common::{Action, Cell, Env, Rng};

use super::{DistanceTables, Policy};

const NONE: u32 = u32::MAX;

/// An agent's order of preference over its next cells: its current cell
/// and its free neighbours, most wanted first.
pub(crate) trait Preferences {
    /// Writes agent `i`'s candidates (its cell `here` among them) into
    /// `out` in order of preference and returns how many there are. Called
    /// when PIBT plans agent `i`, in priority order.
    fn order(&mut self, env: &Env, i: usize, here: Cell, out: &mut [Cell; 5]) -> usize;
}

/// PIBT's own order: shuffled (the tie-breaker), then stably sorted by
/// distance to the goal.
#[derive(Debug)]
pub(crate) struct DistanceOrder {
    pub(crate) dist: DistanceTables,
    pub(crate) rng: Rng,
}

impl Preferences for DistanceOrder {
    fn order(&mut self, env: &Env, i: usize, here: Cell, out: &mut [Cell; 5]) -> usize {
        let n = candidates(env, here, out);
        self.rng.shuffle(&mut out[..n]);
        let table = self.dist.table(i);
        out[..n].sort_by_key(|&c| table[c as usize]);
        n
    }
}

/// `here` and its free neighbours, in `Action::ALL` order; their count.
fn candidates(env: &Env, here: Cell, out: &mut [Cell; 5]) -> usize {
    out[0] = here;
    let mut n = 1;
    for c in env.grid().neighbours(here) {
        out[n] = c;
        n += 1;
    }
    n
}

/// PIBT's priority inheritance over any order of preference: priorities,
/// reservations and the recursive planning of one step.
#[derive(Debug, Default)]
pub(crate) struct Inheritance {
    priority: Vec<f64>,
    order: Vec<usize>,
    from: Vec<Cell>,
    to: Vec<Cell>,
    occupied_now: Vec<u32>,
    occupied_next: Vec<u32>,
}

impl Inheritance {
    /// Priorities start at `dist(start, goal) / |V|`.
    pub(crate) fn reset(&mut self, env: &Env, dist: &DistanceTables) {
        let cells = env.grid().num_cells();
        self.priority.clear();
        self.priority.extend(env.positions().iter().enumerate().map(|(i, &s)| dist.get(i, s) as f64 / cells as f64));
        self.size_for(env);
    }

    /// Plans one conflict-free joint step with `prefs` and writes it into
    /// `actions`; then updates the priorities (an agent not on its goal
    /// gains 1, one on its goal drops to its fractional part).
    pub(crate) fn step(&mut self, env: &Env, prefs: &mut dyn Preferences, actions: &mut [Action]) {
        let k = env.num_agents();
        self.begin(env.positions());
        self.order.clear();
        self.order.extend(0..k);
        let priority = &self.priority;
        // Stable: equal priorities keep index order, as Python's sorted does.
        self.order.sort_by(|&a, &b| priority[b].total_cmp(&priority[a]));
        for n in 0..k {
            let i = self.order[n];
            if self.to[i] == NONE {
                self.plan(env, prefs, i);
            }
        }
        let grid = env.grid();
        for (i, action) in actions.iter_mut().enumerate() {
            *action = Action::between(grid.xy(self.from[i]), grid.xy(self.to[i])).unwrap_or(Action::Stay);
            self.occupied_now[self.from[i] as usize] = NONE;
            self.occupied_next[self.to[i] as usize] = NONE;
            // The environment executes the conflict-free plan as is, so the
            // planned cell is where the agent will be.
            if self.to[i] != env.goals()[i] {
                self.priority[i] += 1.0;
            } else {
                self.priority[i] -= self.priority[i].floor();
            }
        }
    }

    /// LaCAM's configuration generator: the next configuration after
    /// `from` in which each agent of `fixed` goes to its given cell and the
    /// others decide by priority inheritance in `order`, written into
    /// `next`. False if the fixed moves collide with each other (two on one
    /// cell, or two swapping) or leave an agent nowhere to be (a fixed agent
    /// took its cell and it cannot move). Priorities are the caller's
    /// (`order`).
    pub(crate) fn generate(
        &mut self,
        env: &Env,
        from: &[Cell],
        order: &[u32],
        fixed: &[(u32, Cell)],
        prefs: &mut dyn Preferences,
        next: &mut Vec<Cell>,
    ) -> bool {
        self.begin(from);
        let mut ok = true;
        for &(i, v) in fixed {
            let j = self.occupied_now[v as usize];
            if self.occupied_next[v as usize] != NONE || (j != NONE && self.to[j as usize] == from[i as usize]) {
                ok = false;
                break;
            }
            self.to[i as usize] = v;
            self.occupied_next[v as usize] = i;
        }
        if ok {
            for &i in order {
                // Without constraints an agent that can go nowhere stays; here
                // a fixed agent may have taken its cell, and then it cannot.
                if self.to[i as usize] == NONE && !self.plan(env, prefs, i as usize) {
                    ok = false;
                    break;
                }
            }
        }
        for (&v, &u) in self.from.iter().zip(&self.to) {
            self.occupied_now[v as usize] = NONE;
            if u != NONE {
                self.occupied_next[u as usize] = NONE;
            }
        }
        next.clear();
        next.extend_from_slice(&self.to);
        ok
    }

    /// Starts planning one step from `from`: nobody has a next cell yet,
    /// and each agent stands on its cell.
    fn begin(&mut self, from: &[Cell]) {
        self.from.clear();
        self.from.extend_from_slice(from);
        self.to.clear();
        self.to.resize(from.len(), NONE);
        for (i, &v) in from.iter().enumerate() {
            self.occupied_now[v as usize] = i as u32;
        }
    }

    /// Sizes the cell maps for `env`'s grid, priorities left alone (LaCAM
    /// keeps its own per configuration).
    pub(crate) fn size_for(&mut self, env: &Env) {
        let cells = env.grid().num_cells();
        self.occupied_now.clear();
        self.occupied_now.resize(cells, NONE);
        self.occupied_next.clear();
        self.occupied_next.resize(cells, NONE);
    }

    /// funcPIBT: finds a next cell for agent `i`; false if it must stay
    /// (after which it has reserved its current cell).
    fn plan(&mut self, env: &Env, prefs: &mut dyn Preferences, i: usize) -> bool {
        let here = self.from[i];
        let mut candidates = [0 as Cell; 5];
        let n = prefs.order(env, i, here, &mut candidates);
        for &v in &candidates[..n] {
            if self.occupied_next[v as usize] != NONE {
                continue;
            }
            let j = self.occupied_now[v as usize];
            if j != NONE && self.to[j as usize] == here {
                continue; // j is moving into our cell: that would be a swap
            }
            self.to[i] = v;
            self.occupied_next[v as usize] = i as u32;
            if j != NONE && self.to[j as usize] == NONE && !self.plan(env, prefs, j as usize) {
                continue;
            }
            return true;
        }
        self.to[i] = here;
        self.occupied_next[here as usize] = i as u32;
        false
    }
}

#[derive(Debug)]
pub struct Pibt {
    prefs: DistanceOrder,
    core: Inheritance,
}

impl Default for Pibt {
    fn default() -> Self {
        Pibt { prefs: DistanceOrder { dist: DistanceTables::default(), rng: Rng::new(0) }, core: Inheritance::default() }
    }
}

impl Policy for Pibt {
    fn reset(&mut self, env: &Env, seed: u64) {
        self.prefs.dist.reset(env);
        self.prefs.rng = Rng::new(seed);
        self.core.reset(env, &self.prefs.dist);
    }

    fn act(&mut self, env: &Env, actions: &mut [Action]) {
        self.core.step(env, &mut self.prefs, actions);
    }
}
