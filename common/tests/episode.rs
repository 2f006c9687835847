//! The episode record: the recorder against real rollouts, the boundary
//! check against every kind of corruption, and the measured size.
//!
//! Test names all contain "episode", so `cargo test -p cpl-common episode`
//! runs them.

#[path = "support/policy.rs"]
mod policy;

use cpl_common::episode::{Episode, EpisodeError, EpisodeRecorder};
use cpl_common::{Action, Cell, Env, Grid, Instance, Rng, WorldSpec};
use policy::act;

/// What the rollout did, captured without the recorder.
struct Seen {
    positions: Vec<Cell>,
    actions: Vec<Action>,
    rewards: Vec<f32>,
    team_rewards: Vec<f32>,
    success: bool,
}

fn rollout(instance: &Instance, max_steps: u32, greed: f64, seed: u64) -> (Episode, Seen) {
    let mut env = Env::new(instance, max_steps);
    let dist: Vec<Vec<u32>> = instance.goals.iter().map(|&g| instance.grid.distances(g)).collect();
    let mut rng = Rng::new(seed);
    let mut recorder = EpisodeRecorder::new(&env, seed, 2);
    let mut seen = Seen {
        positions: env.positions().to_vec(),
        actions: Vec::new(),
        rewards: Vec::new(),
        team_rewards: Vec::new(),
        success: false,
    };
    let mut actions = vec![Action::Stay; env.num_agents()];
    while !env.is_done() {
        act(&env, &dist, greed, &mut rng, &mut actions);
        let step = env.step(&actions);
        recorder.record(&actions, &env, step.team_reward);
        seen.positions.extend_from_slice(env.positions());
        seen.actions.extend_from_slice(&actions);
        seen.rewards.extend_from_slice(env.rewards());
        seen.team_rewards.push(step.team_reward);
        seen.success = step.success;
    }
    assert_eq!(recorder.len() as u32, env.t());
    let episode = recorder.finish(&env);
    assert_eq!(episode.blocked_moves(), env.metrics().ca as usize, "the episode's CA is the environment's");
    (episode, seen)
}

#[test]
fn recorded_episode_is_the_rollout() {
    let (mut solved, mut cut) = (0, 0);
    for seed in 0..40 {
        let spec = WorldSpec { width: 12, height: 10, density: 0.2, agents: 1 + seed as usize % 6 };
        let instance = spec.generate(&mut Rng::derive(11, seed)).unwrap();
        let (episode, seen) = rollout(&instance, 48, 0.8, seed);
        assert_eq!(episode.validate(), Ok(()), "seed {seed}");
        let k = instance.num_agents();
        assert_eq!(episode.num_agents(), k);
        assert_eq!(episode.weights_version, seed);
        assert_eq!(episode.stage, 2);
        assert_eq!(episode.grid, instance.grid);
        assert_eq!(episode.goals, instance.goals);
        assert_eq!(&episode.positions[..k], &instance.starts[..]);
        assert_eq!(episode.positions, seen.positions);
        assert_eq!(episode.actions, seen.actions);
        assert_eq!(episode.rewards, seen.rewards);
        assert_eq!(episode.team_rewards, seen.team_rewards);
        assert_eq!(episode.success, seen.success);
        assert_eq!(episode.len(), seen.team_rewards.len());
        assert_eq!(episode.positions.len(), (episode.len() + 1) * k);
        if episode.success {
            solved += 1;
            assert!(episode.len() <= 48);
        } else {
            cut += 1;
            assert_eq!(episode.len(), 48, "a cut episode runs to the cap");
        }
        // finish releases the room reserved for the cap.
        assert_eq!(episode.positions.capacity(), episode.positions.len());
    }
    assert!(solved >= 5 && cut >= 5, "both kinds of ending are exercised: {solved} solved, {cut} cut");
    let collided = (0..40u64)
        .filter(|&seed| {
            let spec = WorldSpec { width: 12, height: 10, density: 0.2, agents: 1 + seed as usize % 6 };
            rollout(&spec.generate(&mut Rng::derive(11, seed)).unwrap(), 48, 0.8, seed).0.blocked_moves() > 0
        })
        .count();
    assert!(collided >= 5, "collisions are exercised: {collided} of 40 episodes have some");
}

#[test]
fn episode_solved_at_reset_has_no_steps() {
    let instance = Instance::from_xy(Grid::open(3, 3), &[(1, 1)], &[(1, 1)]);
    let env = Env::new(&instance, 10);
    assert!(env.is_done());
    let episode = EpisodeRecorder::new(&env, 0, 1).finish(&env);
    assert!(episode.is_empty() && episode.success);
    assert_eq!(episode.positions, vec![4]);
    assert_eq!(episode.validate(), Ok(()));
}

