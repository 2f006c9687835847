//! Arrived agents that step aside: the acting rule of `cpl-actor eval
//! --yield-after` ([`super::LearnedOptions::yield_after`]) and of training's
//! `train.yield_after`. Not the paper's. An agent standing on its goal with
//! an agent off its own goal within `radius` grid steps, in each of its last
//! `after` steps, takes one uniformly random legal move (never `Stay`) and
//! counts afresh. It measures what agents walled in by arrived ones cost
//! (experiments/2026-12-23-arrived-agents-yield), and in training it lets
//! the learner see what a yield buys.

use cpl_common::{Action, Env, Rng};

use super::network::uniform;

/// The rule's per-agent counters for one episode.
#[derive(Clone, Debug)]
pub struct Yielder {
    after: u32,
    radius: u32,
    /// Per agent: steps running on its goal with an unfinished agent near.
    crowded: Vec<u32>,
}

impl Yielder {
    /// For a team of `agents`, fresh; `after` >= 1, `radius` in 1..=[`cpl_common::transport::MAX_YIELD_RADIUS`].
    pub fn new(after: u32, radius: u32, agents: usize) -> Yielder {
        Yielder { after, radius, crowded: vec![0; agents] }
    }

    /// Agent `i`'s move aside this step, if the rule fires for it; call once
    /// per agent per step, before the step. Draws from `rng` only when it
    /// fires, so a run where it never fires keeps its random stream.
    pub fn act(&mut self, env: &Env, i: usize, legal: &[bool; Action::COUNT], rng: &mut Rng) -> Option<Action> {
        self.crowded[i] = if near_unfinished(env, i, self.radius) { self.crowded[i] + 1 } else { 0 };
        if self.crowded[i] < self.after {
            return None;
        }
        self.crowded[i] = 0;
        uniform(rng, Action::ALL[1..].iter().copied().filter(|m| legal[m.index()]))
    }
}

/// Whether agent `i` stands on its goal with an agent that is off its own
/// goal within `radius` steps of grid distance (1: on one of its four
/// neighbouring cells), obstacles not counted.
fn near_unfinished(env: &Env, i: usize, radius: u32) -> bool {
    let (pos, goals, grid) = (env.positions(), env.goals(), env.grid());
    let (x, y) = grid.xy(pos[i]);
    pos[i] == goals[i]
        && (0..pos.len()).any(|j| {
            let (u, v) = grid.xy(pos[j]);
            j != i && pos[j] != goals[j] && x.abs_diff(u) + y.abs_diff(v) <= radius
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::Instance;
    use cpl_common::grid::Grid;

    fn env(starts: &[(u32, u32)], goals: &[(u32, u32)]) -> Env {
        Env::new(&Instance::from_xy(Grid::from_ascii(&["....", "..@.", "...."]), starts, goals), 16)
    }

    #[test]
    fn only_an_arrived_agent_near_an_unfinished_one_is_crowded() {
        // Agent 0 on its goal, agent 1 beside it and off its own.
        let e = env(&[(1, 1), (0, 1)], &[(1, 1), (3, 0)]);
        assert!(near_unfinished(&e, 0, 1));
        assert!(!near_unfinished(&e, 1, 1), "agent 1 is off its goal");
        // The neighbour stands on its own goal.
        let e = env(&[(1, 1), (0, 1)], &[(1, 1), (0, 1)]);
        assert!(!near_unfinished(&e, 0, 1));
        // Diagonal is two steps away, and so is an agent behind an obstacle.
        let e = env(&[(1, 1), (0, 0), (3, 1)], &[(1, 1), (3, 2), (0, 2)]);
        assert!(!near_unfinished(&e, 0, 1));
        assert!(near_unfinished(&e, 0, 2));
        let e = env(&[(1, 1), (3, 1)], &[(1, 1), (0, 2)]);
        assert!(!near_unfinished(&e, 0, 1) && near_unfinished(&e, 0, 2));
    }

    #[test]
    fn it_fires_after_that_many_crowded_steps_with_a_move_and_counts_afresh() {
        let e = env(&[(1, 1), (0, 1)], &[(1, 1), (3, 0)]);
        let (mut y, mut rng) = (Yielder::new(3, 1, 2), Rng::new(7));
        let legal = e.legal_actions(0);
        let fired: Vec<bool> = (0..7).map(|_| y.act(&e, 0, &legal, &mut rng).is_some()).collect();
        assert_eq!(fired, [false, false, true, false, false, true, false]);
        let mut y = Yielder::new(1, 1, 2);
        for _ in 0..20 {
            let m = y.act(&e, 0, &legal, &mut rng).unwrap();
            assert!(m != Action::Stay && legal[m.index()], "{m:?} is not a legal move");
        }
        assert_eq!(y.act(&e, 1, &e.legal_actions(1), &mut rng), None, "an unfinished agent never yields");
    }
}
