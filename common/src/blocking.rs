//! Arrived agents in another agent's way: the blocking penalty of PRIMAL
//! (Sartoretti et al. 2019), not the CPL paper's; `train.blocking_penalty`.
//!
//! Under Table I an agent on its goal earns 0 by staying, and stepping aside
//! for another costs it moves and off-goal stays with nothing paid back (the
//! +20 is paid once), so individual rewards teach arrived agents to wall
//! others in. Most failed 8-agent worlds fail that way
//! (experiments/2026-12-23-arrived-agents-yield). This charges the wall.
//!
//! At a timestep, agent `a` standing on its own goal **blocks** agent `b`,
//! off its own goal and within `reach` cells of `a` (Chebyshev: inside `a`'s
//! observation window, so `a` can see `b`), when taking `a` away shortens
//! `b`'s shortest path to its goal by more than `slack` steps, or opens one,
//! in either of two worlds:
//!
//! - the obstacles and `a` alone (PRIMAL's test; two arrived agents in a row
//!   in one corridor each block);
//! - the obstacles and every agent on its goal (two side by side that close
//!   a corridor together each block).
//!
//! Agents off their goals are never obstacles: they will move.

use std::collections::VecDeque;

use crate::episode::Episode;
use crate::grid::{Cell, Grid, UNREACHABLE};

/// When an arrived agent counts as in another's way.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockingRule {
    /// Detour, in steps, that still does not count (PRIMAL: 10).
    pub slack: u32,
    /// Chebyshev distance within which a blocked agent counts.
    pub reach: u32,
}

/// Scratch for [`Blocking::counts`]; reused across episodes.
#[derive(Default)]
pub struct Blocking {
    to_goal: Vec<Vec<u32>>,
    avoid: Vec<bool>,
    dist: Vec<u32>,
    queue: VecDeque<Cell>,
    arrived: Vec<usize>,
}

impl Blocking {
    /// For each transition `t` and agent `i` (`T * k`, as `Episode::rewards`):
    /// how many agents `i` blocks at timestep `t + 1`, the state its step
    /// led to. The episode must be valid ([`Episode::validate`]).
    pub fn counts(&mut self, ep: &Episode, rule: BlockingRule) -> Vec<u32> {
        let k = ep.num_agents();
        let mut out = vec![0; ep.len() * k];
        if k < 2 {
            return out;
        }
        self.to_goal.resize_with(k, Vec::new);
        for (d, &g) in self.to_goal.iter_mut().zip(&ep.goals) {
            ep.grid.distances_into(g, d, &mut self.queue);
        }
        self.avoid.clear();
        self.avoid.resize(ep.grid.num_cells(), false);
        for s in 1..=ep.len() {
            let pos = ep.positions_at(s);
            self.arrived.clear();
            self.arrived.extend((0..k).filter(|&i| pos[i] == ep.goals[i]));
            if self.arrived.is_empty() || self.arrived.len() == k {
                continue;
            }
            let row = &mut out[(s - 1) * k..s * k];
            for &a in &self.arrived {
                self.avoid[pos[a] as usize] = true;
            }
            for b in (0..k).filter(|&b| pos[b] != ep.goals[b]) {
                let (from, to) = (pos[b], ep.goals[b]);
                let (bx, by) = ep.grid.xy(from);
                let near = |a: &usize| {
                    let (ax, ay) = ep.grid.xy(pos[*a]);
                    ax.abs_diff(bx).max(ay.abs_diff(by)) <= rule.reach
                };
                if !self.arrived.iter().any(near) {
                    continue;
                }
                let free = self.to_goal[b][from as usize];
                let walled = path_len(&ep.grid, &self.avoid, from, to, &mut self.dist, &mut self.queue);
                // Fewer obstacles never lengthen a path, so if every arrived
                // agent together costs `b` no more than the slack, no one does.
                if walled <= free.saturating_add(rule.slack) {
                    continue;
                }
                for i in 0..self.arrived.len() {
                    let a = self.arrived[i];
                    if !near(&a) {
                        continue;
                    }
                    // With every arrived agent but `a` as obstacles.
                    let c = pos[a] as usize;
                    self.avoid[c] = false;
                    let without = path_len(&ep.grid, &self.avoid, from, to, &mut self.dist, &mut self.queue);
                    self.avoid[c] = true;
                    let mut blocks = walled > without.saturating_add(rule.slack);
                    if !blocks {
                        // PRIMAL's test: `a` the only agent obstacle.
                        for &o in self.arrived.iter().filter(|&&o| o != a) {
                            self.avoid[pos[o] as usize] = false;
                        }
                        let alone = path_len(&ep.grid, &self.avoid, from, to, &mut self.dist, &mut self.queue);
                        blocks = alone > free.saturating_add(rule.slack);
                        for &o in &self.arrived {
                            self.avoid[pos[o] as usize] = true;
                        }
                    }
                    row[a] += blocks as u32;
                }
            }
            for &a in &self.arrived {
                self.avoid[pos[a] as usize] = false;
            }
        }
        out
    }
}