/// Two agents on an open 3x3 grid: agent 0 goes (0,0) -> (2,0), agent 1
/// waits at (1,2) and then reaches (1,1). Built by playing the environment.
fn small_episode() -> Episode {
    use Action::{Right, Stay, Up};
    let instance = Instance::from_xy(Grid::open(3, 3), &[(0, 0), (1, 2)], &[(2, 0), (1, 1)]);
    let mut env = Env::new(&instance, 10);
    let mut recorder = EpisodeRecorder::new(&env, 3, 2);
    for actions in [[Right, Stay], [Right, Up]] {
        let step = env.step(&actions);
        recorder.record(&actions, &env, step.team_reward);
    }
    assert!(env.is_done());
    recorder.finish(&env)
}

#[track_caller]
fn refused(episode: &Episode, words: &[&str]) -> EpisodeError {
    let err = episode.validate().expect_err("a corrupt episode must be refused");
    let msg = err.to_string();
    for w in words {
        assert!(msg.contains(w), "message {msg:?} should mention {w:?}");
    }
    err
}

#[test]
fn validate_refuses_each_kind_of_episode_corruption() {
    let good = small_episode();
    assert_eq!(good.validate(), Ok(()));
    assert!(good.success && good.len() == 2);
    let with = |f: &dyn Fn(&mut Episode)| {
        let mut e = good.clone();
        f(&mut e);
        e
    };

    for stage in [0, 4] {
        let e = with(&|e| e.stage = stage);
        assert_eq!(refused(&e, &["stage", &stage.to_string()]), EpisodeError::Stage(stage));
    }
    let e = with(&|e| e.grid = Grid::new(0, 3, Vec::new()));
    assert!(matches!(refused(&e, &["grid", "0x3"]), EpisodeError::GridSize { .. }));
    let e = with(&|e| e.goals.clear());
    assert_eq!(refused(&e, &["goals"]), EpisodeError::NoAgents);

    // Lengths.
    let e = with(&|e| {
        e.positions.pop();
    });
    assert!(matches!(refused(&e, &["positions", "5", "6"]), EpisodeError::Length { field: "positions", .. }));
    let e = with(&|e| e.actions.push(Action::Stay));
    assert!(matches!(refused(&e, &["actions", "5", "4"]), EpisodeError::Length { field: "actions", .. }));
    let e = with(&|e| {
        e.rewards.pop();
    });
    assert!(matches!(refused(&e, &["rewards", "3", "4"]), EpisodeError::Length { field: "rewards", .. }));
    // A missing team reward changes T, so the other fields are judged by it.
    let e = with(&|e| {
        e.team_rewards.pop();
    });
    assert!(matches!(refused(&e, &["positions", "T = 1"]), EpisodeError::Length { field: "positions", .. }));

    // Goals.
    let e = with(&|e| e.goals[1] = 9);
    assert!(matches!(refused(&e, &["goals[1]", "cell 9", "3x3"]), EpisodeError::GoalOutside { agent: 1, .. }));
    let e = with(&|e| e.goals[1] = e.goals[0]);
    assert!(matches!(
        refused(&e, &["goals[0]", "goals[1]", "(2,0)"]),
        EpisodeError::GoalShared { agent: 0, other: 1, .. }
    ));
    let mut blocked = vec![false; 9];
    blocked[8] = true;
    let e = with(&|e| e.grid = Grid::new(3, 3, blocked.clone()));
    assert_eq!(e.validate(), Ok(()), "an obstacle nobody uses is fine");
    let e = with(&|e| {
        e.grid = Grid::new(3, 3, blocked.clone());
        e.goals[0] = 8;
    });
    assert!(matches!(refused(&e, &["goals[0]", "(2,2)", "obstacle"]), EpisodeError::GoalBlocked { agent: 0, .. }));

    // Positions: timestep 1 is agent 0 at (1,0), agent 1 at (1,2).
    let e = with(&|e| e.positions[2 + 1] = 42);
    assert!(matches!(
        refused(&e, &["positions", "timestep 1", "agent 1", "cell 42"]),
        EpisodeError::PositionOutside { step: 1, agent: 1, .. }
    ));
    let mut blocked = vec![false; 9];
    blocked[1] = true; // (1,0), where agent 0 stands at timestep 1
    let e = with(&|e| e.grid = Grid::new(3, 3, blocked.clone()));
    assert!(matches!(
        refused(&e, &["positions", "timestep 1", "agent 0", "(1,0)", "obstacle"]),
        EpisodeError::PositionBlocked { step: 1, agent: 0, .. }
    ));
    let e = with(&|e| e.positions[2 + 1] = e.positions[2]);
    assert!(matches!(
        refused(&e, &["positions", "timestep 1", "agents 0 and 1", "(1,0)"]),
        EpisodeError::PositionShared { step: 1, agent: 0, other: 1, .. }
    ));
    // Agent 1 jumps from (1,2) at timestep 1 to (0,0) at timestep 2.
    let e = with(&|e| e.positions[4 + 1] = 0);
    assert!(matches!(
        refused(&e, &["positions", "agent 1", "timestep 1", "(1, 2)", "(0, 0)", "4-neighbour"]),
        EpisodeError::Jump { step: 1, agent: 1, .. }
    ));
    // A legal-looking move that is not the one chosen.
    let e = with(&|e| e.actions[2] = Action::Down);
    assert!(matches!(
        refused(&e, &["actions", "step 1", "agent 0", "Down", "(1, 0)", "(2, 0)"]),
        EpisodeError::NotChosen { step: 1, agent: 0, .. }
    ));
    // Moving while choosing to stay.
    let e = with(&|e| e.actions[3] = Action::Stay);
    assert!(matches!(refused(&e, &["actions", "step 1", "agent 1", "Stay"]), EpisodeError::NotChosen { .. }));

    // Rewards.
    let e = with(&|e| e.rewards[3] = f32::NAN);
    assert!(matches!(
        refused(&e, &["rewards", "step 1", "agent 1", "NaN"]),
        EpisodeError::Reward { step: 1, agent: 1, .. }
    ));
    let e = with(&|e| e.team_rewards[0] = f32::INFINITY);
    assert!(matches!(refused(&e, &["team_rewards", "step 0", "inf"]), EpisodeError::TeamReward { step: 0, .. }));

    // Ends.
    let e = with(&|e| e.success = false);
    assert!(matches!(
        refused(&e, &["success is false", "T = 2", "2 of 2"]),
        EpisodeError::Success { success: false, on_goal: 2, .. }
    ));
    let e = with(&|e| {
        // Agent 1 never moves: the episode is cut, not solved.
        e.positions[5] = e.positions[3];
        e.actions[3] = Action::Stay;
    });
    assert!(matches!(refused(&e, &["success is true", "1 of 2"]), EpisodeError::Success { success: true, .. }));
    let e = with(&|e| {
        // One more step after everyone is home.
        e.positions.extend_from_slice(&[2, 4]);
        e.actions.extend_from_slice(&[Action::Stay, Action::Stay]);
        e.rewards.extend_from_slice(&[0.0, 0.0]);
        e.team_rewards.push(0.0);
    });
    assert!(matches!(refused(&e, &["timestep 2", "T = 3"]), EpisodeError::EarlyEnd { step: 2, steps: 3 }));
}

