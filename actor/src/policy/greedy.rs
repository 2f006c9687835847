//! Each agent steps along its own shortest path and ignores the others:
//! the "independent planning" baseline. Ties between equally short next
//! cells are broken at random, which lets a blocked agent try another of
//! its shortest paths.

use cpl_common::{Action, Env, Rng};

use super::{DistanceTables, Policy};

#[derive(Debug)]
pub struct Greedy {
    dist: DistanceTables,
    rng: Rng,
}

impl Default for Greedy {
    fn default() -> Self {
        Greedy { dist: DistanceTables::default(), rng: Rng::new(0) }
    }
}

impl Policy for Greedy {
    fn reset(&mut self, env: &Env, seed: u64) {
        self.dist.reset(env);
        self.rng = Rng::new(seed);
    }

    fn act(&mut self, env: &Env, actions: &mut [Action]) {
        let grid = env.grid();
        for (i, (a, &here)) in actions.iter_mut().zip(env.positions()).enumerate() {
            let table = self.dist.table(i);
            let mut best = Action::Stay;
            let mut best_d = table[here as usize];
            let mut ties = 0;
            for action in Action::ALL {
                let Some(c) = grid.apply(here, action) else { continue };
                let d = table[c as usize];
                if d < best_d {
                    best_d = d;
                    best = action;
                    ties = 1;
                } else if d == best_d && action != Action::Stay && best != Action::Stay {
                    // Reservoir sampling over the equally good moves.
                    ties += 1;
                    if self.rng.below(ties) == 0 {
                        best = action;
                    }
                }
            }
            *a = best;
        }
    }
}
