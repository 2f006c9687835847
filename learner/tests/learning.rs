//! Learning, not just running: short CI-sized trainings on small worlds,
//! each evaluated greedily on fresh worlds by the harness, against the same
//! network untrained. Budgets are in episodes, so a slow machine takes
//! longer but trains as much.

use std::path::{Path, PathBuf};

use cpl_actor::eval::{EvalOptions, evaluate};
use cpl_actor::generate::generate;
use cpl_actor::instances::{Filter, discover};
use cpl_actor::policy::PolicySpec;
use cpl_common::{MetricMeans, WorldSpec};
use cpl_learner::config::TrainConfig;
use cpl_common::transport::Shutdown;
use cpl_learner::train::{TrainOptions, stage_snapshot_path, train};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cpl-learning-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Small worlds, a small batch, a fast update-to-data ratio.
fn small(out: &Path, agents: usize) -> TrainConfig {
    cpl_common::nets::single_threaded_candle_pool();
    let mut c = TrainConfig::default();
    c.env.size = 10;
    c.env.density_min = 0.0;
    c.env.density_max = 0.2;
    c.env.agents = agents;
    c.env.max_steps = 40;
    c.replay.capacity = 2000;
    c.replay.batch = 16;
    c.replay.seq_len = 8;
    c.replay.burn_in = 4;
    c.replay.warmup_steps = 300;
    c.train.updates_per_step = 0.1;
    c.train.target_update_every = 100;
    c.train.lr = 1e-3;
    c.train.epsilon = 0.05;
    c.train.epsilon_start = 0.5;
    c.train.epsilon_anneal_episodes = 150;
    c.run.out_dir = out.to_path_buf();
    c.run.checkpoint_every = 10_000;
    c.run.time_limit_secs = 0;
    // Repeatable: the same seed gives the same run.
    c.run.lockstep = true;
    c
}

/// The network exactly as initialised: a run that stops before updating.
fn untrained(mut c: TrainConfig, stage: u8) -> PathBuf {
    c.replay.warmup_steps = usize::MAX / 2;
    // Stage 2's untrained self is the stage-3 start (same one-hot index):
    // a run that starts in stage 3 and stops after one episode.
    c.curriculum.start_stage = if stage == 1 { 1 } else { 3 };
    c.curriculum.last_stage = c.curriculum.start_stage;
    c.curriculum.stage1_episodes = 1;
    c.curriculum.stage3_episodes = 1;
    train(c, &TrainOptions::default(), Shutdown::new()).unwrap().checkpoint
}

/// The metrics of a checkpoint on `worlds`, greedy (`epsilon` 0) or not.
fn evaluate_on(checkpoint: &Path, worlds: &Path, out: &Path, max_steps: u32, epsilon: f64) -> MetricMeans {
    let files = discover(worlds, &Filter::default()).unwrap();
    let opts = EvalOptions {
        policy: PolicySpec::Checkpoint(checkpoint.to_path_buf()),
        max_steps,
        seed: 0,
        learned: cpl_actor::policy::LearnedOptions { epsilon, ..Default::default() },
        progress: false,
        vertex_rule: Default::default(),
    };
    let results = evaluate(&files, &opts, out).unwrap();
    MetricMeans::of(results.iter().map(|r| &r.metrics))
}

fn fresh_worlds(name: &str, agents: usize) -> PathBuf {
    let d = dir(name);
    let spec = WorldSpec { width: 10, height: 10, density: 0.1, agents };
    // A seed no actor uses: these worlds were never trained on.
    generate(&spec, 100, 0xE7A1, &d).unwrap();
    d
}

/// Stage 1 for 600 episodes, acted as `acting` says; the same bar either
/// way.
fn stage_one_learns(name: &str, acting: impl FnOnce(&mut TrainConfig)) {
    let out = dir(name);
    let mut cfg = small(&out, 2);
    cfg.curriculum.stage1_episodes = 600;
    cfg.curriculum.last_stage = 1;
    acting(&mut cfg);
    let base = untrained(small(&dir(&format!("{name}-untrained")), 2), 1);
    let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
    assert!(summary.progress.updates > 500, "{summary:?}");
    let worlds = fresh_worlds(&format!("{name}-worlds"), 1);
    let before = evaluate_on(&base, &worlds, &dir(&format!("{name}-eval-before")), 40, 0.0);
    let after = evaluate_on(&summary.checkpoint, &worlds, &dir(&format!("{name}-eval-after")), 40, 0.0);
    eprintln!("{name}, greedy SR on 100 fresh 10x10 worlds: untrained {:.0} %, trained {:.0} %", before.sr, after.sr);
    assert!(after.sr >= 75.0, "trained stage 1 solves only {:.0} % (untrained {:.0} %)", after.sr, before.sr);
    assert!(after.sr >= before.sr + 30.0, "untrained {:.0} %, trained {:.0} %", before.sr, after.sr);
}

