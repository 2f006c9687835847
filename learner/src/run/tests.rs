//! The run's tests: intake, updates, stage hand-overs, opening and resuming.
//! [`config`] and [`episode`] serve the loop's tests too.

use std::collections::HashMap;

use cpl_common::blocking::{Blocking, BlockingRule};
use cpl_common::checkpoint::{read_sidecar, write_checkpoint};
use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::transport::{Envelope, LogMark, Origin};
use cpl_common::{Action, Env, Rng, WorldSpec};

use super::{Run, Start, checkpoint_path};
use crate::config::TrainConfig;
use crate::replay_log;
use crate::run_dir::RunDir;

pub(crate) fn config(dir: &str) -> TrainConfig {
    let mut cfg = TrainConfig::default();
    cfg.env.size = 8;
    cfg.env.agents = 3;
    cfg.env.max_steps = 12;
    cfg.replay.batch = 2;
    cfg.replay.team_batch = 2;
    cfg.replay.seq_len = 4;
    cfg.replay.burn_in = 2;
    cfg.replay.warmup_steps = 1;
    cfg.curriculum.stage1_episodes = 2;
    cfg.curriculum.stage2_episodes = 3;
    cfg.curriculum.stage3_episodes = 100;
    cfg.run.out_dir = std::env::temp_dir().join(format!("cpl-train-test-{}-{dir}", std::process::id()));
    let _ = std::fs::remove_dir_all(&cfg.run.out_dir);
    cfg
}

/// An episode of random legal moves, as an actor in `stage` would send.
pub(crate) fn episode(stage: u8, agents: usize, seed: u64) -> Episode {
    let mut rng = Rng::new(seed);
    let spec = WorldSpec { width: 8, height: 8, density: 0.1, agents };
    let inst = spec.generate(&mut rng).unwrap();
    let mut env = Env::new(&inst, 12);
    let mut rec = EpisodeRecorder::new(&env, 1, stage);
    let mut actions = vec![Action::Stay; agents];
    while !env.is_done() {
        for (i, a) in actions.iter_mut().enumerate() {
            let legal = env.legal_actions(i);
            *a = Action::ALL[rng.below(5) as usize];
            if !legal[a.index()] {
                *a = Action::Stay;
            }
        }
        let step = env.step(&actions);
        rec.record(&actions, &env, step.team_reward);
    }
    rec.finish(&env)
}

#[test]
fn n_step_targets_reach_the_loss_in_every_stage() {
    // The loss of the first update in each stage, same batches, same
    // weights: n = 3 sums rewards the one-step target does not.
    let losses = |n_step| {
        let mut cfg = config(&format!("nstep{n_step}"));
        cfg.replay.seq_len = 6;
        cfg.train.n_step = n_step;
        let mut run = Run::open(cfg, Start::New).unwrap();
        let mut out = Vec::new();
        run.accept(episode(1, 1, 1)).unwrap();
        run.update().unwrap();
        out.push(run.last.loss);
        run.accept(episode(1, 1, 2)).unwrap();
        for seed in 4..7 {
            run.accept(episode(2, 3, seed)).unwrap();
            if run.curriculum.stage() == 2 {
                run.update().unwrap();
                out.push(run.last.loss);
            }
        }
        assert_eq!(run.curriculum.stage(), 3);
        run.update().unwrap();
        out.push(run.last.loss);
        out
    };
    let (one, three) = (losses(1), losses(3));
    assert_eq!(one.len(), 4);
    assert!(one.iter().chain(&three).all(|l| l.is_finite()), "{one:?} {three:?}");
    assert_ne!(one[0], three[0], "stage 1");
    assert_ne!(one[1], three[1], "stage 2");
    assert_ne!(one[3], three[3], "stage 3");
}

