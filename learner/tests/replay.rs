//! The replay against rollouts whose observations were rendered as the
//! actor renders them: sampled batches must hold exactly those, with the
//! padding, burn-in and terminal rules of `replay`'s module doc.

#[path = "../../common/tests/support/policy.rs"]
mod policy;

use std::collections::HashMap;

use cpl_common::episode::{Episode, EpisodeRecorder};
use cpl_common::obs::STATE_CHANNELS;
use cpl_common::{Action, AgentIndex, Env, Grid, Instance, ObsLayout, Observer, Rng, WorldSpec};
use cpl_learner::replay::{Batch, Replay, ReplayError, SampleSpec, Shape};
use policy::act;

/// An episode, and what its actor saw at every timestep `0..=T`, rendered
/// during the rollout by the actor's own observer and environment.
struct Played {
    episode: Episode,
    windows: Vec<Vec<f32>>,
    vectors: Vec<Vec<f32>>,
    masks: Vec<Vec<f32>>,
    states: Vec<Vec<f32>>,
    actions: Vec<Vec<u32>>,
    rewards: Vec<Vec<f32>>,
    team: Vec<f32>,
    /// Per step: which agents stand on their goals after it.
    on_goal: Vec<Vec<f32>>,
}

fn play(instance: &Instance, max_steps: u32, greed: f64, seed: u64, spec: &SampleSpec) -> Played {
    let mut env = Env::new(instance, max_steps);
    let k = env.num_agents();
    let lay = spec.layout;
    let dist: Vec<Vec<u32>> = instance.goals.iter().map(|&g| instance.grid.distances(g)).collect();
    let mut rng = Rng::new(seed);
    let mut observer = Observer::new(env.grid(), lay).unwrap();
    let mut recorder = EpisodeRecorder::new(&env, seed, 2);
    let mut played = Played {
        episode: Episode {
            weights_version: 0,
            stage: 1,
            grid: Grid::open(1, 1),
            goals: vec![],
            positions: vec![],
            actions: vec![],
            rewards: vec![],
            team_rewards: vec![],
            success: false,
            lingered: false,
        },
        windows: vec![],
        vectors: vec![],
        masks: vec![],
        states: vec![],
        actions: vec![],
        rewards: vec![],
        team: vec![],
        on_goal: vec![],
    };
    let mut see = |env: &Env, played: &mut Played| {
        let mut w = vec![0.0; k * lay.window_len()];
        let mut v = vec![0.0; k * lay.vector_len()];
        let mut s = vec![0.0; STATE_CHANNELS * env.grid().num_cells()];
        let mut m = vec![false; k * Action::COUNT];
        observer.encode(env.positions(), env.goals(), env.arrived(), spec.index, &mut w, &mut v).unwrap();
        let stopped: Vec<bool> = env.outcomes().iter().map(|o| o.stopped()).collect();
        observer.encode_stopped(&stopped, &mut v).unwrap();
        observer.encode_state(env.positions(), env.goals(), &mut s).unwrap();
        env.legal_actions_into(&mut m);
        played.windows.push(w);
        played.vectors.push(v);
        played.states.push(s);
        played.masks.push(m.iter().map(|&l| if l { 1.0 } else { 0.0 }).collect());
    };
    see(&env, &mut played);
    let mut actions = vec![Action::Stay; k];
    while !env.is_done() {
        act(&env, &dist, greed, &mut rng, &mut actions);
        let step = env.step(&actions);
        recorder.record(&actions, &env, step.team_reward);
        played.actions.push(actions.iter().map(|a| a.index() as u32).collect());
        played.rewards.push(env.rewards().to_vec());
        played.team.push(step.team_reward);
        played.on_goal.push(env.positions().iter().zip(env.goals()).map(|(p, g)| if p == g { 1.0 } else { 0.0 }).collect());
        see(&env, &mut played);
    }
    played.episode = recorder.finish(&env);
    played
}

