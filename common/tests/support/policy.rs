//! The test policy the episode and replay tests roll out with.

use cpl_common::grid::UNREACHABLE;
use cpl_common::{Action, Env, Rng};

/// Mostly greedy along shortest paths, sometimes random, always legal: it
/// solves some episodes and gets cut on others.
pub fn act(env: &Env, dist: &[Vec<u32>], greed: f64, rng: &mut Rng, actions: &mut [Action]) {
    for (i, a) in actions.iter_mut().enumerate() {
        let legal = env.legal_actions(i);
        let here = env.positions()[i];
        *a = if rng.unit_f64() < greed {
            let mut best = (UNREACHABLE, Action::Stay);
            for action in Action::ALL {
                if let Some(c) = env.grid().apply(here, action)
                    && dist[i][c as usize] < best.0
                {
                    best = (dist[i][c as usize], action);
                }
            }
            best.1
        } else {
            loop {
                let pick = Action::ALL[rng.below(5) as usize];
                if legal[pick.index()] {
                    break pick;
                }
            }
        };
    }
}
