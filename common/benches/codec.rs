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

#[path = "support/episodes.rs"]
mod episodes;

use cpl_common::codec::{decode_episode, encode_episode, encoded_len};
use cpl_common::transport::{Envelope, Origin};
use episodes::long_episode;

const ROUNDS: usize = 31;
const REPS: usize = 200;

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
