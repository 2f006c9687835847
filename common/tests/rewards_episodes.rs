//! Table I rewards, the team reward, episode ends and the episode metrics.

use cpl_common::grid::{Action, Grid};
use cpl_common::{DEFAULT_MAX_STEPS, Env, EpisodeMetrics, Instance, MetricMeans, Outcome, Rewards};

use Action::{Down, Left, Right, Stay, Up};
use Outcome::{Blocked, Illegal, Moved, Stayed};

type Xy = (u32, u32);

fn instance(rows: &[&str], starts: &[Xy], goals: &[Xy]) -> Instance {
    Instance::from_xy(Grid::from_ascii(rows), starts, goals)
}

fn xy_positions(env: &Env) -> Vec<Xy> {
    env.positions().iter().map(|&c| env.grid().xy(c)).collect()
}

#[track_caller]
fn assert_close(a: f32, b: f32) {
    assert!((a - b).abs() < 1e-4, "{a} != {b}");
}

const OPEN3: [&str; 3] = ["...", "...", "..."];

#[test]
fn table_one_defaults() {
    let r = Rewards::default();
    assert_eq!(r.first_arrival, 20.0);
    assert_eq!(r.agent_collision, -2.0);
    assert_eq!(r.moving, -0.3);
    assert_eq!(r.stay_off_goal, -0.5);
    assert_eq!(r.stay_on_goal, 0.0);
    assert_eq!(r.team_success_per_agent, 20.0);
    assert_eq!(DEFAULT_MAX_STEPS, 256);
}

#[test]
fn first_arrival_pays_once_and_team_reward_leaves_it_out() {
    // Agent 0: (0,0) -> goal (1,0). Agent 1: (0,2) -> goal (2,2).
    let inst = instance(&OPEN3, &[(0, 0), (0, 2)], &[(1, 0), (2, 2)]);
    let mut env = Env::new(&inst, 100);

    let s = env.step(&[Right, Stay]);
    assert_eq!(env.outcomes(), &[Moved, Stayed]);
    assert_eq!(env.rewards(), &[20.0, -0.5]);
    assert_close(s.team_reward, -0.5); // the +20 is not part of the team reward
    assert!(!s.done && !s.success);

    // Leave the goal: an ordinary move.
    let s = env.step(&[Left, Stay]);
    assert_eq!(xy_positions(&env), vec![(0, 0), (0, 2)]);
    assert_eq!(env.rewards(), &[-0.3, -0.5]);
    assert_close(s.team_reward, -0.8);

    // Re-enter: no second bonus.
    let s = env.step(&[Right, Stay]);
    assert_eq!(xy_positions(&env), vec![(1, 0), (0, 2)]);
    assert_eq!(env.outcomes(), &[Moved, Stayed]);
    assert_eq!(env.rewards(), &[-0.3, -0.5]);
    assert_close(s.team_reward, -0.8);

    // Staying on the goal is free.
    let s = env.step(&[Stay, Right]);
    assert_eq!(env.rewards(), &[0.0, -0.3]);
    assert_close(s.team_reward, -0.3);
    assert!(!s.done);

    // Agent 1 arrives: everyone is home, team bonus 20 * 2.
    let s = env.step(&[Stay, Right]);
    assert_eq!(xy_positions(&env), vec![(1, 0), (2, 2)]);
    assert_eq!(env.rewards(), &[0.0, 20.0]);
    assert_close(s.team_reward, 40.0);
    assert!(s.done && s.success);
    assert!(env.is_done() && env.all_on_goal());
    let m = env.metrics();
    assert_eq!(m, EpisodeMetrics { agents: 2, ca: 0, co: 0, success: true, makespan: 5, tm: 5 });
}