impl Episode {
    /// Subtracts `penalty` from each agent's individual reward of a step
    /// once per agent it blocks after that step ([`Blocking::counts`]);
    /// the team rewards are left as they are (they pay for a wall already,
    /// in the success it costs). Returns how many (step, agent) rewards
    /// changed. The episode must be valid ([`Episode::validate`]).
    pub fn charge_blocking(&mut self, penalty: f32, rule: BlockingRule, scratch: &mut Blocking) -> usize {
        let counts = scratch.counts(self, rule);
        let mut charged = 0;
        for (r, &n) in self.rewards.iter_mut().zip(&counts) {
            if n > 0 {
                *r -= penalty * n as f32;
                charged += 1;
            }
        }
        charged
    }
}

/// Shortest path length from `from` to `to` through free cells not in
/// `avoid` (`to` itself is never avoided), or `UNREACHABLE`.
fn path_len(grid: &Grid, avoid: &[bool], from: Cell, to: Cell, dist: &mut Vec<u32>, queue: &mut VecDeque<Cell>) -> u32 {
    if from == to {
        return 0;
    }
    dist.clear();
    dist.resize(avoid.len(), UNREACHABLE);
    queue.clear();
    dist[from as usize] = 0;
    queue.push_back(from);
    while let Some(c) = queue.pop_front() {
        let d = dist[c as usize] + 1;
        for n in grid.neighbours(c) {
            if n == to {
                return d;
            }
            if dist[n as usize] == UNREACHABLE && !avoid[n as usize] {
                dist[n as usize] = d;
                queue.push_back(n);
            }
        }
    }
    UNREACHABLE
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Action;

    /// An episode of one step, everyone staying at `pos`; goals `goals`.
    fn still(rows: &[&str], pos: &[(u32, u32)], goals: &[(u32, u32)]) -> Episode {
        let grid = Grid::from_ascii(rows);
        let cells = |v: &[(u32, u32)]| v.iter().map(|&(x, y)| grid.cell(x, y)).collect::<Vec<_>>();
        let (p, g) = (cells(pos), cells(goals));
        let k = p.len();
        let ep = Episode {
            weights_version: 0,
            stage: 2,
            grid: grid.clone(),
            goals: g,
            positions: [p.clone(), p].concat(),
            actions: vec![Action::Stay; k],
            rewards: vec![0.0; k],
            team_rewards: vec![0.0],
            success: false,
            lingered: false,
        };
        ep.validate().unwrap();
        ep
    }

    const RULE: BlockingRule = BlockingRule { slack: 2, reach: 5 };

    #[test]
    fn an_arrived_agent_in_a_corridor_blocks_the_one_behind_it() {
        // Agent 1 sits on its goal in the one corridor agent 0 must take.
        let ep = still(&["......", "@@@@.@", "......"], &[(0, 0), (4, 1)], &[(0, 2), (4, 1)]);
        assert_eq!(Blocking::default().counts(&ep, RULE), vec![0, 1]);
        // Out of reach it does not count.
        let far = BlockingRule { reach: 3, ..RULE };
        assert_eq!(Blocking::default().counts(&ep, far), vec![0, 0]);
    }

    #[test]
    fn a_detour_within_the_slack_is_no_block() {
        // Agent 1 closes the short corridor (x 1); the long one (x 4) costs agent 0 six more steps.
        let ep = still(&["......", "@.@@.@", "......"], &[(0, 0), (1, 1)], &[(0, 2), (1, 1)]);
        assert_eq!(Blocking::default().counts(&ep, BlockingRule { slack: 6, reach: 5 }), vec![0, 0]);
        assert_eq!(Blocking::default().counts(&ep, BlockingRule { slack: 5, reach: 5 }), vec![0, 1]);
    }

    #[test]
    fn two_side_by_side_that_close_a_corridor_both_block() {
        // Either alone leaves a detour of 2 (the slack); together they wall agent 0 in.
        let ep = still(&["......", "@@..@@", "......"], &[(0, 0), (2, 1), (3, 1)], &[(0, 2), (2, 1), (3, 1)]);
        assert_eq!(Blocking::default().counts(&ep, RULE), vec![0, 1, 1]);
    }

    #[test]
    fn two_in_a_row_in_one_corridor_both_block() {
        // The way round the bottom costs agent 0 four more steps with either
        // or both on the top row: taking one away frees nothing, but each
        // alone blocks.
        let ep = still(&[".....", ".@@@.", "....."], &[(0, 0), (1, 0), (3, 0)], &[(4, 0), (1, 0), (3, 0)]);
        assert_eq!(Blocking::default().counts(&ep, RULE), vec![0, 1, 1]);
    }

    #[test]
    fn agents_off_their_goals_block_no_one() {
        let ep = still(&["......", "@@@@.@", "......"], &[(0, 0), (4, 1)], &[(0, 2), (5, 0)]);
        assert_eq!(Blocking::default().counts(&ep, RULE), vec![0, 0]);
    }

    #[test]
    fn charging_subtracts_per_blocked_agent_from_individual_rewards_only() {
        let mut ep = still(&["......", "@@@@.@", "......"], &[(0, 0), (4, 1)], &[(0, 2), (4, 1)]);
        let changed = ep.charge_blocking(1.5, RULE, &mut Blocking::default());
        assert_eq!(changed, 1);
        assert_eq!(ep.rewards, vec![0.0, -1.5]);
        assert_eq!(ep.team_rewards, vec![0.0]);
        ep.validate().unwrap();
    }
}
