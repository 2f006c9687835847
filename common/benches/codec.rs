//! The episode codec's cost: encoding and decoding one episode of 8 and of
//! 64 agents, 256 steps (what every transport and the replay log pay per
//! episode), and the judge's replay of it through the rules.
//!
//! `cargo bench -p cpl-common --bench codec`
//!
//! Each row is the median of 31 timed rounds of 200 repetitions, after 3
//! warm-up rounds.

use std::hint::black_box;
use std::time::Instant;

use cpl_common::codec::{decode_episode, encode_episode, encoded_len};
use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::transport::{Envelope, Origin};
use cpl_common::{Action, Env, Rng, WorldSpec};

const ROUNDS: usize = 31;
const REPS: usize = 200;
const STEPS: u32 = 256;

/// A stage-2 episode of `agents` agents and 256 steps of random legal moves.
fn long_episode(agents: usize, seed: u64) -> Episode {
    for attempt in 0.. {
        let mut rng = Rng::derive(seed, attempt);
        let spec = WorldSpec { width: 20, height: 20, density: 0.1, agents };
        let inst = spec.generate(&mut rng).expect("a 20x20 world");
        let mut env = Env::new(&inst, STEPS);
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
        if ep.len() == STEPS as usize {
            return ep;
        }
    }
    unreachable!()
}

/// Median microseconds per call of `f` over [`ROUNDS`] rounds.
fn median_us(mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut t: Vec<f64> = (0..ROUNDS)
        .map(|_| {
            let start = Instant::now();
            for _ in 0..REPS {
                f();
            }
            start.elapsed().as_secs_f64() * 1e6 / REPS as f64
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[ROUNDS / 2]
}

fn main() {
    println!("| agents | bytes | encode us | envelope encode us | decode us | judge's rule replay us |");
    println!("|---|---|---|---|---|---|");
    for agents in [8, 64] {
        let ep = long_episode(agents, 7);
        let envelope = Envelope { origin: Origin { actor: 1, incarnation: 2, seq: 3 }, episode: ep.clone() };
        let mut buf = Vec::with_capacity(encoded_len(&ep));
        let encode = median_us(|| {
            buf.clear();
            encode_episode(black_box(&ep), &mut buf);
            black_box(&buf);
        });
        let mut ebuf = Vec::with_capacity(envelope.encoded_len());
        let envelope_encode = median_us(|| {
            ebuf.clear();
            black_box(&envelope).encode(&mut ebuf);
            black_box(&ebuf);
        });
        let decode = median_us(|| {
            black_box(decode_episode(black_box(&buf)).expect("decodes"));
        });
        let replay = median_us(|| {
            black_box(black_box(&ep).check_rules(Default::default()).expect("valid"));
        });
        println!("| {agents} | {} | {encode:.1} | {envelope_encode:.1} | {decode:.1} | {replay:.1} |", buf.len());
    }
}
