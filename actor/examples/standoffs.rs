//! Why greedy learned agents deadlock: their Q-values while another agent
//! keeps stopping them.
//!
//!     cargo run --release -p cpl-actor --example standoffs -- CHECKPOINT INSTANCES_DIR [AGENTS] [STREAK] [RULE]
//!
//! Runs the checkpoint greedily (as `cpl-actor eval` does, carried LSTM
//! state) on every instance of AGENTS agents (default 8) in INSTANCES_DIR,
//! with vertex conflicts settled by RULE (stop-all, the default, or
//! lowest-index: `cpl-actor eval --vertex-rule`).
//! A *standoff step* is a step at which an agent off its goal has been
//! stopped by another agent (`Outcome::Blocked`) on each of the last STREAK
//! steps (default 3). At each one it records:
//! - `margin`: the chosen action's Q minus the next best legal action's, so
//!   how far the greedy choice is from changing;
//! - `into_agent`: whether the chosen move aims at a cell another agent
//!   stands on now, and if so whether that agent is on its own goal
//!   (`blocker_home`);
//! - `closer`: whether the chosen move shortens the agent's shortest-path
//!   distance;
//! - `free_sidestep`: whether some other legal move leads to a cell no
//!   agent stands on;
//! - `fresh_same`: whether a second copy of the network, from a fresh LSTM
//!   state at every step, chooses the same.
//!
//! Prints one CSV row per standoff step on standard output, and one summary
//! per density on standard error.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, bail};
use cpl_actor::instances::{Filter, select};
use cpl_actor::policy::network::{NetworkDriver, greedy_legal};
use cpl_common::checkpoint::read_checkpoint;
use cpl_common::{Action, AgentIndex, Env, Outcome, VertexRule};

/// One agent at one standoff step.
struct Standoff {
    margin: f32,
    into_agent: bool,
    blocker_home: bool,
    closer: bool,
    free_sidestep: bool,
    fresh_same: bool,
}

#[derive(Default)]
struct Tally {
    episodes: usize,
    failed: usize,
    failed_with_standoff: usize,
    steps: Vec<Standoff>,
}

fn median(mut v: Vec<f32>) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