#[test]
fn starting_on_the_goal_counts_as_the_first_arrival() {
    // Agent 0 starts on its goal; leaving and coming back pays -0.3 twice.
    let inst = instance(&OPEN3, &[(1, 1), (0, 0)], &[(1, 1), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    assert!(!env.is_done());
    env.step(&[Up, Stay]);
    assert_eq!(env.rewards(), &[-0.3, -0.5]);
    env.step(&[Stay, Stay]);
    assert_eq!(env.rewards(), &[-0.5, -0.5], "off the goal now");
    env.step(&[Down, Stay]);
    assert_eq!(xy_positions(&env), vec![(1, 1), (0, 0)]);
    assert_eq!(env.rewards(), &[-0.3, -0.5]);
}

#[test]
fn collision_reward_applies_on_the_goal_too() {
    // Agent 0 sits on its goal and tries to leave into agent 1, who stays.
    let inst = instance(&OPEN3, &[(0, 0), (1, 0)], &[(0, 0), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    let s = env.step(&[Right, Stay]);
    assert_eq!(env.outcomes(), &[Blocked, Stayed]);
    assert_eq!(env.rewards(), &[-2.0, -0.5]);
    assert_close(s.team_reward, -2.5);
    assert_eq!(env.metrics().ca, 1);
}

#[test]
fn simultaneous_arrivals_and_a_collision_on_the_success_step() {
    // 0 and 1 rest on their goals; 0 bumps into 1 (stays, -2); 2 arrives.
    let inst = instance(&OPEN3, &[(0, 0), (1, 0), (2, 1)], &[(0, 0), (1, 0), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    let s = env.step(&[Right, Stay, Up]);
    assert_eq!(env.outcomes(), &[Blocked, Stayed, Moved]);
    assert_eq!(env.rewards(), &[-2.0, 0.0, 20.0]);
    assert_close(s.team_reward, -2.0 + 0.0 + 20.0 * 3.0);
    assert!(s.done && s.success);
    assert_eq!(env.metrics(), EpisodeMetrics { agents: 3, ca: 1, co: 0, success: true, makespan: 1, tm: 1 });

    // Two agents arriving in the same step both get +20.
    let inst = instance(&OPEN3, &[(0, 0), (2, 2)], &[(1, 0), (2, 1)]);
    let mut env = Env::new(&inst, 100);
    let s = env.step(&[Right, Up]);
    assert_eq!(env.rewards(), &[20.0, 20.0]);
    assert_close(s.team_reward, 40.0);
    assert!(s.done && s.success);
}

#[test]
fn an_arrival_that_does_not_finish_the_episode_adds_nothing_to_the_team() {
    let inst = instance(&OPEN3, &[(0, 0), (0, 2), (2, 2)], &[(1, 0), (1, 2), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    let s = env.step(&[Right, Right, Up]);
    assert_eq!(env.rewards(), &[20.0, 20.0, -0.3]);
    assert_close(s.team_reward, -0.3);
    assert!(!s.done);
}

#[test]
fn custom_reward_table_is_used() {
    let r = Rewards {
        first_arrival: 7.0,
        agent_collision: -5.0,
        moving: -1.0,
        stay_off_goal: -0.25,
        stay_on_goal: 0.5,
        team_success_per_agent: 3.0,
    };
    let inst = instance(&OPEN3, &[(0, 1), (1, 1), (2, 2), (0, 0)], &[(0, 2), (2, 0), (2, 1), (0, 0)]);
    let mut env = Env::new(&inst, 100).with_rewards(r);
    // 0 bumps into 1 (stays off goal), 2 moves to (2,1)=goal, 3 stays on goal.
    let s = env.step(&[Right, Stay, Up, Stay]);
    assert_eq!(env.rewards(), &[-5.0, -0.25, 7.0, 0.5]);
    assert_close(s.team_reward, -5.0 - 0.25 + 0.5);
    // 0 moves down onto its goal, 1 moves up next to its goal.
    let s = env.step(&[Down, Up, Stay, Stay]);
    assert_eq!(env.rewards(), &[7.0, -1.0, 0.5, 0.5]);
    assert_close(s.team_reward, -1.0 + 1.0);
    let s = env.step(&[Stay, Right, Stay, Stay]);
    assert_eq!(env.rewards(), &[0.5, 7.0, 0.5, 0.5]);
    assert_close(s.team_reward, 1.5 + 3.0 * 4.0);
    assert!(s.done && s.success);
}

#[test]
fn episode_ends_at_the_step_cap() {
    let inst = instance(&OPEN3, &[(0, 0)], &[(2, 2)]);
    let mut env = Env::new(&inst, 3);
    assert_eq!(env.max_steps(), 3);
    for t in 1..=3 {
        let s = env.step(&[Stay]);
        assert_eq!(env.t(), t);
        assert_eq!(s.done, t == 3, "step {t}");
        assert!(!s.success);
        assert_eq!(env.rewards(), &[-0.5]);
    }
    assert!(env.is_done() && !env.all_on_goal());
    let m = env.metrics();
    assert_eq!(m, EpisodeMetrics { agents: 1, ca: 0, co: 0, success: false, makespan: 3, tm: 0 });
    assert_eq!(m.cr(), 0.0);
}

#[test]
fn success_on_the_last_allowed_step_is_a_success() {
    let inst = instance(&OPEN3, &[(0, 0)], &[(2, 0)]);
    let mut env = Env::new(&inst, 2);
    assert!(!env.step(&[Right]).done);
    let s = env.step(&[Right]);
    assert!(s.done && s.success);
    assert_eq!(env.metrics(), EpisodeMetrics { agents: 1, ca: 0, co: 0, success: true, makespan: 2, tm: 2 });
}

#[test]
fn all_agents_starting_on_their_goals_are_done_at_reset() {
    let inst = instance(&OPEN3, &[(0, 0), (2, 2)], &[(0, 0), (2, 2)]);
    let mut env = Env::new(&inst, 10);
    assert!(env.is_done() && env.all_on_goal());
    assert_eq!(env.t(), 0);
    let m = env.metrics();
    assert_eq!(m, EpisodeMetrics { agents: 2, ca: 0, co: 0, success: true, makespan: 0, tm: 0 });
    assert_eq!(m.cr(), 0.0);
    // A step changes nothing: no move, no counters, no reward.
    let s = env.step(&[Right, Up]);
    assert!(s.done && s.success);
    assert_eq!(s.team_reward, 0.0);
    assert_eq!(xy_positions(&env), vec![(0, 0), (2, 2)]);
    assert_eq!(env.rewards(), &[0.0, 0.0]);
    assert_eq!(env.outcomes(), &[Stayed, Stayed]);
    assert_eq!(env.t(), 0);
    assert_eq!(env.metrics(), m);
}

#[test]
fn stepping_after_success_changes_nothing() {
    let inst = instance(&OPEN3, &[(0, 0), (2, 2)], &[(1, 0), (2, 1)]);
    let mut env = Env::new(&inst, 10);
    assert!(env.step(&[Right, Up]).success);
    let m = env.metrics();
    let pos = env.positions().to_vec();
    for actions in [[Left, Down], [Up, Right], [Stay, Stay]] {
        let s = env.step(&actions);
        assert!(s.done && s.success);
        assert_eq!(s.team_reward, 0.0);
        assert_eq!(env.positions(), &pos[..]);
        assert_eq!(env.rewards(), &[0.0, 0.0]);
        assert_eq!(env.outcomes(), &[Stayed, Stayed]);
        assert_eq!(env.t(), 1);
        assert_eq!(env.metrics(), m);
    }
}

#[test]
fn stepping_after_the_cap_changes_nothing() {
    let inst = instance(&OPEN3, &[(0, 0), (1, 0)], &[(2, 2), (0, 2)]);
    let mut env = Env::new(&inst, 1);
    let s = env.step(&[Down, Stay]);
    assert!(s.done && !s.success);
    let m = env.metrics();
    assert_eq!(m, EpisodeMetrics { agents: 2, ca: 0, co: 0, success: false, makespan: 1, tm: 1 });
    // Illegal moves and collisions after the end are not counted.
    let s = env.step(&[Left, Left]);
    assert!(s.done && !s.success);
    assert_eq!(s.team_reward, 0.0);
    assert_eq!(xy_positions(&env), vec![(0, 1), (1, 0)]);
    assert_eq!(env.rewards(), &[0.0, 0.0]);
    assert_eq!(env.outcomes(), &[Stayed, Stayed]);
    assert_eq!(env.t(), 1);
    assert_eq!(env.metrics(), m);
}

/// Agent 0: (0,0) -> (2,0); agent 1: (1,1) -> (0,1), on a 4x2 map. Five
/// scripted steps with an illegal move, a swap attempt and an illegal move
/// on the goal.
fn scripted() -> (Instance, Vec<[Action; 2]>) {
    let inst = instance(&["....", "...."], &[(0, 0), (1, 1)], &[(2, 0), (0, 1)]);
    let script = vec![[Up, Up], [Right, Left], [Stay, Down], [Right, Left], [Right, Down]];
    (inst, script)
}

#[test]
fn scripted_episode_metrics() {
    let (inst, script) = scripted();
    let mut env = Env::new(&inst, DEFAULT_MAX_STEPS);
    // Positions, outcomes, rewards and team reward after each step.
    type After<'a> = (&'a [Xy], [Outcome; 2], [f32; 2], f32);
    let expect: [After; 5] = [
        (&[(0, 0), (1, 0)], [Illegal, Moved], [-0.5, -0.3], -0.8),
        (&[(0, 0), (1, 0)], [Blocked, Blocked], [-2.0, -2.0], -4.0),
        (&[(0, 0), (1, 1)], [Stayed, Moved], [-0.5, -0.3], -0.8),
        (&[(1, 0), (0, 1)], [Moved, Moved], [-0.3, 20.0], -0.3),
        (&[(2, 0), (0, 1)], [Moved, Illegal], [20.0, 0.0], 40.0),
    ];
    for (t, (actions, (pos, outcomes, rewards, team))) in script.iter().zip(expect).enumerate() {
        let s = env.step(actions);
        assert_eq!(xy_positions(&env), pos, "step {}", t + 1);
        assert_eq!(env.outcomes(), &outcomes, "step {}", t + 1);
        assert_eq!(env.rewards(), &rewards, "step {}", t + 1);
        assert_close(s.team_reward, team);
        assert_eq!(s.done, t == 4);
    }
    let m = env.metrics();
    assert_eq!(m, EpisodeMetrics { agents: 2, ca: 2, co: 2, success: true, makespan: 5, tm: 5 });
    assert_eq!(m.cr(), 0.4);

    // The same instance left standing until a cap of 4.
    let mut idle = Env::new(&inst, 4);
    let mut s = idle.step(&[Stay, Stay]);
    while !s.done {
        s = idle.step(&[Stay, Stay]);
    }
    let f = idle.metrics();
    assert_eq!(f, EpisodeMetrics { agents: 2, ca: 0, co: 0, success: false, makespan: 4, tm: 0 });

    let means = MetricMeans::of([&m, &f]);
    assert_eq!(means.episodes, 2);
    assert_eq!(means.ca, 1.0);
    assert_eq!(means.co, 1.0);
    assert_eq!(means.sr, 50.0);
    assert_eq!(means.ms, 4.5);
    assert!((means.cr - 0.2).abs() < 1e-12);
    assert_eq!(means.tm, 2.5);
}

#[test]
fn reset_reuses_the_env_like_a_fresh_one() {
    let (inst, script) = scripted();
    let other = instance(&OPEN3, &[(0, 0), (1, 1), (2, 2)], &[(2, 2), (0, 0), (1, 1)]);
    let mut env = Env::new(&other, 7);
    for _ in 0..7 {
        env.step(&[Right, Up, Left]);
    }
    assert!(env.is_done());
    env.reset(&inst);
    assert!(!env.is_done());
    assert_eq!(env.t(), 0);
    assert_eq!(env.num_agents(), 2);
    assert_eq!(env.goals(), &inst.goals[..]);
    assert_eq!(env.positions(), &inst.starts[..]);
    assert_eq!(env.grid(), &inst.grid);
    let m = env.metrics();
    assert_eq!((m.agents, m.ca, m.co, m.tm, m.success), (2, 0, 0, 0, false));
    let mut fresh = Env::new(&inst, 7);
    for actions in &script {
        let a = env.step(actions);
        let b = fresh.step(actions);
        assert_eq!(a, b);
        assert_eq!(env.positions(), fresh.positions());
        assert_eq!(env.rewards(), fresh.rewards());
        assert_eq!(env.outcomes(), fresh.outcomes());
    }
    assert_eq!(env.metrics(), fresh.metrics());
}
