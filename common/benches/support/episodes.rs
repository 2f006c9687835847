//! The long episode the transport and codec benches carry.

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::{Action, Env, Rng, WorldSpec};

/// A valid stage-2 episode of `agents` agents and exactly 256 steps of
/// random legal moves (redrawn in the unlikely case it solves the world).
pub fn long_episode(agents: usize, seed: u64) -> Episode {
    for attempt in 0.. {
        let mut rng = Rng::derive(seed, attempt);
        let spec = WorldSpec { width: 20, height: 20, density: 0.1, agents };
        let inst = spec.generate(&mut rng).expect("a 20x20 world");
        let mut env = Env::new(&inst, 256);
        let mut rec = EpisodeRecorder::new(&env, 0, 2);
        let mut actions = vec![Action::Stay; agents];
        while !env.is_done() {
            for (i, a) in actions.iter_mut().enumerate() {
                let legal = env.legal_actions(i);
                let choices: Vec<Action> = Action::ALL.iter().copied().filter(|a| legal[*a as usize]).collect();
                *a = choices[rng.below(choices.len() as u32) as usize];
            }
            let step = env.step(&actions);
            rec.record(&actions, &env, step.team_reward);
        }
        let ep = rec.finish(&env);
        if ep.len() == 256 && !ep.success {
            return ep;
        }
    }
    unreachable!()
}