fn parse_arg(rest: &[String], i: usize, default: usize, what: &str) -> anyhow::Result<usize> {
    match rest.get(i) {
        Some(s) => s.parse().with_context(|| format!("{what} '{s}' is not a whole number")),
        None => Ok(default),
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [checkpoint, dir, rest @ ..] = args.as_slice() else {
        bail!("usage: standoffs CHECKPOINT INSTANCES_DIR [AGENTS] [STREAK] [RULE]");
    };
    let agents = parse_arg(rest, 0, 8, "AGENTS")?;
    let streak = parse_arg(rest, 1, 3, "STREAK")? as u32;
    let rule: VertexRule = match rest.get(2) {
        Some(s) => s.parse().map_err(|e: String| anyhow::anyhow!("RULE: {e}"))?,
        None => VertexRule::default(),
    };
    let (sidecar, bytes) = read_checkpoint(&PathBuf::from(checkpoint))?;
    let layout = sidecar.layout();
    let index = if sidecar.stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot };
    let mut carried = NetworkDriver::from_safetensors(&bytes, &sidecar.model, layout)?;
    let mut fresh = NetworkDriver::from_safetensors(&bytes, &sidecar.model, layout)?;
    fresh.set_lstm_reset(Some(1));
    let filter = Filter { agents: vec![agents], densities: Vec::new() };
    let selection = select(&PathBuf::from(dir), &filter, false)?;
    if selection.instances.is_empty() {
        bail!("{dir}: no instances of {agents} agents");
    }

    let mut tallies: BTreeMap<u64, Tally> = BTreeMap::new();
    println!("instance,density,t,agent,margin,into_agent,blocker_home,closer,free_sidestep,fresh_same");
    for loaded in &selection.instances {
        let mut env = Env::new(&loaded.instance, cpl_common::env::DEFAULT_MAX_STEPS).with_vertex_rule(rule);
        let k = env.num_agents();
        let dists: Vec<Vec<u32>> = env.goals().iter().map(|&g| env.grid().distances(g)).collect();
        carried.reset(&env)?;
        fresh.reset(&env)?;
        let mut blocked = vec![0u32; k];
        let mut actions = vec![Action::Stay; k];
        let mut found = Vec::new();
        while !env.is_done() {
            let q = carried.q_values(&env, index)?.to_vec();
            let q_fresh = fresh.q_values(&env, index)?.to_vec();
            let (pos, goals) = (env.positions(), env.goals());
            for i in 0..k {
                let legal = env.legal_actions(i);
                let qi = &q[i * Action::COUNT..(i + 1) * Action::COUNT];
                actions[i] = greedy_legal(qi, &legal);
                blocked[i] = if env.outcomes()[i] == Outcome::Blocked { blocked[i] + 1 } else { 0 };
                if blocked[i] < streak || pos[i] == goals[i] {
                    continue;
                }
                let chosen = actions[i];
                let next_best = Action::ALL
                    .into_iter()
                    .filter(|&a| legal[a.index()] && a != chosen)
                    .map(|a| qi[a.index()])
                    .fold(f32::NEG_INFINITY, f32::max);
                let target = env.grid().apply(pos[i], chosen);
                let occupant = target.and_then(|c| (0..k).find(|&j| j != i && pos[j] == c));
                let free = |a: Action| env.grid().apply(pos[i], a).is_some_and(|c| !pos.contains(&c));
                let d = &dists[i];
                let s = Standoff {
                    margin: qi[chosen.index()] - next_best,
                    into_agent: occupant.is_some(),
                    blocker_home: occupant.is_some_and(|j| pos[j] == goals[j]),
                    closer: target.is_some_and(|c| d[c as usize] < d[pos[i] as usize]),
                    free_sidestep: Action::ALL.into_iter().any(|a| a != chosen && a != Action::Stay && free(a)),
                    fresh_same: greedy_legal(&q_fresh[i * Action::COUNT..(i + 1) * Action::COUNT], &legal) == chosen,
                };
                println!(
                    "{},{},{},{i},{:.4},{},{},{},{},{}",
                    loaded.file.name,
                    loaded.file.density,
                    env.t(),
                    s.margin,
                    s.into_agent as u8,
                    s.blocker_home as u8,
                    s.closer as u8,
                    s.free_sidestep as u8,
                    s.fresh_same as u8
                );
                found.push(s);
            }
            env.step(&actions);
        }
        let t = tallies.entry((loaded.file.density * 100.0).round() as u64).or_default();
        t.episodes += 1;
        if !env.solved() {
            t.failed += 1;
            t.failed_with_standoff += !found.is_empty() as usize;
        }
        t.steps.extend(found);
    }
    eprintln!(
        "density,episodes,failed,failed_with_standoff,standoff_steps,median_margin,margin_under_0.1,\
         into_agent,into_home_agent,closer,free_sidestep,fresh_same"
    );
    for (d, t) in tallies {
        let n = t.steps.len().max(1) as f64;
        let share = |f: fn(&Standoff) -> bool| t.steps.iter().filter(|s| f(s)).count() as f64 / n;
        eprintln!(
            "{},{},{},{},{},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
            d as f64 / 100.0,
            t.episodes,
            t.failed,
            t.failed_with_standoff,
            t.steps.len(),
            median(t.steps.iter().map(|s| s.margin).collect()),
            share(|s| s.margin < 0.1),
            share(|s| s.into_agent),
            share(|s| s.blocker_home),
            share(|s| s.closer),
            share(|s| s.free_sidestep),
            share(|s| s.fresh_same),
        );
    }
    Ok(())
}