/// An update whose loss is not finite (huge but finite rewards, which
/// only an episode that skipped the ingest's rules check could carry)
/// changes nothing, is counted, and the run goes on; its checkpoint
/// holds only finite numbers and resumes.
#[test]
fn a_non_finite_loss_skips_its_update_and_never_reaches_a_checkpoint() {
    let mut run = Run::open(config("non-finite"), Start::New).unwrap();
    let mut ep = episode(1, 1, 1);
    ep.rewards.iter_mut().for_each(|r| *r = 3e38);
    run.accept(ep).unwrap();
    let before = tensors(&run, "");
    run.update().unwrap();
    assert_eq!((run.progress.updates, run.progress.skipped_updates), (1, 1));
    assert_eq!(tensors(&run, ""), before, "the networks and Adam are as they were");
    let ckpt = run.checkpoint().unwrap();
    let cfg = run.cfg.clone();
    drop(run);
    let resumed = Run::open(cfg, Start::Resume).unwrap();
    assert_eq!(resumed.progress.skipped_updates, 1);
    assert!(tensors(&resumed, "").iter().all(|(_, v)| v.iter().all(|x| x.is_finite())), "{}", ckpt.display());
}

/// A run taken through its 2 stage-1 and 3 stage-2 episodes, with one
/// stage-1 update and two in stage 2, as `set` configures it: at the
/// start of stage 3 unless `set` ends the curriculum at stage 2.
fn through_stage_two(name: &str, set: impl FnOnce(&mut TrainConfig)) -> Run {
    let mut cfg = config(name);
    set(&mut cfg);
    let mut run = Run::open(cfg, Start::New).unwrap();
    run.accept(episode(1, 1, 1)).unwrap();
    run.update().unwrap();
    run.accept(episode(1, 1, 2)).unwrap();
    for seed in 4..6 {
        run.accept(episode(2, 3, seed)).unwrap();
        run.update().unwrap();
    }
    run.accept(episode(2, 3, 6)).unwrap();
    run
}

fn at_stage_three(name: &str, set: impl FnOnce(&mut TrainConfig)) -> Run {
    let run = through_stage_two(name, set);
    assert_eq!(run.curriculum.stage(), 3);
    run
}