#[test]
fn validate_refuses_an_episode_with_a_swap() {
    // The environment never executes a swap; a forged record does.
    let e = Episode {
        weights_version: 0,
        stage: 2,
        grid: Grid::open(3, 1),
        goals: vec![2, 0],
        positions: vec![0, 1, 1, 0],
        actions: vec![Action::Right, Action::Left],
        rewards: vec![-0.3, -0.3],
        team_rewards: vec![-0.6],
        success: false,
        lingered: false,
    };
    assert!(matches!(
        refused(&e, &["step 0", "agents 0 and 1", "swap"]),
        EpisodeError::Swap { step: 0, agent: 0, other: 1 }
    ));
}

/// The sizes quoted in docs/replay.md:
/// `cargo test -p cpl-common --test episode episode_bytes -- --nocapture`.
#[test]
fn episode_bytes_for_the_replay_docs() {
    let inline = std::mem::size_of::<Episode>();
    println!("size_of::<Episode>() = {inline}");
    for agents in [8, 64] {
        let spec = WorldSpec { width: 20, height: 20, density: 0.3, agents };
        let instance = spec.generate(&mut Rng::new(1)).unwrap();
        // Random legal moves never get 8 or 64 agents home at once in 256
        // steps, so the episode runs to the cap.
        let (episode, _) = rollout(&instance, 256, 0.0, 1);
        assert_eq!(episode.validate(), Ok(()));
        assert_eq!(episode.len(), 256);
        let bytes = episode.bytes();
        let k = agents;
        let expected = inline + 400 + 4 * k + 4 * 257 * k + 256 * k + 4 * 256 * k + 4 * 256;
        assert_eq!(bytes, expected, "no spare capacity is kept");
        let rendered = 257 * k * 4 * 11 * 11 * 4;
        println!(
            "{agents} agents x 256 steps on 20x20: Episode::bytes() = {bytes} \
             ({:.1} MB for 5,000); rendered 4x11x11 f32 windows alone: {rendered} \
             ({:.1} GB for 5,000), {:.0}x more",
            bytes as f64 * 5000.0 / 1e6,
            rendered as f64 * 5000.0 / 1e9,
            rendered as f64 / bytes as f64
        );
    }
}

