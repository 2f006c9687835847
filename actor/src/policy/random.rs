//! Uniformly random legal actions: the floor every other policy must beat.

use cpl_common::{Action, Env, Rng};

use super::Policy;

#[derive(Debug)]
pub struct RandomLegal {
    rng: Rng,
}

impl Default for RandomLegal {
    fn default() -> Self {
        RandomLegal { rng: Rng::new(0) }
    }
}

impl Policy for RandomLegal {
    fn reset(&mut self, _env: &Env, seed: u64) {
        self.rng = Rng::new(seed);
    }

    fn act(&mut self, env: &Env, actions: &mut [Action]) {
        for (i, a) in actions.iter_mut().enumerate() {
            let legal = env.legal_actions(i);
            let count = legal.iter().filter(|&&l| l).count() as u32;
            let pick = self.rng.below(count) as usize;
            *a = Action::ALL.into_iter().zip(legal).filter(|(_, l)| *l).nth(pick).map_or(Action::Stay, |(a, _)| a);
        }
    }
}