fn spec(batch: usize, burn_in: usize, seq_len: usize) -> SampleSpec {
    SampleSpec { batch, burn_in, seq_len, index: AgentIndex::OneHot, layout: ObsLayout::new(11, 8), progress_reward: 0.0, progress_in_team_reward: false }
}

/// One agent standing still for `steps` steps (a cut episode), tagged.
fn idle(grid: Grid, agents: usize, steps: u32, version: u64) -> Episode {
    let w = grid.width();
    let starts: Vec<(u32, u32)> = (0..agents as u32).map(|i| (i % w, i / w)).collect();
    let goals: Vec<(u32, u32)> = (0..agents as u32).map(|i| ((i + 1) % w, (i + 1) / w)).collect();
    let mut env = Env::new(&Instance::from_xy(grid, &starts, &goals), steps);
    let mut recorder = EpisodeRecorder::new(&env, version, 2);
    let actions = vec![Action::Stay; agents];
    while !env.is_done() {
        let step = env.step(&actions);
        recorder.record(&actions, &env, step.team_reward);
    }
    recorder.finish(&env)
}

#[test]
fn sampled_rows_are_what_the_actor_saw() {
    sampled_rows_are_what_the_actor_saw_with(ObsLayout::new(11, 8));
}

/// The same with every optional input on, the `stopped` entry among them,
/// which the replay tells from actions and positions and the actor from the
/// environment's outcomes.
#[test]
fn sampled_rows_are_what_the_actor_saw_with_every_optional_input() {
    let lay = ObsLayout { heuristic_channels: true, heuristic_vector: true, stopped_vector: true, ..ObsLayout::new(11, 8) };
    sampled_rows_are_what_the_actor_saw_with(lay);
}

fn sampled_rows_are_what_the_actor_saw_with(layout: ObsLayout) {
    let spec = SampleSpec { layout, ..spec(16, 3, 6) };
    let t = spec.burn_in + spec.seq_len;
    let mut played = HashMap::new();
    let mut replay = Replay::new(100);
    for seed in 0..12u64 {
        let world = WorldSpec { width: 14, height: 12, density: 0.2, agents: 4 };
        let instance = world.generate(&mut Rng::derive(3, seed)).unwrap();
        let p = play(&instance, 30, 0.85, seed, &spec);
        replay.push(p.episode.clone()).unwrap();
        played.insert(seed, p);
    }
    let solved = played.values().filter(|p| p.episode.success).count();
    assert!((2..=10).contains(&solved), "both endings are exercised: {solved} of 12 solved");
    if let Some(at) = layout.stopped_entry() {
        let entries = played.values().flat_map(|p| &p.vectors).flat_map(|v| v.chunks_exact(layout.vector_len()));
        let stopped = entries.filter(|v| v[at] == 1.0).count();
        assert!(stopped > 0, "some agent's move was stopped");
    }

    let (k, win, vec, state) = (4, spec.layout.window_len(), spec.layout.vector_len(), STATE_CHANNELS * 14 * 12);
    let mut out = Batch::default();
    let mut rng = Rng::new(99);
    let (mut from_zero, mut padded, mut terminal, mut burned) = (0, 0, 0, 0);
    for _ in 0..20 {
        replay.sample(&spec, &mut rng, &mut out).unwrap();
        assert_eq!((out.b, out.t, out.k, out.grid_hw), (16, t, k, (12, 14)));
        assert_eq!(out.windows.len(), 16 * (t + 1) * k * win);
        assert_eq!(out.states.len(), 16 * (t + 1) * state);
        for (row, origin) in out.origins.iter().enumerate() {
            let p = &played[&origin.weights_version];
            let len = p.episode.len();
            let a = origin.start;
            assert_eq!(origin.len, len);
            assert!(a < len);
            from_zero += (a == 0) as usize;
            for j in 0..=t {
                let time = (a + j).min(len);
                let slot = row * (t + 1) + j;
                assert_eq!(
                    &out.windows[slot * k * win..(slot + 1) * k * win],
                    &p.windows[time][..],
                    "windows {row} {j}"
                );
                assert_eq!(&out.vectors[slot * k * vec..(slot + 1) * k * vec], &p.vectors[time][..], "vectors");
                assert_eq!(&out.masks[slot * k * 5..(slot + 1) * k * 5], &p.masks[time][..], "masks");
                assert_eq!(&out.states[slot * state..(slot + 1) * state], &p.states[time][..], "states");
                if j == t {
                    continue;
                }
                let (step, at) = (a + j, row * t + j);
                let agents = at * k..(at + 1) * k;
                if step < len {
                    assert_eq!(&out.actions[agents.clone()], &p.actions[step][..]);
                    assert_eq!(&out.rewards[agents.clone()], &p.rewards[step][..]);
                    assert_eq!(&out.on_goal[agents], &p.on_goal[step][..], "on goal after step {step}");
                    assert_eq!(out.team_rewards[at], p.team[step]);
                    let ends = step + 1 == len && p.episode.success;
                    assert_eq!(out.terminal[at], if ends { 1.0 } else { 0.0 });
                    let burn = a > 0 && j < spec.burn_in;
                    assert_eq!(out.loss_mask[at], if burn { 0.0 } else { 1.0 });
                    terminal += ends as usize;
                    burned += burn as usize;
                } else {
                    padded += 1;
                    assert_eq!(out.loss_mask[at], 0.0);
                    assert_eq!(out.terminal[at], 0.0);
                    assert_eq!((out.rewards[at * k], out.team_rewards[at], out.actions[at * k]), (0.0, 0.0, 0));
                    assert_eq!(out.on_goal[at * k], 0.0);
                }
            }
        }
    }
    assert!(from_zero > 0 && padded > 0 && terminal > 0 && burned > 0, "{from_zero} {padded} {terminal} {burned}");
}