/// One agent walks onto its goal at x = 1 and lingers two steps: off it
/// and back.
fn lingering_episode() -> Episode {
    let inst = Instance::from_xy(Grid::open(3, 1), &[(0, 0)], &[(1, 0)]);
    let mut env = Env::new(&inst, 10);
    let mut rec = EpisodeRecorder::new(&env, 0, 1);
    for (i, a) in [Action::Right, Action::Right, Action::Left].into_iter().enumerate() {
        if i == 1 {
            env.linger(2);
        }
        let step = env.step(&[a]);
        rec.record(&[a], &env, step.team_reward);
    }
    rec.finish(&env)
}

#[test]
fn a_lingering_stage_one_episode_is_valid_and_nothing_else_lingers() {
    let e = lingering_episode();
    assert!(e.lingered && e.success && e.len() == 3);
    e.validate().unwrap();
    let mut bad = e.clone();
    bad.stage = 2;
    assert!(matches!(refused(&bad, &["lingered", "stage is 2"]), EpisodeError::Linger { stage: 2, .. }));
    let mut bad = e.clone();
    bad.success = false;
    refused(&bad, &["not marked solved"]);
    // Without the flag, the same steps end too early.
    let mut bad = e;
    bad.lingered = false;
    assert!(matches!(refused(&bad, &["timestep 1"]), EpisodeError::EarlyEnd { step: 1, steps: 3 }));
}

/// One agent on `instance`, the given actions, cut at their number of steps
/// (or solved before).
fn one_agent_episode(instance: &Instance, actions: &[Action]) -> Episode {
    let mut env = Env::new(instance, actions.len() as u32);
    let mut rec = EpisodeRecorder::new(&env, 5, 1);
    for &a in actions {
        if env.is_done() {
            break;
        }
        let step = env.step(&[a]);
        rec.record(&[a], &env, step.team_reward);
    }
    rec.finish(&env)
}

#[test]
fn hindsight_episode_moves_the_goal_to_the_farthest_cell_reached() {
    use Action::{Left, Right, Stay};
    let grid = Grid::open(3, 3);
    let instance = Instance::from_xy(grid.clone(), &[(0, 0)], &[(2, 2)]);
    let cut = one_agent_episode(&instance, &[Right, Right, Stay, Left]);
    assert!(!cut.success && cut.len() == 4);
    let copy = cut.hindsight().expect("a failed one-agent episode that moved");
    copy.validate().unwrap();
    // (2, 0) is 2 steps from the start, the farthest cell reached (at
    // timestep 2); the copy ends there.
    assert_eq!(copy.goals, [grid.cell(2, 0)]);
    assert_eq!(copy.positions, cut.positions[..3]);
    assert_eq!(copy.actions, [Right, Right]);
    // Table I: a move, then the first arrival; the team reward leaves the
    // arrival out and pays the team bonus, 20 for one agent.
    assert_eq!(copy.rewards, [-0.3, 20.0]);
    assert_eq!(copy.team_rewards, [-0.3, 20.0]);
    assert!(copy.success && !copy.lingered);
    assert_eq!((copy.weights_version, copy.stage), (5, 1));
}

#[test]
fn hindsight_leaves_solved_multi_agent_and_unmoved_episodes_alone() {
    use Action::{Right, Stay};
    let grid = Grid::open(3, 3);
    let solved = one_agent_episode(&Instance::from_xy(grid.clone(), &[(0, 0)], &[(1, 0)]), &[Right]);
    assert!(solved.success && solved.hindsight().is_none());
    let unmoved = one_agent_episode(&Instance::from_xy(grid.clone(), &[(0, 0)], &[(2, 2)]), &[Stay, Stay]);
    assert!(!unmoved.success && unmoved.hindsight().is_none());
    let two = Instance::from_xy(grid, &[(0, 0), (1, 2)], &[(2, 2), (0, 2)]);
    let mut env = Env::new(&two, 1);
    let mut rec = EpisodeRecorder::new(&env, 0, 2);
    let step = env.step(&[Right, Stay]);
    rec.record(&[Right, Stay], &env, step.team_reward);
    let cut = rec.finish(&env);
    assert!(!cut.success && cut.hindsight().is_none());
}

