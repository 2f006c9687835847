//! Why a lone learned agent fails: its Q-values at the steps it moves away
//! from its goal.
//!
//!     cargo run --release -p cpl-actor --example q_gaps -- CHECKPOINT INSTANCES_DIR [TAIL]
//!
//! Runs the checkpoint greedily (as `cpl-actor eval` does, carried LSTM
//! state) on every one-agent instance in INSTANCES_DIR (`cpl-actor generate
//! --agents 1`). At every step it also asks a second copy of the network
//! for the Q-values from a fresh LSTM state at the same cell, so a wrong
//! move can be told apart as the memory's (the fresh state chooses right)
//! or the feed-forward path's (it chooses wrong too).
//!
//! A step is *wrong* when the agent is off its goal and the chosen move
//! does not shorten its shortest-path distance, though a legal move would.
//! Its *gap* is the chosen Q minus the best Q among the moves that get
//! closer; the *spread* is the highest legal Q minus the lowest.
//!
//! Prints, on standard output, one CSV row per step of the last TAIL steps
//! (default 60) of every failed episode:
//! `instance,density,t,dist,chosen,wrong,gap,spread,q_chosen,fresh_wrong,fresh_gap`;
//! on standard error, one summary per density and episode outcome, then the
//! failed tails' steps by shortest-path distance to the goal (buckets of 5):
//! how often the move is wrong, the median spread and the median chosen Q
//! (Table I's rewards with gamma 0.95 put a never-arriving agent's value at
//! -0.3 / 0.05 = -6).

use std::path::PathBuf;

use anyhow::{Context, bail};
use cpl_actor::instances::{Filter, select};
use cpl_actor::policy::network::{NetworkDriver, greedy_legal};
use cpl_common::checkpoint::read_checkpoint;
use cpl_common::{Action, AgentIndex, Env};

/// One step of one episode, seen from the agent.
struct StepView {
    t: u32,
    dist: u32,
    chosen: Action,
    wrong: bool,
    gap: f32,
    spread: f32,
    q_chosen: f32,
    fresh_wrong: bool,
    fresh_gap: f32,
}

#[derive(Default)]
struct Tally {
    episodes: usize,
    steps: usize,
    wrong: usize,
    fresh_wrong_when_wrong: usize,
    gaps: Vec<f32>,
    spreads: Vec<f32>,
}

impl Tally {
    fn add(&mut self, steps: &[StepView]) {
        self.episodes += 1;
        for s in steps {
            self.steps += 1;
            self.spreads.push(s.spread);
            if s.wrong {
                self.wrong += 1;
                self.gaps.push(s.gap);
                self.fresh_wrong_when_wrong += s.fresh_wrong as usize;
            }
        }
    }
}

