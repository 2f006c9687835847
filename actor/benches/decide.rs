//! Decision time per step: how long `Policy::act` takes for a whole team,
//! PIBT beside guided play (the network's Q-values inside PIBT) and the
//! greedy network, at 8 and at 64 agents, one thread.
//!
//! `RAYON_NUM_THREADS=1 cargo bench -p cpl-actor --bench decide`
//!
//! Each case plays the same 20 generated 20x20 worlds (10 % obstacles,
//! seed 5150) to their end or the 256-step cap and times every step; the
//! row gives the mean and the 99th percentile over all steps. At 8 agents
//! the network is `models/cpl-8`; at 64, where no shipped network drives
//! the team yet, a network of the same shape with random weights (the
//! time does not depend on the weights, only on the shape and the team).
//! Cases run one after another, twice, and the second pass is reported
//! (the first warms the caches and the allocator).

#[path = "../tests/support/networks.rs"]
mod networks;

use std::path::Path;
use std::time::Instant;

use cpl_actor::policy::{LearnedOptions, Policy, PolicySpec};
use cpl_common::{Action, Env, Instance, Rng, WorldSpec};

const WORLDS: usize = 20;
const STEPS: u32 = 256;

/// Microseconds of every `act` call over `worlds`.
fn step_times(policy: &mut dyn Policy, worlds: &[Instance]) -> Vec<f64> {
    let mut times = Vec::new();
    for (w, inst) in worlds.iter().enumerate() {
        let mut env = Env::new(inst, STEPS);
        policy.reset(&env, w as u64);
        let mut actions = vec![Action::Stay; env.num_agents()];
        while !env.is_done() {
            let start = Instant::now();
            policy.act(&env, &mut actions);
            times.push(start.elapsed().as_secs_f64() * 1e6);
            env.step(&actions);
        }
    }
    times
}

fn main() {
    let dir = std::env::temp_dir().join(format!("cpl-decide-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    println!("| agents | policy | steps | mean us | p99 us |");
    println!("|---|---|---|---|---|");
    let mut rows = Vec::new();
    for pass in 0..2 {
        rows.clear();
        for agents in [8usize, 64] {
            let mut rng = Rng::new(5150);
            let spec = WorldSpec { width: 20, height: 20, density: 0.1, agents };
            let worlds: Vec<Instance> = (0..WORLDS).map(|_| spec.generate(&mut rng).expect("a world")).collect();
            let net = if agents <= 8 { repo.join("models/cpl-8.safetensors") } else { networks::random_network(&dir, agents) };
            let specs = [PolicySpec::Pibt, PolicySpec::Guided(net.clone()), PolicySpec::Checkpoint(net)];
            for spec in specs {
                let mut policy = spec.build(LearnedOptions::default()).expect("a policy");
                let mut t = step_times(policy.as_mut(), &worlds);
                t.sort_by(f64::total_cmp);
                let mean = t.iter().sum::<f64>() / t.len() as f64;
                let p99 = t[(t.len() * 99 / 100).min(t.len() - 1)];
                let name = match &spec {
                    PolicySpec::Pibt => "pibt",
                    PolicySpec::Guided(_) => "guided (default order)",
                    _ => "greedy network",
                };
                rows.push(format!("| {agents} | {name} | {} | {mean:.1} | {p99:.1} |", t.len()));
            }
        }
        if pass == 1 {
            for r in &rows {
                println!("{r}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
