//! Environment throughput: `Env::step` plus rendering every agent's
//! observation, in agent-steps per second, one thread.
//!
//! Run with `cargo bench -p cpl-actor --bench env_step`. Each case runs in
//! rounds; the figure quoted is the median round, with the spread. Cases
//! are interleaved round by round so machine noise hits all of them alike:
//!
//! - `step+obs`: random actions (uniform over all five, read from a
//!   pre-drawn table), `Env::step`, `Observer::encode` for all agents: the
//!   actor's inner loop without the network;
//! - `step`: the same without rendering;
//! - `obs`: rendering alone, on a frozen state;
//! - `fill`: writing zeros over the same observation buffers, the memory
//!   traffic floor any renderer pays.

use std::hint::black_box;
use std::time::{Duration, Instant};

use cpl_common::{Action, AgentIndex, Env, Instance, ObsLayout, Observer, Rng, WorldSpec};

const ROUNDS: usize = 15;
const ROUND_TIME: Duration = Duration::from_millis(200);

struct Case {
    agents: usize,
    density: f64,
    worlds: Vec<Instance>,
}

struct Bench {
    env: Env,
    observer: Observer,
    windows: Vec<f32>,
    vectors: Vec<f32>,
    actions: Vec<Action>,
    action_table: Vec<Action>,
    cursor: usize,
    next_world: usize,
}

impl Bench {
    fn new(case: &Case) -> Bench {
        let layout = ObsLayout::new(11, case.agents);
        let env = Env::new(&case.worlds[0], 256);
        let observer = Observer::new(env.grid(), layout).unwrap();
        Bench {
            env,
            observer,
            windows: vec![0.0; case.agents * layout.window_len()],
            vectors: vec![0.0; case.agents * layout.vector_len()],
            actions: vec![Action::Stay; case.agents],
            action_table: {
                let mut rng = Rng::new(1);
                (0..65_536).map(|_| Action::ALL[rng.below(5) as usize]).collect()
            },
            cursor: 0,
            next_world: 1,
        }
    }

    fn step(&mut self, case: &Case) {
        // Uniform over all five actions, illegal ones included, as in
        // POGEMA's random-action benchmark; drawn from a pre-filled table so
        // the figure is the environment's, not the sampler's.
        let k = self.actions.len();
        let start = self.cursor;
        self.cursor = (self.cursor + k) % (self.action_table.len() - k);
        self.actions.copy_from_slice(&self.action_table[start..start + k]);
        if self.env.step(&self.actions).done {
            let w = &case.worlds[self.next_world % case.worlds.len()];
            self.next_world += 1;
            self.env.reset(w);
            self.observer.reset(self.env.grid());
        }
    }

    fn encode(&mut self) {
        self.observer
            .encode(self.env.positions(), self.env.goals(), self.env.arrived(), AgentIndex::OneHot, &mut self.windows, &mut self.vectors)
            .unwrap();
        black_box(&self.windows);
    }
}

/// Runs `f` (one step of `agents` agents) for about `ROUND_TIME`; returns
/// agent-steps per second.
fn round(agents: usize, mut f: impl FnMut()) -> f64 {
    let mut iters = 0u64;
    let start = Instant::now();
    while start.elapsed() < ROUND_TIME {
        for _ in 0..64 {
            f();
        }
        iters += 64;
    }
    (iters * agents as u64) as f64 / start.elapsed().as_secs_f64()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // `cargo bench` passes `--bench`; any other argument selects the cases
    // whose agent count it names (`-- 64`).
    let only: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let cases: Vec<Case> = [(8, 0.1), (64, 0.3)]
        .into_iter()
        .filter(|(agents, _)| only.is_empty() || only.contains(agents))
        .map(|(agents, density)| {
            let spec = WorldSpec { width: 20, height: 20, density, agents };
            let worlds = (0..32).map(|i| spec.generate(&mut Rng::derive(99, i)).unwrap()).collect();
            Case { agents, density, worlds }
        })
        .collect();
    println!("env_step: 20x20, fov 11, one thread, {ROUNDS} rounds of {ROUND_TIME:?}; agent-steps/s");
    println!("{:<22} {:>14} {:>14} {:>14}", "case", "median", "min", "max");
    for case in &cases {
        let names = ["step+obs", "step", "obs", "fill"];
        let mut results: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
        let mut b = Bench::new(case);
        for _ in 0..ROUNDS {
            results[0].push(round(case.agents, || {
                b.step(case);
                b.encode();
            }));
            results[1].push(round(case.agents, || b.step(case)));
            results[2].push(round(case.agents, || b.encode()));
            results[3].push(round(case.agents, || {
                b.windows.fill(black_box(0.0));
                b.vectors.fill(black_box(0.0));
                black_box(&b.windows);
            }));
        }
        for (name, r) in names.iter().zip(results.iter_mut()) {
            let (lo, hi) = (r.iter().cloned().fold(f64::MAX, f64::min), r.iter().cloned().fold(0.0, f64::max));
            let label = format!("{} ag d={} {name}", case.agents, case.density);
            println!("{label:<22} {:>14.0} {lo:>14.0} {hi:>14.0}", median(r));
        }
    }
}