/// `train.progress_reward`: the same draws as without it, every tensor the
/// same but the individual rewards, which gain `c` per step closer to the
/// own goal and lose it per step farther, by the grid's shortest paths;
/// with `progress_in_team_reward` the team reward gains their sum.
#[test]
fn the_progress_reward_pays_steps_along_the_shortest_path() {
    let plain = spec(16, 3, 6);
    let shaped = SampleSpec { progress_reward: 0.25, ..plain };
    let team = SampleSpec { progress_in_team_reward: true, ..shaped };
    let mut replay = Replay::new(100);
    let mut tables = HashMap::new();
    for seed in 0..8u64 {
        let world = WorldSpec { width: 12, height: 12, density: 0.25, agents: 3 };
        let instance = world.generate(&mut Rng::derive(5, seed)).unwrap();
        let dist: Vec<Vec<u32>> = instance.goals.iter().map(|&g| instance.grid.distances(g)).collect();
        replay.push(play(&instance, 40, 0.6, seed, &plain).episode).unwrap();
        tables.insert(seed, dist);
    }
    let (mut a, mut b, mut c) = (Batch::default(), Batch::default(), Batch::default());
    let (mut closer, mut farther, mut level) = (0, 0, 0);
    for round in 0..10 {
        replay.sample(&plain, &mut Rng::new(round), &mut a).unwrap();
        replay.sample(&shaped, &mut Rng::new(round), &mut b).unwrap();
        replay.sample(&team, &mut Rng::new(round), &mut c).unwrap();
        assert_eq!((&b.rewards, &b.windows), (&c.rewards, &c.windows), "the team switch moves only the team reward");
        assert_eq!(a.origins, b.origins, "the same draws");
        assert_eq!((&a.windows, &a.states, &a.actions), (&b.windows, &b.states, &b.actions));
        assert_eq!((&a.team_rewards, &a.terminal, &a.loss_mask), (&b.team_rewards, &b.terminal, &b.loss_mask));
        let (t, k) = (a.t, a.k);
        for (row, origin) in a.origins.iter().enumerate() {
            let episode = replay_episode(&replay, origin.weights_version);
            let dist = &tables[&origin.weights_version];
            for j in 0..t {
                let (step, at) = (origin.start + j, (row * t + j) * k);
                let mut team_gain = 0.0;
                assert_eq!(dist.len(), k);
                for (i, d) in dist.iter().enumerate() {
                    let gained = if step < origin.len {
                        let (from, to) = (episode.positions_at(step)[i], episode.positions_at(step + 1)[i]);
                        d[from as usize] as f32 - d[to as usize] as f32
                    } else {
                        0.0
                    };
                    assert!([-1.0, 0.0, 1.0].contains(&gained));
                    closer += (gained > 0.0) as usize;
                    farther += (gained < 0.0) as usize;
                    level += (gained == 0.0 && step < origin.len) as usize;
                    assert_eq!(b.rewards[at + i], a.rewards[at + i] + 0.25 * gained, "row {row} step {step} agent {i}");
                    assert_eq!((a.progress[at + i], b.progress[at + i]), (0.0, 0.25 * gained), "the part kept apart");
                    team_gain += 0.25 * gained;
                }
                let team_at = row * t + j;
                assert!((c.team_rewards[team_at] - (a.team_rewards[team_at] + team_gain)).abs() < 1e-5, "row {row} step {step}");
            }
        }
    }
    assert!(closer > 0 && farther > 0 && level > 0, "{closer} {farther} {level}");
}