#[test]
fn hindsight_episodes_of_random_rollouts_are_valid_and_solved() {
    let mut rng = Rng::new(41);
    let mut checked = 0;
    while checked < 50 {
        let spec = WorldSpec { width: 10, height: 10, density: 0.25, agents: 1 };
        let instance = spec.generate(&mut rng).unwrap();
        let (cut, _) = rollout(&instance, 30, 0.2, rng.next_u64());
        let Some(copy) = cut.hindsight() else {
            assert!(cut.success || cut.positions.iter().all(|&p| p == cut.positions[0]));
            continue;
        };
        checked += 1;
        copy.validate().unwrap();
        assert!(copy.success && copy.len() <= cut.len());
        assert_eq!(copy.positions, cut.positions[..=copy.len()]);
        assert_eq!(copy.actions, cut.actions[..copy.len()]);
        let from_start = instance.grid.distances(instance.starts[0]);
        let farthest = cut.positions.iter().map(|&p| from_start[p as usize]).max().unwrap();
        assert_eq!(from_start[copy.goals[0] as usize], farthest);
        assert_eq!(copy.rewards.last(), Some(&20.0), "the copy ends on its first arrival");
    }
}

/// The rules check replays an episode from its starts with its actions:
/// what the environment recorded passes, under the rule it was played with,
/// lingering included; any position, reward, team reward or outcome the
/// rules do not give is refused, naming the field, the step and the agent;
/// so is an episode with no steps.
#[test]
fn check_rules_episode_replay_refuses_made_up_numbers() {
    use cpl_common::VertexRule;
    let good = small_episode();
    assert_eq!(good.check_rules(VertexRule::StopAll), Ok(()));
    for seed in 0..20 {
        let inst = WorldSpec { width: 8, height: 8, density: 0.2, agents: 6 }.generate(&mut Rng::new(seed)).unwrap();
        let (episode, _) = rollout(&inst, 30, 0.8, seed);
        assert_eq!(episode.check_rules(VertexRule::StopAll), Ok(()), "seed {seed}");
    }
    let check = |f: &dyn Fn(&mut Episode), words: &[&str]| {
        let mut e = good.clone();
        f(&mut e);
        let msg = e.check_rules(VertexRule::StopAll).expect_err("made-up numbers must be refused").to_string();
        for w in words {
            assert!(msg.contains(w), "message {msg:?} should mention {w:?}");
        }
    };
    // A huge but finite reward: what `validate` cannot see.
    check(&|e| e.rewards[1] = 3e38, &["rewards at step 0, agent 1", "3", "-0.5", "stop-all"]);
    check(&|e| e.team_rewards[1] = 1e20, &["team_rewards at step 1", "says 100000000000000000000", "give 40"]);
    // The arrival bonus claimed a step early.
    check(&|e| e.rewards[0] = 20.0, &["rewards at step 0, agent 0", "says 20", "give -0.3"]);
    let mut empty = good.clone();
    (empty.positions, empty.actions, empty.rewards, empty.team_rewards) = (good.positions[..2].to_vec(), vec![], vec![], vec![]);
    assert_eq!(empty.check_rules(VertexRule::StopAll), Err(EpisodeError::Empty));

    assert_eq!(lingering_episode().check_rules(VertexRule::StopAll), Ok(()));

    // Two agents asking for one cell: who enters is the rule's.
    let inst = Instance::from_xy(Grid::open(3, 1), &[(0, 0), (2, 0)], &[(1, 0), (0, 0)]);
    let mut env = Env::new(&inst, 1).with_vertex_rule(VertexRule::LowestIndex);
    let mut rec = EpisodeRecorder::new(&env, 0, 2);
    let step = env.step(&[Action::Right, Action::Left]);
    rec.record(&[Action::Right, Action::Left], &env, step.team_reward);
    let e = rec.finish(&env);
    assert_eq!(e.check_rules(VertexRule::LowestIndex), Ok(()));
    let msg = e.check_rules(VertexRule::StopAll).unwrap_err().to_string();
    assert!(msg.contains("positions at step 0, agent 0") && msg.contains("stop-all"), "{msg}");
}
