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

// Stage 2 starts from a stage 1 that has learned: the stage ends on 80 %
// training success over 100 episodes (or at 1,500). Lock-step acting makes
// the run repeatable on one machine. Measured on this session's machine
// over train seeds 0 / 1 / 2 (docs/learning.md, "Learning tests"): SR
// always clears the untrained network's 0 %, and collisions always fall
// from stage 1's network, while SR against stage 1's network rose on some
// seeds and not others (8 -> 59 %, 30 -> 27 %), so that is not asserted.
#[test]
fn stage_two_beats_its_untrained_self_and_collides_less_than_stage_one() {
    // Three agents need more room in time than one: a 64-step cap.
    let with_cap = |c: TrainConfig| TrainConfig { env: cpl_learner::config::EnvConfig { max_steps: 64, ..c.env }, ..c };
    let out = dir("stage2");
    let mut cfg = with_cap(small(&out, 3));
    cfg.replay.team_batch = 8;
    cfg.train.lr = 5e-4;
    cfg.curriculum.stage1_episodes = 1500;
    cfg.curriculum.stage2_episodes = 300;
    cfg.curriculum.success_threshold = 0.8;
    cfg.curriculum.success_window = 100;
    cfg.curriculum.last_stage = 2;
    let base = untrained(with_cap(small(&dir("stage2-untrained"), 3)), 2);
    let summary = train(cfg, &TrainOptions::default(), Shutdown::new()).unwrap();
    assert_eq!(summary.stage, 2, "{summary:?}");
    let stage1 = stage_snapshot_path(&out, 1);
    let worlds = fresh_worlds("stage2-worlds", 3);
    let eval = |name: &str, ckpt: &Path, eps: f64| {
        let m = evaluate_on(ckpt, &worlds, &dir(&format!("stage2-eval-{name}-{eps}")), 64, eps);
        eprintln!("3 agents, 100 fresh 10x10 worlds, {name}, epsilon {eps}: SR {:.0} %, MS {:.1}, CA {:.1}", m.sr, m.ms, m.ca);
        m
    };
    // Both the greedy figure and the one at epsilon 0.05 (the paper acts
    // with 0.05; a little exploration breaks deadlocks between greedy
    // agents) must clear the untrained network's by 10 points.
    let trained = [0.0, 0.05].map(|eps| {
        let (before, after) = (eval("untrained", &base, eps), eval("stage 2", &summary.checkpoint, eps));
        assert!(after.sr >= before.sr + 10.0, "epsilon {eps}: untrained {:.0} %, trained {:.0} %", before.sr, after.sr);
        after
    });
    // And stage 2 learns what stage 1 could not: to keep out of the other
    // agents' way (greedy, where stage 1's agents collide most).
    let (s1, s2) = (eval("stage 1", &stage1, 0.0).ca, trained[0].ca);
    assert!(s2 <= 0.8 * s1, "greedy collisions per episode: stage 1's network {s1:.1}, after stage 2 {s2:.1}");
}