/// The stored episode an origin came from, found by its tag.
fn replay_episode(replay: &Replay, version: u64) -> &Episode {
    replay.iter().find(|e| e.weights_version == version).unwrap()
}

/// A corridor `.....`: the agent walks from x = 0 to its goal at x = 3
/// (three steps, success), or is cut after `cap` steps.
fn corridor(cap: u32) -> Episode {
    let instance = Instance::from_xy(Grid::open(5, 1), &[(0, 0)], &[(3, 0)]);
    let mut env = Env::new(&instance, cap);
    let mut recorder = EpisodeRecorder::new(&env, 0, 1);
    while !env.is_done() {
        let step = env.step(&[Action::Right]);
        recorder.record(&[Action::Right], &env, step.team_reward);
    }
    recorder.finish(&env)
}

/// One batch row, per step (`t`) or per observation slot (`t + 1`).
#[derive(Clone, Debug, PartialEq)]
struct Row {
    mask: Vec<f32>,
    term: Vec<f32>,
    actions: Vec<u32>,
    rewards: Vec<f32>,
    team: Vec<f32>,
    /// The agent's cell per slot, read off the state's agent channel.
    cells: Vec<usize>,
}

/// The rows of a one-agent batch, keyed by their start.
fn rows_by_start(out: &Batch) -> HashMap<usize, Row> {
    let (t, cells) = (out.t, out.grid_hw.0 * out.grid_hw.1);
    let mut rows = HashMap::new();
    for (row, origin) in out.origins.iter().enumerate() {
        let steps = row * t..(row + 1) * t;
        let entry = Row {
            mask: out.loss_mask[steps.clone()].to_vec(),
            term: out.terminal[steps.clone()].to_vec(),
            actions: out.actions[steps.clone()].to_vec(),
            rewards: out.rewards[steps.clone()].to_vec(),
            team: out.team_rewards[steps].to_vec(),
            cells: (0..=t)
                .map(|j| {
                    let s = &out.states[(row * (t + 1) + j) * STATE_CHANNELS * cells..][cells..2 * cells];
                    s.iter().position(|&v| v == 1.0).unwrap()
                })
                .collect(),
        };
        if let Some(seen) = rows.insert(origin.start, entry.clone()) {
            assert_eq!(seen, entry, "one start, one row");
        }
    }
    rows
}