fn median(v: &mut [f32]) -> f32 {
    if v.is_empty() {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// The best Q among the legal moves that shorten the distance, if any.
fn best_closer(q: &[f32], legal: &[bool; Action::COUNT], closer: &[bool; Action::COUNT]) -> Option<f32> {
    (0..Action::COUNT).filter(|&a| legal[a] && closer[a]).map(|a| q[a]).reduce(f32::max)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [checkpoint, dir, rest @ ..] = args.as_slice() else {
        bail!("usage: q_gaps CHECKPOINT INSTANCES_DIR [TAIL]");
    };
    let tail: usize = match rest.first() {
        Some(t) => t.parse().with_context(|| format!("TAIL '{t}' is not a step count"))?,
        None => 60,
    };
    let (sidecar, bytes) = read_checkpoint(&PathBuf::from(checkpoint))?;
    let layout = sidecar.layout();
    let index = if sidecar.stage == 1 { AgentIndex::Zeros } else { AgentIndex::OneHot };
    let mut carried = NetworkDriver::from_safetensors(&bytes, &sidecar.model, layout)?;
    // The driver's own LSTM reset, at every step: each step's Q-values come
    // from a fresh state, with the episode's observer kept.
    let mut fresh = NetworkDriver::from_safetensors(&bytes, &sidecar.model, layout)?;
    fresh.set_lstm_reset(Some(1));
    let filter = Filter { agents: vec![1], densities: Vec::new() };
    let selection = select(&PathBuf::from(dir), &filter, false)?;

    let mut tallies: std::collections::BTreeMap<(u64, bool), Tally> = Default::default();
    let mut by_distance: std::collections::BTreeMap<u32, Vec<(bool, f32, f32)>> = Default::default();
    println!("instance,density,t,dist,chosen,wrong,gap,spread,q_chosen,fresh_wrong,fresh_gap");
    for loaded in &selection.instances {
        let mut env = Env::new(&loaded.instance, cpl_common::env::DEFAULT_MAX_STEPS);
        let goal = env.goals()[0];
        let dist = env.grid().distances(goal);
        carried.reset(&env)?;
        fresh.reset(&env)?;
        let mut steps = Vec::new();
        while !env.is_done() {
            let here = env.positions()[0];
            let legal = env.legal_actions(0);
            let mut closer = [false; Action::COUNT];
            for a in Action::ALL {
                closer[a.index()] = env.grid().apply(here, a).is_some_and(|c| dist[c as usize] < dist[here as usize]);
            }
            let q = carried.q_values(&env, index)?.to_vec();
            let q_fresh = fresh.q_values(&env, index)?;
            let chosen = greedy_legal(&q, &legal);
            let fresh_choice = greedy_legal(q_fresh, &legal);
            let best = best_closer(&q, &legal, &closer);
            // Off the goal, with a legal move that gets closer.
            let can_close = here != goal && best.is_some();
            let legal_q = || (0..Action::COUNT).filter(|&a| legal[a]).map(|a| q[a]);
            steps.push(StepView {
                t: env.t(),
                dist: dist[here as usize],
                chosen,
                wrong: can_close && !closer[chosen.index()],
                gap: best.map_or(0.0, |b| q[chosen.index()] - b),
                spread: legal_q().fold(f32::MIN, f32::max) - legal_q().fold(f32::MAX, f32::min),
                q_chosen: q[chosen.index()],
                fresh_wrong: can_close && !closer[fresh_choice.index()],
                fresh_gap: best_closer(q_fresh, &legal, &closer).map_or(0.0, |b| q_fresh[fresh_choice.index()] - b),
            });
            env.step(&[chosen]);
        }
        let solved = env.solved();
        let name = &loaded.file.name;
        let density = loaded.file.density;
        let last = &steps[steps.len().saturating_sub(tail)..];
        if !solved {
            for s in last {
                by_distance.entry((s.dist / 5 * 5).min(35)).or_default().push((s.wrong, s.spread, s.q_chosen));
                println!(
                    "{name},{density},{},{},{:?},{},{:.4},{:.4},{:.4},{},{:.4}",
                    s.t, s.dist, s.chosen, s.wrong as u8, s.gap, s.spread, s.q_chosen, s.fresh_wrong as u8, s.fresh_gap
                );
            }
        }
        let key = ((density * 100.0).round() as u64, solved);
        tallies.entry(key).or_default().add(if solved { &steps } else { last });
    }
    eprintln!("density,outcome,episodes,steps,wrong_share,median_gap_when_wrong,fresh_also_wrong_share,median_spread");
    for ((d, solved), mut t) in tallies {
        let outcome = if solved { "solved(all steps)" } else { "failed(tail)" };
        eprintln!(
            "{},{outcome},{},{},{:.3},{:.4},{:.3},{:.4}",
            d as f64 / 100.0,
            t.episodes,
            t.steps,
            t.wrong as f64 / t.steps.max(1) as f64,
            median(&mut t.gaps),
            t.fresh_wrong_when_wrong as f64 / t.wrong.max(1) as f64,
            median(&mut t.spreads),
        );
    }
    eprintln!("failed tails by distance: dist_from,steps,wrong_share,median_spread,median_q_chosen");
    for (from, steps) in by_distance {
        let wrong = steps.iter().filter(|s| s.0).count();
        let mut spreads: Vec<f32> = steps.iter().map(|s| s.1).collect();
        let mut qs: Vec<f32> = steps.iter().map(|s| s.2).collect();
        eprintln!(
            "{from},{},{:.3},{:.4},{:.3}",
            steps.len(),
            wrong as f64 / steps.len() as f64,
            median(&mut spreads),
            median(&mut qs)
        );
    }
    Ok(())
}