/// Deep copies of the trainer's checkpoint tensors whose name starts
/// with `prefix`, in name order, flattened.
fn tensors(run: &Run, prefix: &str) -> Vec<(String, Vec<f32>)> {
    let all = run.trainer.checkpoint_tensors().unwrap().into_iter();
    let mut all: Vec<_> = all.filter(|(n, _)| n.starts_with(prefix)).collect();
    all.sort_by(|a, b| a.0.cmp(&b.0));
    let flat = |t: candle_core::Tensor| {
        t.to_dtype(candle_core::DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap()
    };
    all.into_iter().map(|(n, t)| (n, flat(t))).collect()
}

#[test]
fn stage_three_can_keep_the_agents_moments_and_scale_their_rate() {
    let moments = |keep| {
        let run = at_stage_three(&format!("moments-{keep}"), |c| c.train.keep_agent_moments = keep);
        (tensors(&run, "adam/adam.m.agent."), tensors(&run, "adam/adam.t."))
    };
    // The moments stage 2 left: the same run, ending there.
    let ends_at_two = through_stage_two("moments-stage2", |c| c.curriculum.last_stage = 2);
    let stage2 = tensors(&ends_at_two, "adam/adam.m.agent.");
    let (kept, counts) = moments(true);
    assert!(stage2.iter().any(|(_, m)| m.iter().any(|&x| x != 0.0)), "stage 2 moved the moments");
    assert_eq!(kept, stage2, "kept across the switch");
    for (name, t) in &counts {
        let want = if name.starts_with("adam/adam.t.agent.") { 3 } else { 0 };
        assert_eq!(t, &[want as f32], "{name}: 3 agent updates before stage 3, none of the mixer");
    }
    let (fresh, _) = moments(false);
    assert!(fresh.iter().all(|(_, m)| m.iter().all(|&x| x == 0.0)), "the paper's switch starts Adam afresh");

    // The first stage-3 step of the agent network, at full and half rate.
    let step = |scale: f64| {
        let mut run = at_stage_three(&format!("rate-{scale}"), |c| c.train.stage3_agent_lr_scale = scale);
        let (agent0, mixer0) = (tensors(&run, "agent."), tensors(&run, "mixer."));
        run.update().unwrap();
        let delta = |a: Vec<(String, Vec<f32>)>, b: Vec<(String, Vec<f32>)>| {
            let each = a.iter().zip(&b).flat_map(|(x, y)| x.1.iter().zip(&y.1).map(|(p, q)| (p - q).abs()));
            each.fold(0f32, f32::max)
        };
        (delta(agent0, tensors(&run, "agent.")), delta(mixer0, tensors(&run, "mixer.")))
    };
    let ((agent1, mixer1), (agent_half, mixer_half)) = (step(1.0), step(0.5));
    assert!(agent1 > 0.0 && mixer1 > 0.0);
    assert!((agent_half / agent1 - 0.5).abs() < 1e-3, "agent step {agent_half} at half rate, {agent1} at full");
    assert!((mixer_half / mixer1 - 1.0).abs() < 1e-3, "the mixer's rate stays: {mixer_half} vs {mixer1}");
}

#[test]
fn stage_three_settings_may_change_when_a_run_resumes_before_stage_three_and_not_after() {
    let mut run = through_stage_two("branch", |c| c.curriculum.last_stage = 2);
    run.checkpoint().unwrap();
    let dir = run.cfg.run.out_dir.clone();
    let saved_w2 = tensors(&run, "mixer.w2.weight");
    drop(run);
    let again = |set: &dyn Fn(&mut TrainConfig)| {
        let mut cfg = config("branch-unused");
        cfg.run.out_dir = dir.clone();
        set(&mut cfg);
        Run::open(cfg, Start::Resume)
    };
    let refused = again(&|c| c.train.lr = 1e-3).err().expect("train.lr shapes stages 1-2 too").to_string();
    assert!(refused.contains("train.lr"), "{refused}");
    let mut run = again(&|c| {
        c.curriculum.last_stage = 3;
        c.train.individual_td_weight = 0.5;
        c.mixer.sum_skip = true;
    })
    .unwrap();
    assert_eq!(run.cfg.train.individual_td_weight, 0.5);
    // The mixer is the one the new config makes, near 0 at its output.
    let w2 = tensors(&run, "mixer.w2.weight");
    assert_ne!(w2, saved_w2);
    let widest = w2[0].1.iter().fold(0f32, |m, x| m.max(x.abs()));
    assert!(widest <= cpl_common::nets::mixer::SKIP_INIT_SCALE as f32, "{widest}");
    // Into stage 3, where the same change is refused.
    for seed in 7..9 {
        run.accept(episode(2, 3, seed)).unwrap();
    }
    assert_eq!(run.curriculum.stage(), 3);
    run.update().unwrap();
    run.checkpoint().unwrap();
    drop(run);
    let refused = again(&|c| {
        c.curriculum.last_stage = 3;
        c.train.individual_td_weight = 1.0;
        c.mixer.sum_skip = true;
    });
    let refused = refused.err().expect("stage 3 has begun").to_string();
    assert!(refused.contains("train.individual_td_weight 0.5 -> 1"), "{refused}");
}

#[test]
fn the_team_reward_can_pay_the_arrivals_and_only_stage_three_sees_it() {
    let losses = |arrivals: bool| {
        let name = format!("arrivals-{arrivals}");
        let mut run = through_stage_two(&name, |c| c.train.team_reward_arrivals = arrivals);
        let stage2 = run.last.loss;
        // Arrivals in the stage-3 batches for sure: replay holds the
        // random walks of seeds 4-6, and these.
        for seed in 7..12 {
            run.accept(episode(2, 3, seed)).unwrap();
        }
        let arrived = run.replay.iter().any(|e| e.rewards.iter().any(|&r| r > 0.0));
        assert!(arrived, "some random walk reaches a goal");
        let mut stage3 = Vec::new();
        for _ in 0..30 {
            run.update().unwrap();
            stage3.push(run.last.loss);
        }
        (stage2, stage3)
    };
    let (off, on) = (losses(false), losses(true));
    assert_eq!(off.0, on.0, "stages 1-2 train on the individual rewards either way");
    assert_ne!(off.1, on.1, "stage 3's targets pay the arrivals");
}

#[test]
fn the_individual_td_term_adds_to_stage_three_loss_linearly() {
    let first_loss = |w: f64| {
        let mut run = at_stage_three(&format!("aux-{w}"), |c| c.train.individual_td_weight = w);
        run.update().unwrap();
        run.last.loss as f64
    };
    let (l0, l1, l2) = (first_loss(0.0), first_loss(1.0), first_loss(2.0));
    let individual = l1 - l0;
    assert!(individual > 1e-4, "the individual term adds a positive loss: {l0} -> {l1}");
    assert!(((l2 - l0) - 2.0 * individual).abs() < 1e-3 * l2.abs().max(1.0), "{l0} {l1} {l2}");
}

#[test]
fn hindsight_stores_a_relabelled_copy_of_each_failed_one_agent_episode() {
    let failed = (1..).map(|seed| episode(1, 1, seed)).find(|e| e.hindsight().is_some()).unwrap();
    let solved = (1..).map(|seed| episode(1, 1, seed)).find(|e| e.success && !e.is_empty()).unwrap();
    for on in [false, true] {
        let mut cfg = config(&format!("hindsight-{on}"));
        cfg.train.hindsight = on;
        cfg.curriculum.stage1_episodes = 10;
        let mut run = Run::open(cfg, Start::New).unwrap();
        run.accept(failed.clone()).unwrap();
        assert_eq!(run.replay.len(), if on { 2 } else { 1 }, "hindsight {on}");
        let copy = failed.hindsight().unwrap();
        assert_eq!(run.replay.steps(), failed.len() + if on { copy.len() } else { 0 });
        run.accept(solved.clone()).unwrap();
        assert_eq!(run.replay.len(), if on { 3 } else { 2 }, "a solved episode has no copy");
        assert_eq!((run.progress.episodes, run.progress.env_steps), (2, (failed.len() + solved.len()) as u64));
    }
}

#[test]
fn the_blocking_penalty_is_charged_to_stored_individual_rewards() {
    // No slack: on 8x8 worlds a path lengthened by more than 10 is rare.
    let rule = BlockingRule { slack: 0, reach: 5 };
    let counts = |e: &Episode| Blocking::default().counts(e, rule);
    let walls = (1..).map(|seed| episode(2, 3, seed)).find(|e| counts(e).iter().any(|&n| n > 0)).unwrap();
    for penalty in [0.0, 0.5] {
        let mut cfg = config(&format!("blocking-{penalty}"));
        cfg.train.blocking_penalty = penalty;
        cfg.train.blocking_slack = 0;
        let mut run = Run::open(cfg, Start::New).unwrap();
        run.accept(episode(1, 1, 1)).unwrap();
        run.accept(episode(1, 1, 2)).unwrap();
        assert_eq!(run.curriculum.stage(), 2);
        run.accept(walls.clone()).unwrap();
        let stored = run.replay.iter().last().unwrap();
        let expected: Vec<f32> =
            walls.rewards.iter().zip(counts(&walls)).map(|(r, n)| r - penalty as f32 * n as f32).collect();
        assert_eq!(stored.rewards, expected, "penalty {penalty}");
        assert_eq!(stored.team_rewards, walls.team_rewards, "the team reward is not charged");
    }
}

#[test]
fn stage_hand_overs_keep_weights_and_stage_two_replay() {
    let mut run = Run::open(config("handover"), Start::New).unwrap();
    assert_eq!(run.curriculum.stage(), 1);
    assert!(!run.accept(episode(1, 1, 1)).unwrap());
    run.update().unwrap();
    let before = run.trainer.agent_safetensors().unwrap();
    assert!(run.accept(episode(1, 1, 2)).unwrap(), "second stage-1 episode ends stage 1");
    assert_eq!(run.curriculum.stage(), 2);
    assert_eq!(run.trainer.agent_safetensors().unwrap(), before, "stage 2 starts from stage 1's network");
    assert_eq!(run.replay.len(), 0, "one-agent episodes cannot feed k-agent batches");
    assert!(!run.accept(episode(1, 1, 3)).unwrap(), "late stage-1 episodes are dropped");
    assert_eq!(run.replay.len(), 0);
    for seed in 4..6 {
        assert!(!run.accept(episode(2, 3, seed)).unwrap());
    }
    run.update().unwrap();
    let before = run.trainer.agent_safetensors().unwrap();
    assert!(run.accept(episode(2, 3, 6)).unwrap(), "third stage-2 episode ends stage 2");
    assert_eq!(run.curriculum.stage(), 3);
    assert_eq!(run.replay.len(), 3, "stage 3 takes over stage 2's replay");
    assert_eq!(run.trainer.agent_safetensors().unwrap(), before, "stage 3 starts from stage 2's network");
    for stage in [1, 2] {
        let snapshot = run.dir.stage_snapshot(stage);
        assert_eq!(read_sidecar(&snapshot).unwrap().stage, stage, "stage {stage} leaves its network behind");
    }
    let snapshot = std::fs::read(run.dir.stage_snapshot(2)).unwrap();
    let saved = candle_core::safetensors::load_buffer(&snapshot, &candle_core::Device::Cpu).unwrap();
    let agent_bytes = |all: &HashMap<String, candle_core::Tensor>| {
        let mut names: Vec<_> = all.keys().filter(|n| n.starts_with("agent.")).cloned().collect();
        names.sort();
        names.iter().map(|n| all[n].flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect::<Vec<_>>()
    };
    let now: HashMap<_, _> = run.trainer.checkpoint_tensors().unwrap().into_iter().collect();
    assert_eq!(
        agent_bytes(&saved),
        agent_bytes(&now),
        "the stage-2 snapshot holds the network stage 3 starts from"
    );
    // Stage 3 trains the mixer too, on the inherited replay.
    let m0 = tensors(&run, "mixer.");
    run.update().unwrap();
    assert_ne!(tensors(&run, "mixer."), m0, "a stage-3 update moves the mixer");
    assert!(
        run.accept(episode(2, 3, 7)).is_ok() && run.replay.len() == 4,
        "stage-2 episodes still in flight are used"
    );
    // A stage snapshot resumes as a checkpoint: into stage 3, from
    // stage 2's network, with stage 2's optimizer state and a fresh one
    // for the mixer (the switch's own Adam), then it trains.
    let cfg = config("handover-resume");
    std::fs::create_dir_all(&cfg.run.out_dir).unwrap();
    for ext in ["safetensors", "json"] {
        let from = run.dir.stage_snapshot(2).with_extension(ext);
        std::fs::copy(from, checkpoint_path(&cfg.run.out_dir).with_extension(ext)).unwrap();
    }
    let mut resumed = Run::open(cfg, Start::Resume).unwrap();
    assert_eq!(resumed.curriculum.stage(), 3);
    let now: HashMap<_, _> = resumed.trainer.checkpoint_tensors().unwrap().into_iter().collect();
    assert_eq!(agent_bytes(&saved), agent_bytes(&now), "resumed from the stage-2 network");
    for seed in 8..11 {
        resumed.accept(episode(2, 3, seed)).unwrap();
    }
    resumed.update().unwrap();
}

#[test]
fn the_mixer_warm_up_holds_the_agent_network_still() {
    let mut cfg = config("warmup");
    cfg.curriculum.start_stage = 3;
    cfg.train.mixer_warmup_updates = 2;
    let mut run = Run::open(cfg, Start::New).unwrap();
    for seed in 0..3 {
        run.accept(episode(3, 3, seed)).unwrap();
    }
    let agent = |run: &Run| run.trainer.agent_safetensors().unwrap();
    let mixer = |run: &Run| tensors(run, "mixer.");
    for _ in 0..2 {
        let (a0, m0) = (agent(&run), mixer(&run));
        run.update().unwrap();
        assert_eq!(agent(&run), a0, "the agent network is frozen during the warm-up");
        assert_ne!(mixer(&run), m0, "the mixer trains");
    }
    let a0 = agent(&run);
    run.update().unwrap();
    assert_ne!(agent(&run), a0, "after the warm-up both train");
}

#[test]
fn a_run_that_crashed_before_its_first_checkpoint_resumes_from_its_log_alone() {
    let mut cfg = config("log-only");
    cfg.curriculum.stage1_episodes = 10;
    let mut log = replay_log::ReplayLog::open(&RunDir::new(&cfg.run.out_dir).replay_log()).unwrap();
    let envelopes: Vec<Envelope> = (0..3)
        .map(|seq| Envelope { origin: Origin { actor: 1, incarnation: 9, seq }, episode: episode(1, 1, seq) })
        .collect();
    log.append(&envelopes.iter().collect::<Vec<_>>()).unwrap();
    drop(log);
    let refused = Run::open(cfg.clone(), Start::New).err().expect("a folder with a log holds a run").to_string();
    assert!(refused.contains("replay-log"), "{refused}");
    let mut run = Run::open(cfg, Start::Resume).unwrap();
    assert_eq!(run.progress.episodes, 0, "the log's tail waits for the loop, which pays its updates");
    let seen = run.seen_with_pending();
    assert!((0..3).all(|seq| seen[&9].contains(seq)), "a resend of a pending episode is a duplicate");
    while let Some(a) = run.next_pending() {
        run.arrive(a).unwrap();
    }
    assert_eq!(run.progress.episodes, 3, "every acknowledged episode is taken in");
    assert_eq!(run.seen, seen);
}

/// A checkpoint whose replay-log mark lies past this folder's log is
/// refused, naming both (such a mark once retired the open segment); one
/// copied into a folder with no log starts that folder's log afresh.
#[test]
fn a_log_mark_past_the_log_is_refused_and_a_copied_checkpoint_starts_afresh() {
    let cfg = config("mark");
    let mut run = Run::open(cfg.clone(), Start::New).unwrap();
    let mut log = replay_log::ReplayLog::open(&run.dir.replay_log()).unwrap();
    let e = Envelope { origin: Origin { actor: 1, incarnation: 4, seq: 0 }, episode: episode(1, 1, 0) };
    run.log_consumed = log.append(&[&e]).unwrap()[0];
    drop(log);
    let ckpt = run.checkpoint().unwrap();
    drop(run);
    let side = cpl_common::checkpoint::sidecar_path(&ckpt);
    let text = std::fs::read_to_string(&side).unwrap();
    let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
    json["learner"]["log_consumed"]["segment"] = 999.into();
    let weights = std::fs::read(&ckpt).unwrap();
    let sidecar: cpl_common::checkpoint::Sidecar = serde_json::from_value(json).unwrap();
    write_checkpoint(&ckpt, &weights, &sidecar).unwrap();
    let err = Run::open(cfg.clone(), Start::Resume).err().expect("refused").to_string();
    assert!(err.contains("segment 999") && err.contains("past its end (segment 1"), "{err}");
    // The same checkpoint alone in a new folder resumes, its log afresh.
    let mut fresh = cfg.clone();
    fresh.run.out_dir = cfg.run.out_dir.with_extension("copied");
    let _ = std::fs::remove_dir_all(&fresh.run.out_dir);
    write_checkpoint(&RunDir::new(&fresh.run.out_dir).checkpoint(), &weights, &sidecar).unwrap();
    let run = Run::open(fresh, Start::Resume).unwrap();
    assert_eq!(run.log_consumed, LogMark::default());
}

#[test]
fn a_checkpoint_resumes_exactly() {
    let cfg = config("resume");
    let mut run = Run::open(cfg.clone(), Start::New).unwrap();
    for seed in 0..2 {
        run.accept(episode(1, 1, seed)).unwrap();
    }
    for seed in 2..4 {
        run.accept(episode(2, 3, seed)).unwrap();
    }
    for _ in 0..3 {
        run.update().unwrap();
    }
    run.checkpoint().unwrap();
    let saved = run.trainer.checkpoint_tensors().unwrap();
    let replay: Vec<_> = run.replay.iter().cloned().collect();
    let (episodes, curriculum) = (run.progress.episodes, run.curriculum.clone());
    // The folder is one open run's at a time: the resume goes on in a copy.
    let err = Run::open(cfg.clone(), Start::Resume).err().expect("a second opening is refused").to_string();
    assert!(err.contains("in use by another learner") && err.contains(&format!("pid {}", std::process::id())), "{err}");
    let mut copy = cfg.clone();
    copy.run.out_dir = cfg.run.out_dir.with_extension("copy");
    let _ = std::fs::remove_dir_all(&copy.run.out_dir);
    let status = std::process::Command::new("cp").arg("-r").arg(&cfg.run.out_dir).arg(&copy.run.out_dir).status();
    assert!(status.unwrap().success());
    let back = Run::open(copy, Start::Resume).unwrap();
    assert_eq!(back.progress.updates, 3);
    assert!(replay.len() == 2 && back.replay.iter().eq(replay.iter()), "the replay comes back, in order");
    assert_eq!(back.progress.episodes, episodes);
    assert_eq!(back.curriculum, curriculum);
    let restored = back.trainer.checkpoint_tensors().unwrap();
    assert_eq!(saved.len(), restored.len());
    let mut compared = std::collections::BTreeSet::new();
    for ((na, a), (nb, b)) in saved.iter().zip(&restored) {
        assert_eq!(na, nb);
        assert_eq!(a.dtype(), b.dtype(), "{na}");
        // Every dtype as f64 (Adam's step counter is an integer), so no
        // tensor compares as "unreadable == unreadable".
        let values = |t: &candle_core::Tensor| {
            t.flatten_all().unwrap().to_dtype(candle_core::DType::F64).unwrap().to_vec1::<f64>().unwrap()
        };
        assert_eq!(values(a), values(b), "{na}");
        compared.insert(format!("{:?}", a.dtype()));
    }
    assert!(compared.len() >= 2, "floats and the integer step were both compared: {compared:?}");
    // And the next update is the one the uninterrupted run makes.
    let mut back = back;
    run.update().unwrap();
    back.update().unwrap();
    let agent = |r: &Run| {
        let t = r.trainer.checkpoint_tensors().unwrap();
        t.into_iter().filter(|(n, _)| n.starts_with("agent")).map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect::<Vec<_>>()
    };
    assert_eq!(agent(&back), agent(&run), "one update after the resume, bit for bit");
    drop((run, back));
    // Without --resume the folder is refused, saying how to go on; with
    // --fresh it starts over.
    let refused = Run::open(cfg.clone(), Start::New).err().expect("a used folder is refused").to_string();
    assert!(refused.contains("already holds a run") && refused.contains("--resume") && refused.contains("--fresh"), "{refused}");
    let over = Run::open(cfg.clone(), Start::Over).unwrap();
    assert_eq!(over.progress.updates, 0);
    assert!(!over.dir.checkpoint().exists() && !over.dir.curve().exists(), "the old run's files are gone");
}