#[test]
fn padding_burn_in_and_terminal_at_the_ends_of_an_episode() {
    let mut replay = Replay::new(10);
    replay.push(corridor(10)).unwrap();
    let spec = SampleSpec { index: AgentIndex::Zeros, ..spec(64, 1, 3) };
    let mut out = Batch::default();
    replay.sample(&spec, &mut Rng::new(1), &mut out).unwrap();
    let rows = rows_by_start(&out);
    assert_eq!(rows.len(), 3, "every start 0..T is drawn");
    // a = 0: no burn-in, the LSTM's zero state is exact.
    let r = &rows[&0];
    assert_eq!(r.mask, [1.0, 1.0, 1.0, 0.0]);
    assert_eq!(r.term, [0.0, 0.0, 1.0, 0.0]);
    assert_eq!(r.actions, [4, 4, 4, 0]);
    assert_eq!(r.rewards, [-0.3, -0.3, 20.0, 0.0]);
    assert_eq!(r.team, [-0.3, -0.3, 20.0, 0.0]);
    assert_eq!(r.cells, [0, 1, 2, 3, 3], "slot 3 is the next observation of the last step; then padding");
    // a = 1: step 1 is burn-in, step 2 trains and ends the episode.
    let r = &rows[&1];
    assert_eq!(r.mask, [0.0, 1.0, 0.0, 0.0]);
    assert_eq!(r.term, [0.0, 1.0, 0.0, 0.0]);
    assert_eq!(r.actions, [4, 4, 0, 0]);
    assert_eq!(r.cells, [1, 2, 3, 3, 3]);
    // a = 2: the only real step is burn-in.
    let r = &rows[&2];
    assert_eq!(r.mask, [0.0; 4]);
    assert_eq!(r.term, [1.0, 0.0, 0.0, 0.0]);
    assert_eq!(r.cells, [2, 3, 3, 3, 3]);
    // Padding repeats the last timestep exactly, in every tensor.
    let (t, k, win) = (out.t, out.k, spec.layout.window_len());
    let row = out.origins.iter().position(|o| o.start == 2).unwrap();
    let slot = |j: usize| (row * (t + 1) + j) * k * win..(row * (t + 1) + j + 1) * k * win;
    for j in 2..=t {
        assert_eq!(out.windows[slot(1)], out.windows[slot(j)]);
    }
    let m = |j: usize| &out.masks[(row * (t + 1) + j) * 5..(row * (t + 1) + j + 1) * 5];
    assert_eq!(m(1), &[1.0, 0.0, 0.0, 1.0, 1.0], "at x = 3 of 5: stay, left, right");
    assert_eq!(m(4), m(1));

    // Cut at the cap: nothing is terminal, the last step bootstraps from
    // the real timestep 2.
    let mut replay = Replay::new(10);
    let cut = corridor(2);
    assert!(!cut.success && cut.len() == 2);
    replay.push(cut).unwrap();
    replay.sample(&spec, &mut Rng::new(2), &mut out).unwrap();
    let rows = rows_by_start(&out);
    let r = &rows[&0];
    assert_eq!(r.mask, [1.0, 1.0, 0.0, 0.0]);
    assert_eq!(r.term, [0.0; 4]);
    assert_eq!(r.cells, [0, 1, 2, 2, 2]);
    assert_eq!(rows[&1].term, [0.0; 4]);
    assert_eq!(rows[&1].mask, [0.0; 4], "its one real step is burn-in");
}

/// The corridor walked to the goal at x = 3, then lingering: one step on
/// (`Right`, off the goal) or two (`Right`, `Left`, back on it).
fn lingering_corridor(back: bool) -> Episode {
    let instance = Instance::from_xy(Grid::open(5, 1), &[(0, 0)], &[(3, 0)]);
    let mut env = Env::new(&instance, 10);
    let mut recorder = EpisodeRecorder::new(&env, 0, 1);
    let mut plan = vec![Action::Right; 4];
    if back {
        plan.push(Action::Left);
    }
    for (i, &a) in plan.iter().enumerate() {
        if i == 3 {
            env.linger(plan.len() as u32 - 3);
        }
        let step = env.step(&[a]);
        recorder.record(&[a], &env, step.team_reward);
    }
    assert!(env.is_done());
    recorder.finish(&env)
}