#[test]
fn stage_one_learns_single_agent_path_finding() {
    stage_one_learns("stage1", |_| {});
}

/// The same stage 1 through the product's own path: two `cpl-actor run`
/// processes over iceoryx2, the replay log, the ingest's queue. Not
/// repeatable like lock-step, so only the bar is the same.
#[test]
fn stage_one_learns_the_same_through_two_actor_processes_over_shm() {
    stage_one_learns("stage1-shm", |c| {
        c.run.lockstep = false;
        c.run.actors = 2;
        c.transport.kind = cpl_learner::config::TransportChoice::Shm;
        c.transport.name = format!("t{}-stage1-shm", std::process::id());
        c.transport.grpc_addr = "127.0.0.1:0".into();
    });
}

/// `evaluate_on` for the seeded learning tests, printing the figures that
/// docs/learning.md quotes.
fn evaluate_logged(name: &str, seed: u64, label: &str, ckpt: &Path, worlds: &Path, max_steps: u32, eps: f64) -> MetricMeans {
    let m = evaluate_on(ckpt, worlds, &dir(&format!("{name}-eval-{label}-{eps}")), max_steps, eps);
    let (sr, ms, ca) = (m.sr, m.ms, m.ca);
    eprintln!("seed {seed}, 100 fresh worlds, {label}, epsilon {eps}: SR {sr:.0} %, MS {ms:.1}, CA {ca:.1}");
    m
}

/// configs/small-3.toml, the curriculum on 3 agents and 10x10 worlds (the
/// file the stage-3 proxy of docs/learning.md runs), with train seed
/// `seed`, ending after stage 2, in lock-step so the run repeats.
fn small_stages_one_and_two(name: &str, seed: u64) -> TrainConfig {
    cpl_common::nets::single_threaded_candle_pool();
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/small-3.toml");
    let mut cfg = TrainConfig::load(&file).unwrap();
    cfg.run.out_dir = dir(name);
    cfg.train.seed = seed;
    cfg.curriculum.last_stage = 2;
    cfg
}

/// Stage 2 must beat the network it starts from, stage 1's, on the same
/// fresh worlds: SR by 10 points, greedy and at the paper's acting epsilon
/// 0.05, and collide at most 0.8 times as often greedy (the multi-agent
/// skill stage 1 cannot have). The figures behind the bar, per seed, are
/// in docs/learning.md ("Learning tests").
fn stage_two_beats_stage_one(seed: u64) {
    let name = format!("stage2-seed{seed}");
    let cfg = small_stages_one_and_two(&name, seed);
    let (out, max_steps) = (cfg.run.out_dir.clone(), cfg.env.max_steps);
    let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
    assert_eq!(summary.stage, 2, "{summary:?}");
    let worlds = fresh_worlds(&format!("{name}-worlds"), 3);
    let eval = |label: &str, ckpt: &Path, eps: f64| evaluate_logged(&name, seed, label, ckpt, &worlds, max_steps, eps);
    let [(greedy1, greedy2), _] = [0.0, 0.05].map(|eps| {
        let stage1 = eval("stage 1", &stage_snapshot_path(&out, 1), eps);
        let stage2 = eval("stage 2", &summary.checkpoint, eps);
        let (sr1, sr2) = (stage1.sr, stage2.sr);
        assert!(sr2 >= sr1 + 10.0, "epsilon {eps}: stage 1's network {sr1:.0} %, after stage 2 {sr2:.0} %");
        (stage1, stage2)
    });
    let (ca1, ca2) = (greedy1.ca, greedy2.ca);
    assert!(ca2 <= 0.8 * ca1, "greedy collisions per episode: stage 1's network {ca1:.1}, after stage 2 {ca2:.1}");
}

#[test]
fn stage_two_beats_stage_one_seed_1() {
    stage_two_beats_stage_one(1);
}

#[test]
fn stage_two_beats_stage_one_seed_3() {
    stage_two_beats_stage_one(3);
}

