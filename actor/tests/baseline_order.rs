//! The rule-based baselines keep their order on fresh worlds: PIBT solves
//! at least as many as independent greedy, which solves at least as many as
//! random legal moves, in every (agents, density) cell. Worlds are written
//! as `cpl-actor generate` writes them and run through the eval harness.

use std::path::PathBuf;

use cpl_actor::eval::{EvalOptions, InstanceResult, evaluate};
use cpl_actor::generate::generate;
use cpl_actor::instances::{Filter, discover};
use cpl_actor::policy::PolicySpec;
use cpl_actor::summary::summarize;
use cpl_common::WorldSpec;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cpl-actor-baselines-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn pibt_beats_greedy_beats_random_in_every_cell() {
    let worlds = tmp("worlds");
    for (i, density) in [0.0, 0.2].into_iter().enumerate() {
        for agents in [1, 4, 10] {
            let spec = WorldSpec { width: 8, height: 8, density, agents };
            generate(&spec, 8, 500 + i as u64, &worlds).unwrap();
        }
    }
    let files = discover(&worlds, &Filter::default()).unwrap();
    assert_eq!(files.len(), 48);
    let sr = |policy: PolicySpec| -> Vec<(usize, f64, f64)> {
        let opts = EvalOptions {
            policy: policy.clone(),
            max_steps: 128,
            seed: 0,
            learned: Default::default(),
            progress: false,
            vertex_rule: Default::default(),
        };
        let results: Vec<InstanceResult> = evaluate(&files, &opts, &tmp(&policy.to_string())).unwrap();
        summarize(&results, None).iter().map(|c| (c.agents, c.density, c.means.sr)).collect()
    };
    let (pibt, greedy, random) = (sr(PolicySpec::Pibt), sr(PolicySpec::Greedy), sr(PolicySpec::Random));
    assert_eq!(pibt.len(), 6);
    for ((p, g), r) in pibt.iter().zip(&greedy).zip(&random) {
        assert_eq!((p.0, p.1), (g.0, g.1));
        assert_eq!((p.0, p.1), (r.0, r.1));
        let cell = format!("{} agents at density {}", p.0, p.1);
        assert!(p.2 >= g.2 && g.2 >= r.2, "{cell}: SR pibt {} greedy {} random {}", p.2, g.2, r.2);
    }
    // The order must mean something: over all cells each is clearly above
    // the next, and random solves some (one agent alone finds its goal).
    let total = |v: &[(usize, f64, f64)]| v.iter().map(|c| c.2).sum::<f64>();
    let (tp, tg, tr) = (total(&pibt), total(&greedy), total(&random));
    assert!(tp > tg && tg > tr && tr > 0.0, "summed SR: pibt {tp} greedy {tg} random {tr}");
}