#[test]
fn a_lingering_episode_is_terminal_only_if_it_ends_on_the_goal() {
    let spec = SampleSpec { index: AgentIndex::Zeros, ..spec(64, 0, 6) };
    let mut out = Batch::default();
    for (back, last_term) in [(false, 0.0), (true, 1.0)] {
        let episode = lingering_corridor(back);
        assert!(episode.success, "it was solved at step 3");
        let mut replay = Replay::new(10);
        replay.push(episode.clone()).unwrap();
        replay.sample(&spec, &mut Rng::new(3), &mut out).unwrap();
        let r = &rows_by_start(&out)[&0];
        let len = episode.len();
        let mut want = vec![0.0; 6];
        want[len - 1] = last_term;
        assert_eq!(r.term, want, "back on the goal: {back}");
        assert_eq!(r.rewards[..len], [-0.3, -0.3, 20.0, -0.3, -0.3][..len], "no second +20");
        let on_goal: Vec<f32> = out.on_goal[..len].to_vec();
        assert_eq!(on_goal, [0.0, 0.0, 1.0, 0.0, 1.0][..len]);
    }
}

#[test]
fn eviction_drops_the_oldest_episodes() {
    let grid = Grid::open(6, 6);
    let mut replay = Replay::new(3);
    for v in 0..5 {
        replay.push(idle(grid.clone(), 2, 10 + v as u32, v)).unwrap();
    }
    let versions: Vec<u64> = replay.iter().map(|e| e.weights_version).collect();
    assert_eq!(versions, [2, 3, 4]);
    assert_eq!(replay.len(), 3);
    assert_eq!(replay.steps(), 12 + 13 + 14);
    let episode_bytes: usize = replay.iter().map(Episode::bytes).sum();
    assert_eq!(replay.bytes(), episode_bytes + 3 * 16, "episodes plus a 16-byte index entry each");

    // Sequence numbers keep counting across evictions.
    let mut out = Batch::default();
    replay.sample(&spec(32, 0, 4), &mut Rng::new(5), &mut out).unwrap();
    for o in &out.origins {
        assert_eq!(o.seq, o.weights_version);
    }

    // A step cap evicts too, but keeps the newest even when it alone is over.
    let mut replay = Replay::new(100).with_max_steps(50);
    for v in 0..3 {
        replay.push(idle(grid.clone(), 1, 20, v)).unwrap();
    }
    assert_eq!((replay.len(), replay.steps()), (2, 40));
    assert_eq!(replay.iter().next().unwrap().weights_version, 1);
    replay.push(idle(grid.clone(), 1, 60, 9)).unwrap();
    assert_eq!((replay.len(), replay.steps()), (1, 60));

    // An episode solved at reset holds no transition: not stored.
    let solved = Instance::from_xy(grid.clone(), &[(1, 1)], &[(1, 1)]);
    let env = Env::new(&solved, 10);
    replay.push(EpisodeRecorder::new(&env, 0, 2).finish(&env)).unwrap();
    assert_eq!(replay.len(), 1);

    // A corrupt one is refused and changes nothing.
    let mut bad = idle(grid.clone(), 1, 5, 7);
    bad.positions[3] = 35;
    let err = replay.push(bad).unwrap_err();
    assert!(matches!(err, ReplayError::Episode(_)), "{err}");
    assert!(err.to_string().contains("positions"), "{err}");
    assert_eq!((replay.len(), replay.steps()), (1, 60));

    replay.clear();
    assert!(replay.is_empty() && replay.steps() == 0 && replay.bytes() == 0);
    assert_eq!(replay.sample(&spec(1, 0, 1), &mut Rng::new(0), &mut out), Err(ReplayError::Empty));
}