/// Stage 3 must beat the network it starts from, stage 2's, on the same
/// fresh worlds: greedy SR by 10 points, and no worse at epsilon 0.05.
/// `configs/small-3.toml` with dueling heads and the shipped config's
/// stage-3 levers (`team_reward_arrivals`, `individual_td_weight = 1`), 300
/// stage-3 episodes after 600 of stage 2. What it guards is that QMIX over
/// the team reward builds on stage 2 instead of undoing it (as the paper's
/// sparse team reward did here). It does not show that QMIX beats stage 2
/// trained on for as long: on this proxy that does as well. Nor does it
/// hold on every seed: on train seed 3, whose stage 2 ends at 71 % greedy,
/// stage 3 holds it (70 %) and misses the bar; seed 2's stage 2 ends at 49
/// % (docs/learning.md, "Learning tests").
fn stage_three_beats_stage_two(seed: u64) {
    let name = format!("stage3-seed{seed}");
    let mut cfg = small_stages_one_and_two(&name, seed);
    cfg.model.dueling = true;
    cfg.train.team_reward_arrivals = true;
    cfg.train.individual_td_weight = 1.0;
    cfg.curriculum.last_stage = 3;
    let (out, max_steps) = (cfg.run.out_dir.clone(), cfg.env.max_steps);
    let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
    assert_eq!(summary.stage, 3, "{summary:?}");
    let worlds = fresh_worlds(&format!("{name}-worlds"), 3);
    for eps in [0.0, 0.05] {
        let [sr2, sr3] = [("stage 2", stage_snapshot_path(&out, 2)), ("stage 3", summary.checkpoint.clone())]
            .map(|(label, ckpt)| evaluate_logged(&name, seed, label, &ckpt, &worlds, max_steps, eps).sr);
        let margin = if eps == 0.0 { 10.0 } else { 0.0 };
        assert!(sr3 >= sr2 + margin, "epsilon {eps}: stage 2's network {sr2:.0} %, after stage 3 {sr3:.0} %");
    }
}

#[test]
fn stage_three_beats_stage_two_seed_2() {
    stage_three_beats_stage_two(2);
}

/// The agent-count curriculum (`curriculum.init_from`): a 12-agent stage 2
/// of 150 episodes on 12x12 worlds, started from the shipped 8-agent
/// network (its one-hot index widened), beats the same run started from a
/// fresh 8-agent network widened the same way, on the same fresh worlds:
/// greedy SR by 20 points. Everything but the start is configs/cpl-8.toml's
/// network and inputs, so the shipped model fits.
fn a_larger_team_learns_from_a_smaller_teams_network(seed: u64) {
    cpl_common::nets::single_threaded_candle_pool();
    let name = format!("transfer-seed{seed}");
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/cpl-8.toml");
    let base = TrainConfig::load(&file).unwrap();
    let shrink = |c: &mut TrainConfig, out: PathBuf| {
        (c.env.size, c.env.density_max, c.env.max_steps) = (12, 0.2, 48);
        (c.replay.capacity, c.replay.warmup_steps) = (1000, 400);
        c.train.updates_per_step = 0.05;
        (c.train.epsilon_start, c.train.epsilon_anneal_episodes) = (c.train.epsilon, 0);
        c.train.seed = seed;
        c.run = cpl_learner::config::RunConfig { out_dir: out, checkpoint_every: 10_000, time_limit_secs: 0, final_eval_worlds: 0, lockstep: true, actors: 1 };
    };
    // The fresh 8-agent network: a non-cpl run that stops after one episode, before any update.
    let mut fresh = base.clone();
    shrink(&mut fresh, dir(&format!("{name}-fresh-net")));
    (fresh.curriculum.start_stage, fresh.curriculum.stage3_episodes) = (3, 1);
    fresh.replay.warmup_steps = usize::MAX / 2;
    let fresh = train(fresh, &TrainOptions::default(), Shutdown::new()).unwrap().checkpoint;
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/cpl-8.safetensors");
    let worlds = dir(&format!("{name}-worlds"));
    let spec = WorldSpec { width: 12, height: 12, density: 0.1, agents: 12 };
    generate(&spec, 100, 0x7A5F, &worlds).unwrap();
    let [from_shipped, from_fresh] = [("shipped", shipped), ("fresh", fresh)].map(|(label, init)| {
        let mut cfg = base.clone();
        shrink(&mut cfg, dir(&format!("{name}-{label}")));
        cfg.env.agents = 12;
        cfg.curriculum.start_stage = 2;
        cfg.curriculum.init_from = Some(init);
        (cfg.curriculum.stage2_episodes, cfg.curriculum.last_stage) = (150, 2);
        let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
        assert!(summary.progress.updates > 100, "{label}: {summary:?}");
        evaluate_logged(&name, seed, &format!("12 agents from the {label} 8-agent network"), &summary.checkpoint, &worlds, 48, 0.0).sr
    });
    assert!(
        from_shipped >= from_fresh + 20.0,
        "12-agent stage 2 from the shipped 8-agent network {from_shipped:.0} %, from a fresh one {from_fresh:.0} %"
    );
}

#[test]
fn a_larger_team_learns_from_a_smaller_teams_network_seed_1() {
    a_larger_team_learns_from_a_smaller_teams_network(1);
}

#[test]
fn a_larger_team_learns_from_a_smaller_teams_network_seed_2() {
    a_larger_team_learns_from_a_smaller_teams_network(2);
}