#[test]
fn sampling_weighs_episodes_by_length() {
    let grid = Grid::open(8, 8);
    let mut replay = Replay::new(10);
    replay.push(idle(grid.clone(), 1, 10, 0)).unwrap();
    replay.push(idle(grid.clone(), 1, 30, 1)).unwrap();
    let spec = spec(100, 0, 1);
    let mut out = Batch::default();
    let mut rng = Rng::new(2024);
    let mut starts = [vec![0u32; 10], vec![0u32; 30]];
    for _ in 0..200 {
        replay.sample(&spec, &mut rng, &mut out).unwrap();
        for o in &out.origins {
            starts[o.weights_version as usize][o.start] += 1;
        }
    }
    let long: u32 = starts[1].iter().sum();
    let frac = long as f64 / 20_000.0;
    // Binomial standard deviation ~0.003; the bound is ~7 of them.
    assert!((frac - 0.75).abs() < 0.02, "long episode drawn {frac:.3} of the time, expected 0.75");
    // Within an episode every start is equally likely: 500 expected each
    // (standard deviation ~22).
    for (v, counts) in starts.iter().enumerate() {
        for (a, &c) in counts.iter().enumerate() {
            assert!((400..=600).contains(&c), "episode {v}, start {a}: {c} draws, expected about 500");
        }
    }
}

#[test]
fn one_shape_per_batch() {
    let mut replay = Replay::new(10);
    let small = Shape { agents: 1, width: 8, height: 8 };
    let pair = Shape { agents: 2, width: 8, height: 8 };
    let wide = Shape { agents: 2, width: 9, height: 8 };
    replay.push(idle(Grid::open(8, 8), 1, 10, 0)).unwrap();
    replay.push(idle(Grid::open(8, 8), 2, 30, 1)).unwrap();
    replay.push(idle(Grid::open(9, 8), 2, 20, 2)).unwrap();
    let shapes: Vec<_> = replay.shapes().collect();
    assert_eq!(shapes, [(small, 1, 10), (pair, 1, 30), (wide, 1, 20)]);
    let shape_of = [small, pair, wide];

    let spec = spec(4, 1, 2);
    let mut out = Batch::default();
    let mut rng = Rng::new(8);
    let mut first = [0u32; 3];
    for _ in 0..3000 {
        replay.sample(&spec, &mut rng, &mut out).unwrap();
        let shape = shape_of[out.origins[0].weights_version as usize];
        first[out.origins[0].weights_version as usize] += 1;
        for o in &out.origins {
            assert_eq!(shape_of[o.weights_version as usize], shape, "one shape per batch");
        }
        assert_eq!((out.k, out.grid_hw), (shape.agents, (shape.height as usize, shape.width as usize)));
        let slots = 4 * (out.t + 1);
        assert_eq!(out.windows.len(), slots * shape.agents * spec.layout.window_len());
        assert_eq!(out.states.len(), slots * STATE_CHANNELS * (shape.width * shape.height) as usize);
    }
    // Batch shapes are drawn by steps: 10 / 30 / 20 of 60.
    for (n, expected) in [(0, 500.0), (1, 1500.0), (2, 1000.0)] {
        assert!((first[n] as f64 - expected).abs() < 0.2 * expected, "{first:?}");
    }

    replay.sample_shape(wide, &spec, &mut rng, &mut out).unwrap();
    assert!(out.origins.iter().all(|o| o.weights_version == 2));
    let missing = Shape { agents: 3, width: 8, height: 8 };
    assert_eq!(replay.sample_shape(missing, &spec, &mut rng, &mut out), Err(ReplayError::NoShape(missing)));
}

#[test]
fn bad_sample_specs_are_refused() {
    let mut replay = Replay::new(10);
    replay.push(idle(Grid::open(8, 8), 3, 10, 0)).unwrap();
    let mut out = Batch::default();
    let mut rng = Rng::new(0);
    let mut try_spec = |s: SampleSpec| replay.sample(&s, &mut rng, &mut out).map_err(|e| (e.to_string(), e));
    assert_eq!(try_spec(spec(0, 1, 1)).unwrap_err().1, ReplayError::NoRows);
    assert_eq!(try_spec(spec(1, 1, 0)).unwrap_err().1, ReplayError::NoSteps);
    let narrow = SampleSpec { layout: ObsLayout::new(11, 2), ..spec(1, 1, 1) };
    let (msg, _) = try_spec(narrow).unwrap_err();
    assert!(msg.contains("3 agents") && msg.contains("width 2"), "{msg}");
    let zeros = SampleSpec { index: AgentIndex::Zeros, ..narrow };
    assert!(try_spec(zeros).is_ok(), "a zero index has no width limit");
    let even = SampleSpec { layout: ObsLayout::new(10, 8), ..spec(1, 1, 1) };
    assert!(try_spec(even).unwrap_err().0.contains("10"));
    for huge in [spec(usize::MAX / 2, 1, 1), spec(1, usize::MAX, 1), spec(1 << 20, 1 << 20, 1)] {
        assert!(matches!(try_spec(huge).unwrap_err().1, ReplayError::TooLarge { .. }));
    }
}

#[test]
fn steady_state_sampling_reuses_the_batch_buffers() {
    let mut replay = Replay::new(10);
    for v in 0..4 {
        replay.push(idle(Grid::open(10, 10), 4, 20 + v as u32, v)).unwrap();
    }
    let spec = spec(8, 2, 6);
    let mut out = Batch::default();
    let mut rng = Rng::new(3);
    replay.sample(&spec, &mut rng, &mut out).unwrap();
    let before = (out.windows.as_ptr(), out.states.as_ptr(), out.masks.as_ptr(), out.loss_mask.as_ptr());
    for _ in 0..10 {
        replay.sample(&spec, &mut rng, &mut out).unwrap();
    }
    let after = (out.windows.as_ptr(), out.states.as_ptr(), out.masks.as_ptr(), out.loss_mask.as_ptr());
    assert_eq!(before, after);
}

#[test]
fn the_replay_file_round_trips_and_names_what_is_wrong() {
    use cpl_learner::replay_file::{ReplayFileError, decode, encode};
    let path = std::path::Path::new("runs/x/replay.bin");
    let spec = spec(4, 2, 4);
    let mut replay = Replay::new(100);
    for seed in 0..6u64 {
        let world = WorldSpec { width: 9, height: 7, density: 0.2, agents: 3 };
        let instance = world.generate(&mut Rng::derive(5, seed)).unwrap();
        replay.push(play(&instance, 25, 0.8, seed, &spec).episode).unwrap();
    }
    replay.push(lingering_corridor(true)).unwrap();
    let bytes = encode(&replay);
    let back = decode(&bytes, path, 100).unwrap();
    assert_eq!(back.len(), 7);
    assert!(back.iter().eq(replay.iter()), "every field of every episode, in order");
    assert_eq!(decode(&bytes, path, 3).unwrap().len(), 3, "the capacity applies on load");

    let err = |bytes: &[u8]| decode(bytes, path, 100).unwrap_err();
    assert!(matches!(err(b"PK\x03\x04 not a replay"), ReplayFileError::Magic { .. }));
    let cut = err(&bytes[..bytes.len() - 5]);
    assert!(matches!(cut, ReplayFileError::Corrupt { episode: 6, .. }), "{cut}");
    assert!(cut.to_string().contains("runs/x/replay.bin: episode 6"), "{cut}");
    let mut extra = bytes.clone();
    extra.push(0);
    assert!(err(&extra).to_string().contains("1 bytes after the last of 7 episodes"));
    // The first episode's first action (after its 8-byte length, version,
    // flags, grid, goals and step count) set to 9.
    let first = &replay.iter().next().unwrap();
    let (k, cells, t) = (first.num_agents(), first.grid.num_cells(), first.len());
    let actions_at = 16 + 8 + 8 + 3 + 8 + cells + 4 + 4 * k + 4 + 4 * (t + 1) * k;
    let mut bad = bytes.clone();
    bad[actions_at] = 9;
    let e = err(&bad);
    assert!(e.to_string().contains("episode 0") && e.to_string().contains("action index 9"), "{e}");
    // A position moved onto another agent's: decoded, then refused by validation.
    let mut bad = bytes.clone();
    let positions_at = actions_at - 4 * (t + 1) * k;
    let second_agent = bad[positions_at + 4..positions_at + 8].to_vec();
    bad[positions_at..positions_at + 4].copy_from_slice(&second_agent);
    let e = err(&bad);
    assert!(matches!(e, ReplayFileError::Refused { episode: 0, .. }), "{e}");
}
