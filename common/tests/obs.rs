//! Observation encoding, checked cell by cell on hand-built examples.

use cpl_common::grid::{Action, Cell, Grid, UNREACHABLE};
use cpl_common::obs::{HEURISTIC_CHANNELS, OBS_CHANNELS, ObsError, STATE_CHANNELS, VECTOR_BASE, project};
use cpl_common::{AgentIndex, ObsLayout, Observer};

type Xy = (u32, u32);

/// A channel drawn as text: `#` is 1.0, `.` is 0.0.
fn pat(rows: &[&str]) -> Vec<f32> {
    rows.iter().flat_map(|r| r.bytes().map(|b| if b == b'#' { 1.0 } else { 0.0 })).collect()
}

/// A channel as text, for readable failure messages.
fn draw(ch: &[f32], side: usize) -> Vec<String> {
    ch.chunks(side)
        .map(|row| {
            row.iter()
                .map(|&v| match v {
                    0.0 => '.',
                    1.0 => '#',
                    _ => '?',
                })
                .collect()
        })
        .collect()
}

fn cells(grid: &Grid, xys: &[Xy]) -> Vec<Cell> {
    xys.iter().map(|&(x, y)| grid.cell(x, y)).collect()
}

struct Encoded {
    fov: usize,
    windows: Vec<f32>,
    vectors: Vec<f32>,
    layout: ObsLayout,
}

impl Encoded {
    fn channel(&self, agent: usize, c: usize) -> &[f32] {
        let area = self.fov * self.fov;
        let base = agent * self.layout.window_len() + c * area;
        &self.windows[base..base + area]
    }

    fn vector(&self, agent: usize) -> &[f32] {
        let n = self.layout.vector_len();
        &self.vectors[agent * n..(agent + 1) * n]
    }

    #[track_caller]
    fn assert_channel(&self, agent: usize, c: usize, rows: &[&str]) {
        let got = draw(self.channel(agent, c), self.fov);
        let want: Vec<String> = rows.iter().map(|s| s.to_string()).collect();
        assert_eq!(got, want, "agent {agent}, channel {c}");
        // Only exact 0.0 and 1.0 values are drawn.
        assert_eq!(self.channel(agent, c), &pat(rows)[..]);
    }
}

fn encode(grid: &Grid, layout: ObsLayout, pos: &[Cell], goals: &[Cell], index: AgentIndex) -> Encoded {
    let mut obs = Observer::new(grid, layout).unwrap();
    let k = pos.len();
    let mut windows = vec![f32::NAN; k * layout.window_len()];
    let mut vectors = vec![f32::NAN; k * layout.vector_len()];
    obs.encode(pos, goals, &none(pos.len()), index, &mut windows, &mut vectors).unwrap();
    Encoded { fov: layout.fov, windows, vectors, layout }
}

/// No agent has reached its goal yet.
fn none(k: usize) -> Vec<bool> {
    vec![false; k]
}

#[track_caller]
fn assert_vec_close(got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{got:?} != {want:?}");
    }
}

#[test]
fn layout_sizes() {
    let d = ObsLayout::default();
    assert_eq!((d.fov, d.index_width), (11, 8));
    assert_eq!(d.window_len(), OBS_CHANNELS * 121);
    assert_eq!(d.vector_len(), VECTOR_BASE + 8);
    assert_eq!((OBS_CHANNELS, STATE_CHANNELS, VECTOR_BASE), (4, 3, 4));
    let l = ObsLayout::new(3, 0);
    assert_eq!((l.window_len(), l.vector_len()), (36, 4));
}

#[test]
fn heuristic_channels_by_hand() {
    // The goal G at (0, 2) is reached from the agent A at (1, 0) by going
    // left and down: distances 3 at A, 2 at (0, 0), 1 at (0, 1).
    //   . A .
    //   . @ .
    //   G @ .
    let g = Grid::from_ascii(&["...", ".@.", ".@."]);
    let lay = ObsLayout { heuristic_channels: true, ..ObsLayout::new(3, 1) };
    assert_eq!(lay.window_len(), (OBS_CHANNELS + HEURISTIC_CHANNELS) * 9);
    let e = encode(&g, lay, &cells(&g, &[(1, 0)]), &cells(&g, &[(0, 2)]), AgentIndex::Zeros);
    // The window's top row is off the map; its centre is the agent.
    e.assert_channel(0, 0, &["###", "...", ".#."]);
    e.assert_channel(0, 3, &["...", "...", "#.."]); // the goal, projected
    e.assert_channel(0, 4, &["...", "...", "..#"]); // up: from (2, 1) to (2, 0)
    e.assert_channel(0, 5, &["...", "#..", "#.."]); // down: (0, 0) and (0, 1)
    e.assert_channel(0, 6, &["...", ".##", "..."]); // left: A and (2, 0)
    e.assert_channel(0, 7, &["...", "...", "..."]); // right: never closer
    // On its goal, no move gets closer; an unreachable goal shows nothing.
    let on_goal = encode(&g, lay, &cells(&g, &[(0, 2)]), &cells(&g, &[(0, 2)]), AgentIndex::Zeros);
    let walled = Grid::from_ascii(&["..@.", "..@."]);
    let apart = encode(&walled, lay, &cells(&walled, &[(0, 0)]), &cells(&walled, &[(3, 1)]), AgentIndex::Zeros);
    for c in OBS_CHANNELS..OBS_CHANNELS + HEURISTIC_CHANNELS {
        assert_eq!(on_goal.channel(0, c)[4], 0.0, "channel {c} at the goal");
        apart.assert_channel(0, c, &["...", "...", "..."]);
    }
}

#[test]
fn the_heuristic_vector_is_the_window_centre_of_the_heuristic_channels() {
    // The world of `heuristic_channels_by_hand`: from A only left gets closer.
    let g = Grid::from_ascii(&["...", ".@.", ".@."]);
    let lay = ObsLayout { heuristic_vector: true, ..ObsLayout::new(3, 2) };
    assert_eq!((lay.window_len(), lay.vector_base(), lay.vector_len()), (OBS_CHANNELS * 9, VECTOR_BASE + 4, 10));
    let (a, goal) = (cells(&g, &[(1, 0)]), cells(&g, &[(0, 2)]));
    let mut obs = Observer::new(&g, lay).unwrap();
    let (mut w, mut v) = (vec![0.0; lay.window_len()], vec![f32::NAN; lay.vector_len()]);
    obs.encode(&a, &goal, &[true], AgentIndex::OneHot, &mut w, &mut v).unwrap();
    // [ux, uy, dist, up, down, left, right, arrived, index...]
    let d = 5f32.sqrt();
    assert_eq!(v, [-1.0 / d, 2.0 / d, d, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0]);
    // On the goal, and where the goal cannot be reached, no move gets closer.
    obs.encode(&goal, &goal, &[false], AgentIndex::Zeros, &mut w, &mut v).unwrap();
    assert_eq!(&v[3..], &[0.0; 7]);
    let walled = Grid::from_ascii(&["..@.", "..@."]);
    let mut obs = Observer::new(&walled, lay).unwrap();
    obs.encode(&cells(&walled, &[(0, 0)]), &cells(&walled, &[(3, 1)]), &[false], AgentIndex::Zeros, &mut w, &mut v)
        .unwrap();
    assert_eq!(&v[3..7], &[0.0; 4]);
}

#[test]
fn the_stopped_entry_sits_before_arrived_and_is_set_apart_from_encode() {
    use cpl_common::{Env, Instance, Outcome};
    // Two agents asking for the free cell between them: both are stopped.
    let g = Grid::from_ascii(&["...", "..."]);
    let lay = ObsLayout { stopped_vector: true, ..ObsLayout::new(3, 2) };
    assert_eq!((lay.vector_base(), lay.vector_len(), lay.stopped_entry()), (VECTOR_BASE + 1, 7, Some(3)));
    assert_eq!(ObsLayout::new(3, 2).stopped_entry(), None);
    let mut env = Env::new(&Instance::from_xy(g.clone(), &[(0, 0), (2, 0)], &[(0, 1), (2, 1)]), 10);
    env.step(&[Action::Right, Action::Left]);
    assert_eq!(env.outcomes(), [Outcome::Blocked, Outcome::Blocked]);
    let mut obs = Observer::new(&g, lay).unwrap();
    let mut w = vec![0.0; 2 * lay.window_len()];
    let mut v = vec![f32::NAN; 2 * lay.vector_len()];
    obs.encode(env.positions(), env.goals(), env.arrived(), AgentIndex::OneHot, &mut w, &mut v).unwrap();
    // [ux, uy, dist, stopped, arrived, index...]: encode leaves it at 0.
    assert_eq!(&v[3..7], &[0.0, 0.0, 1.0, 0.0]);
    let stopped: Vec<bool> = env.outcomes().iter().map(|o| o.stopped()).collect();
    obs.encode_stopped(&stopped, &mut v).unwrap();
    assert_eq!((&v[3..7], &v[10..14]), (&[1.0, 0.0, 1.0, 0.0][..], &[1.0, 0.0, 0.0, 1.0][..]));
    assert_eq!(obs.encode_stopped(&[true], &mut v), Err(ObsError::Stopped { agents: 2, stopped: 1 }));
    // Without the entry there is nothing to set.
    let plain = Observer::new(&g, ObsLayout::new(3, 2)).unwrap();
    let mut untouched = vec![0.5; 2 * ObsLayout::new(3, 2).vector_len()];
    plain.encode_stopped(&[true, true], &mut untouched).unwrap();
    assert!(untouched.iter().all(|&x| x == 0.5));
}

#[test]
fn following_the_heuristic_walks_a_shortest_path() {
    use cpl_common::{Rng, WorldSpec};
    for seed in 0..10 {
        let spec = WorldSpec { width: 20, height: 20, density: 0.3, agents: 4 };
        let w = spec.generate(&mut Rng::new(seed)).unwrap();
        let lay = ObsLayout { heuristic_channels: true, ..ObsLayout::new(11, 4) };
        let mut obs = Observer::new(&w.grid, lay).unwrap();
        let (mut win, mut vec) = (vec![0.0; lay.window_len()], vec![0.0; lay.vector_len()]);
        for (&start, &goal) in w.starts.iter().zip(&w.goals) {
            let mut at = start;
            let mut steps = 0;
            while at != goal {
                obs.encode(&[at], &[goal], &[false], AgentIndex::Zeros, &mut win, &mut vec).unwrap();
                let centre = |a: usize| win[(OBS_CHANNELS + a) * 121 + 5 * 11 + 5];
                let a = (0..HEURISTIC_CHANNELS).find(|&a| centre(a) == 1.0).expect("a move that gets closer");
                at = w.grid.apply(at, Action::ALL[1 + a]).expect("onto a free cell");
                steps += 1;
                assert!(steps <= 400, "seed {seed}: no arrival");
            }
            assert_eq!(steps, w.grid.distances(goal)[start as usize], "seed {seed}");
        }
    }
}

// ---------------------------------------------------------------- channel 0, channel 1

const MAP5X4: [&str; 4] = ["..@..", "....@", "@....", "...@."];

#[test]
fn obstacles_and_off_map_cells_at_corners_and_edges() {
    let g = Grid::from_ascii(&MAP5X4);
    let lay = ObsLayout::new(3, 8);
    let pos = cells(&g, &[(0, 0), (4, 0), (4, 3), (0, 3), (1, 0)]);
    let goals = cells(&g, &[(2, 2), (3, 2), (1, 1), (1, 2), (2, 3)]);
    let e = encode(&g, lay, &pos, &goals, AgentIndex::Zeros);
    e.assert_channel(0, 0, &["###", "#..", "#.."]); // top-left corner
    e.assert_channel(1, 0, &["###", "..#", ".##"]); // top-right corner, obstacle (4,1)
    e.assert_channel(2, 0, &["..#", "#.#", "###"]); // bottom-right corner, obstacle (3,3)
    e.assert_channel(3, 0, &["##.", "#..", "###"]); // bottom-left corner, obstacle (0,2)
    e.assert_channel(4, 0, &["###", "..#", "..."]); // top edge, obstacle (2,0)
    // Agents 0 and 4 are neighbours; nobody sees itself.
    e.assert_channel(0, 1, &["...", "..#", "..."]);
    e.assert_channel(4, 1, &["...", "#..", "..."]);
    for a in 1..4 {
        e.assert_channel(a, 1, &["...", "...", "..."]);
    }
}

#[test]
fn obstacles_with_a_wide_window_at_a_corner() {
    let g = Grid::from_ascii(&MAP5X4);
    let lay = ObsLayout::new(5, 1);
    let e = encode(&g, lay, &cells(&g, &[(0, 0)]), &cells(&g, &[(4, 3)]), AgentIndex::OneHot);
    e.assert_channel(0, 0, &["#####", "#####", "##..#", "##...", "###.."]);
    e.assert_channel(0, 1, &["....."; 5]);
    e.assert_channel(0, 2, &["....."; 5]);
    // Goal (4,3): offset (4,3) projects to (round(2.0), round(1.5)) = (2, 2).
    e.assert_channel(0, 3, &[".....", ".....", ".....", ".....", "....#"]);
}

#[test]
fn window_larger_than_the_map() {
    let g = Grid::from_ascii(&[".."]);
    let lay = ObsLayout::new(5, 2);
    let e = encode(&g, lay, &cells(&g, &[(0, 0), (1, 0)]), &cells(&g, &[(1, 0), (0, 0)]), AgentIndex::OneHot);
    e.assert_channel(0, 0, &["#####", "#####", "##..#", "#####", "#####"]);
    e.assert_channel(1, 0, &["#####", "#####", "#..##", "#####", "#####"]);
    e.assert_channel(0, 1, &[".....", ".....", "...#.", ".....", "....."]);
    e.assert_channel(1, 1, &[".....", ".....", ".#...", ".....", "....."]);
    // Each sees the other's goal, which is its own cell, at the centre.
    e.assert_channel(0, 2, &[".....", ".....", "..#..", ".....", "....."]);
    e.assert_channel(0, 3, &[".....", ".....", "...#.", ".....", "....."]);
    e.assert_channel(1, 3, &[".....", ".....", ".#...", ".....", "....."]);
}

// ---------------------------------------------------------------- all channels

/// 9x9 map, obstacles at (6,4) and (3,6); fov 5.
fn four_agents() -> (Grid, Vec<Cell>, Vec<Cell>) {
    let rows = [
        ".........",
        ".........",
        ".........",
        ".........",
        "......@..",
        ".........",
        "...@.....",
        ".........",
        ".........",
    ];
    let g = Grid::from_ascii(&rows);
    let pos = cells(&g, &[(4, 4), (5, 4), (3, 3), (8, 0)]);
    let goals = cells(&g, &[(4, 5), (8, 8), (0, 4), (4, 3)]);
    (g, pos, goals)
}

#[test]
fn every_channel_of_four_agents() {
    let (g, pos, goals) = four_agents();
    let lay = ObsLayout::new(5, 4);
    let e = encode(&g, lay, &pos, &goals, AgentIndex::OneHot);
    let empty = ["....."; 5];

    // Agent 0 at (4,4), goal (4,5).
    e.assert_channel(0, 0, &[".....", ".....", "....#", ".....", ".#..."]);
    e.assert_channel(0, 1, &[".....", ".#...", "...#.", ".....", "....."]);
    // Goal of 1, offset (4,4) -> (2,2); goal of 2, offset (-4,0) -> (-2,0).
    // Agent 3 is out of sight, so its goal (4,3), inside the window, is not drawn.
    e.assert_channel(0, 2, &[".....", ".....", "#....", ".....", "....#"]);
    e.assert_channel(0, 3, &[".....", ".....", ".....", "..#..", "....."]);
    assert_vec_close(e.vector(0), &[0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0]);

    // Agent 1 at (5,4), goal (8,8).
    e.assert_channel(1, 0, &[".....", ".....", "...#.", ".....", "#...."]);
    e.assert_channel(1, 1, &[".....", "#....", ".#...", ".....", "....."]);
    // Goal of 0 offset (-1,1) inside; goal of 2 offset (-5,0) -> (-2,0).
    e.assert_channel(1, 2, &[".....", ".....", "#....", ".#...", "....."]);
    // Own goal offset (3,4): (round(1.5), 2) = (2, 2).
    e.assert_channel(1, 3, &[".....", ".....", ".....", ".....", "....#"]);
    assert_vec_close(e.vector(1), &[0.6, 0.8, 5.0, 0.0, 0.0, 1.0, 0.0, 0.0]);

    // Agent 2 at (3,3), goal (0,4).
    e.assert_channel(2, 0, &empty);
    e.assert_channel(2, 1, &[".....", ".....", ".....", "...##", "....."]);
    // Goal of 0 offset (1,2) inside; goal of 1 offset (5,5) -> (2,2).
    e.assert_channel(2, 2, &[".....", ".....", ".....", ".....", "...##"]);
    // Own goal offset (-3,1): (-2, round(0.67)) = (-2, 1).
    e.assert_channel(2, 3, &[".....", ".....", ".....", "#....", "....."]);
    let s10 = 10f32.sqrt();
    assert_vec_close(e.vector(2), &[-3.0 / s10, 1.0 / s10, s10, 0.0, 0.0, 0.0, 1.0, 0.0]);

    // Agent 3 at (8,0), in the top-right corner, alone.
    e.assert_channel(3, 0, &["#####", "#####", "...##", "...##", "...##"]);
    e.assert_channel(3, 1, &empty);
    e.assert_channel(3, 2, &empty);
    // Own goal offset (-4,3): (-2, round(1.5)) = (-2, 2).
    e.assert_channel(3, 3, &[".....", ".....", ".....", ".....", "#...."]);
    assert_vec_close(e.vector(3), &[-0.8, 0.6, 5.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
}

#[test]
fn zeros_index_leaves_the_index_empty_and_changes_nothing_else() {
    let (g, pos, goals) = four_agents();
    // Zeros allows more agents than the index width.
    let lay = ObsLayout::new(5, 2);
    let z = encode(&g, lay, &pos, &goals, AgentIndex::Zeros);
    let lay4 = ObsLayout::new(5, 4);
    let o = encode(&g, lay4, &pos, &goals, AgentIndex::OneHot);
    assert_eq!(z.windows, o.windows);
    for a in 0..4 {
        assert_eq!(&z.vector(a)[VECTOR_BASE..], &[0.0, 0.0]);
        assert_eq!(&z.vector(a)[..VECTOR_BASE], &o.vector(a)[..VECTOR_BASE]);
    }
}

#[test]
fn goals_of_visible_agents_sharing_a_projection_cell() {
    // Two neighbours whose far goals project onto the same border cell,
    // and a third agent out of sight.
    let g = Grid::open(20, 20);
    let lay = ObsLayout::new(3, 4);
    let pos = cells(&g, &[(5, 5), (6, 5), (5, 6), (15, 15)]);
    let goals = cells(&g, &[(0, 5), (15, 5), (14, 5), (5, 4)]);
    let e = encode(&g, lay, &pos, &goals, AgentIndex::OneHot);
    e.assert_channel(0, 1, &["...", "..#", ".#."]);
    // (15,5) and (14,5) both project to (1,0); agent 3's goal (5,4) right
    // above is not drawn because agent 3 is not visible.
    e.assert_channel(0, 2, &["...", "..#", "..."]);
    e.assert_channel(0, 3, &["...", "#..", "..."]);
    // Agent 1 at (6,5): sees 0 (goal (0,5): offset (-6,0) -> (-1,0)) and 2
    // (goal (14,5): offset (8,0) -> (1,0)).
    e.assert_channel(1, 1, &["...", "#..", "#.."]);
    e.assert_channel(1, 2, &["...", "#.#", "..."]);
    e.assert_channel(1, 3, &["...", "..#", "..."]);
}

#[test]
fn fov_one_sees_only_its_own_cell() {
    let g = Grid::from_ascii(&["...", "..."]);
    let lay = ObsLayout::new(1, 2);
    let e = encode(&g, lay, &cells(&g, &[(0, 0), (1, 0)]), &cells(&g, &[(2, 1), (0, 0)]), AgentIndex::OneHot);
    for a in 0..2 {
        assert_eq!(e.channel(a, 0), &[0.0]);
        assert_eq!(e.channel(a, 1), &[0.0]);
        assert_eq!(e.channel(a, 2), &[0.0]);
        assert_eq!(e.channel(a, 3), &[1.0], "every goal projects onto the single cell");
    }
}

// ---------------------------------------------------------------- projection

#[test]
fn project_against_hand_computed_cells() {
    let cases: &[(i32, i32, i32, (i32, i32))] = &[
        // Inside the window, unchanged.
        (0, 0, 2, (0, 0)),
        (2, 1, 2, (2, 1)),
        (-2, -2, 2, (-2, -2)),
        (1, -2, 2, (1, -2)),
        // Straight lines.
        (0, -7, 2, (0, -2)),
        (7, 0, 2, (2, 0)),
        (0, 9, 2, (0, 2)),
        (-10, 0, 2, (-2, 0)),
        // Diagonals.
        (5, 5, 2, (2, 2)),
        (-6, -6, 2, (-2, -2)),
        (8, -8, 2, (2, -2)),
        (-3, 3, 2, (-2, 2)),
        (5, -5, 3, (3, -3)),
        // Other rays; halves round away from zero.
        (3, 4, 2, (2, 2)),
        (-3, 4, 2, (-2, 2)),
        (4, -3, 2, (2, -2)),
        (-4, -3, 2, (-2, -2)),
        (3, 1, 2, (2, 1)),
        (5, 2, 2, (2, 1)),
        (-7, 3, 2, (-2, 1)),
        (1, 8, 2, (0, 2)),
        (3, 9, 2, (1, 2)),
        (10, 5, 2, (2, 1)),
        (-9, -2, 2, (-2, 0)),
        (7, 3, 3, (3, 1)),
        (-4, 6, 3, (-2, 3)),
        (4, 10, 3, (1, 3)),
        (10, 5, 3, (3, 2)),
        (-10, -5, 3, (-3, -2)),
        (2, -7, 3, (1, -3)),
        (10, 1, 5, (5, 1)),
        (10, -1, 5, (5, -1)),
        (7, 3, 5, (5, 2)),
        (10, 3, 5, (5, 2)),
        (-10, -3, 5, (-5, -2)),
        (1, 5, 5, (1, 5)),
        // A window of one cell.
        (4, -9, 0, (0, 0)),
    ];
    for &(dx, dy, r, want) in cases {
        assert_eq!(project(dx, dy, r), want, "project({dx}, {dy}, {r})");
    }
}

#[test]
fn project_matches_float_rounding_and_lands_on_the_border() {
    for r in 0..6 {
        for dx in -30..=30 {
            for dy in -30..=30 {
                let (px, py) = project(dx, dy, r);
                let m = dx.abs().max(dy.abs());
                if m <= r {
                    assert_eq!((px, py), (dx, dy));
                    continue;
                }
                // f64::round rounds halves away from zero, as documented.
                let f = |d: i32| (d as f64 * r as f64 / m as f64).round() as i32;
                assert_eq!((px, py), (f(dx), f(dy)), "({dx}, {dy}) r={r}");
                assert_eq!(px.abs().max(py.abs()), r, "on the border");
                assert!(px * dx >= 0 && py * dy >= 0, "same quadrant");
            }
        }
    }
}

#[test]
fn own_goal_projected_in_many_directions() {
    // One agent at the centre of an open 31x31 map; the goal moves around.
    let g = Grid::open(31, 31);
    let (ax, ay) = (15i32, 15i32);
    // (dx, dy, r, hand-computed window cell (wx, wy))
    let cases: &[(i32, i32, usize, (usize, usize))] = &[
        (0, -7, 2, (2, 0)),  // north
        (7, 0, 2, (4, 2)),   // east
        (0, 9, 2, (2, 4)),   // south
        (-10, 0, 2, (0, 2)), // west
        (8, -8, 2, (4, 0)),  // north-east diagonal
        (-6, 6, 2, (0, 4)),  // south-west diagonal
        (3, 4, 2, (4, 4)),   // 1.5 rounds up
        (-7, 3, 2, (0, 3)),  // shallow ray to the west
        (3, 9, 2, (3, 4)),   // steep ray to the south
        (1, 1, 2, (3, 3)),   // inside
        (7, 3, 3, (6, 4)),
        (-4, 6, 3, (1, 6)),
        (10, 5, 3, (6, 5)),
        (-12, -5, 3, (0, 2)), // round(-1.25) = -1
        (13, 2, 5, (10, 6)),  // round(0.77) = 1
        (-14, -7, 5, (0, 2)), // round(-2.5) = -3
    ];
    for &(dx, dy, r, (wx, wy)) in cases {
        let fov = 2 * r + 1;
        let lay = ObsLayout::new(fov, 1);
        let p = g.cell(ax as u32, ay as u32);
        let goal = g.cell((ax + dx) as u32, (ay + dy) as u32);
        let e = encode(&g, lay, &[p], &[goal], AgentIndex::Zeros);
        let ch = e.channel(0, 3);
        let ones: Vec<usize> = (0..ch.len()).filter(|&i| ch[i] == 1.0).collect();
        assert_eq!(ones, vec![wy * fov + wx], "goal offset ({dx}, {dy}), fov {fov}");
        assert_eq!(ch.iter().filter(|&&v| v != 0.0).count(), 1);
        let (px, py) = project(dx, dy, r as i32);
        assert_eq!(((px + r as i32) as usize, (py + r as i32) as usize), (wx, wy), "project agrees");
        // The vector input keeps the true direction and distance.
        let d = ((dx * dx + dy * dy) as f32).sqrt();
        assert_vec_close(e.vector(0), &[dx as f32 / d, dy as f32 / d, d, 0.0, 0.0]);
    }
}

#[test]
fn vector_input_on_the_goal_is_zero() {
    // An agent standing on its goal: unit vector and distance zero, goal at
    // the window centre.
    let g = Grid::open(5, 5);
    let lay = ObsLayout::new(3, 3);
    let p = cells(&g, &[(2, 2), (0, 0)]);
    let goals = cells(&g, &[(2, 2), (4, 0)]);
    let e = encode(&g, lay, &p, &goals, AgentIndex::OneHot);
    assert_eq!(e.vector(0), &[0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
    assert_eq!(e.vector(1), &[1.0, 0.0, 4.0, 0.0, 0.0, 1.0, 0.0]);
    e.assert_channel(0, 3, &["...", ".#.", "..."]);
    e.assert_channel(1, 3, &["...", "..#", "..."]);
}

#[test]
fn the_arrived_flag_follows_the_caller_not_the_position() {
    // The flag is history: an agent back off its goal stays arrived, one
    // standing on it for the first time is whatever the caller says.
    let g = Grid::open(5, 5);
    let lay = ObsLayout::new(3, 2);
    let p = cells(&g, &[(1, 2), (2, 2)]);
    let goals = cells(&g, &[(2, 2), (4, 4)]);
    let mut obs = Observer::new(&g, lay).unwrap();
    let (mut w, mut v) = (vec![0.0; 2 * lay.window_len()], vec![0.0; 2 * lay.vector_len()]);
    for arrived in [[false, false], [true, false], [false, true], [true, true]] {
        obs.encode(&p, &goals, &arrived, AgentIndex::Zeros, &mut w, &mut v).unwrap();
        let flags: Vec<bool> = v.chunks(lay.vector_len()).map(|v| v[VECTOR_BASE - 1] == 1.0).collect();
        assert_eq!(flags, arrived);
        assert!(v.chunks(lay.vector_len()).all(|v| v[VECTOR_BASE - 1] == 0.0 || v[VECTOR_BASE - 1] == 1.0));
    }
}

// ---------------------------------------------------------------- global state

#[test]
fn global_state_channels() {
    let g = Grid::from_ascii(&["..@.", "@...", "...@"]);
    let pos = cells(&g, &[(0, 0), (3, 1), (1, 2)]);
    let goals = cells(&g, &[(1, 0), (3, 1), (2, 2)]);
    let want =
        [pat(&["..#.", "#...", "...#"]), pat(&["#...", "...#", ".#.."]), pat(&[".#..", "...#", "..#."])].concat();
    for fov in [1, 3, 11] {
        let obs = Observer::new(&g, ObsLayout::new(fov, 8)).unwrap();
        let mut out = vec![f32::NAN; STATE_CHANNELS * 12];
        obs.encode_state(&pos, &goals, &mut out).unwrap();
        assert_eq!(out, want, "fov {fov}");
    }
}

// ---------------------------------------------------------------- errors

#[test]
fn invalid_window_sides_are_refused() {
    let g = Grid::open(3, 3);
    for fov in [0, 2, 4, 10, 256, 257, 1000] {
        let err = Observer::new(&g, ObsLayout::new(fov, 1)).unwrap_err();
        assert_eq!(err, ObsError::Fov(fov));
        let msg = err.to_string();
        assert!(msg.contains(&format!("side {fov} ")) && msg.contains("odd number from 1 to 255"), "{msg}");
    }
    for fov in [1, 3, 11, 255] {
        assert!(Observer::new(&g, ObsLayout::new(fov, 1)).is_ok(), "fov {fov}");
    }
}

#[test]
fn buffer_size_and_index_width_errors() {
    let g = Grid::open(4, 4);
    let lay = ObsLayout::new(3, 2);
    let mut obs = Observer::new(&g, lay).unwrap();
    let pos = cells(&g, &[(0, 0), (1, 1), (2, 2)]);
    let goals = cells(&g, &[(3, 3), (0, 3), (3, 0)]);
    let (wl, vl) = (lay.window_len(), lay.vector_len());
    assert_eq!((wl, vl), (36, 6));

    let mut w = vec![0.0; 3 * wl];
    let mut v = vec![0.0; 3 * vl];
    let err = obs.encode(&pos, &goals, &none(pos.len()), AgentIndex::Zeros, &mut w[1..], &mut v).unwrap_err();
    assert_eq!(err, ObsError::Buffer { what: "window", got: 107, expected: 108 });
    assert_eq!(err.to_string(), "window buffer holds 107 floats, expected 108");

    let mut v_long = vec![0.0; 3 * vl + 1];
    let err = obs.encode(&pos, &goals, &none(pos.len()), AgentIndex::Zeros, &mut w, &mut v_long).unwrap_err();
    assert_eq!(err, ObsError::Buffer { what: "vector", got: 19, expected: 18 });
    assert_eq!(err.to_string(), "vector buffer holds 19 floats, expected 18");

    let err = obs.encode(&pos, &goals[..2], &none(pos.len()), AgentIndex::Zeros, &mut w, &mut v).unwrap_err();
    assert_eq!(err, ObsError::Agents { positions: 3, goals: 2 });
    assert_eq!(err.to_string(), "3 positions but 2 goals");

    let err = obs.encode(&pos, &goals, &none(2), AgentIndex::Zeros, &mut w, &mut v).unwrap_err();
    assert_eq!(err, ObsError::Arrived { positions: 3, arrived: 2 });
    assert_eq!(err.to_string(), "3 positions but 2 arrived flags");

    // Three agents do not fit a one-hot index of width 2...
    let err = obs.encode(&pos, &goals, &none(pos.len()), AgentIndex::OneHot, &mut w, &mut v).unwrap_err();
    assert_eq!(err, ObsError::IndexWidth { agents: 3, width: 2 });
    assert_eq!(err.to_string(), "3 agents do not fit a one-hot agent index of width 2");
    // ...but do with all-zero indices, and two agents fit exactly.
    obs.encode(&pos, &goals, &none(pos.len()), AgentIndex::Zeros, &mut w, &mut v).unwrap();
    obs.encode(&pos[..2], &goals[..2], &none(pos[..2].len()), AgentIndex::OneHot, &mut w[..2 * wl], &mut v[..2 * vl]).unwrap();
    assert_eq!(&v[VECTOR_BASE..vl], &[1.0, 0.0]);
    assert_eq!(&v[vl + VECTOR_BASE..2 * vl], &[0.0, 1.0]);

    let mut s = vec![0.0; STATE_CHANNELS * 16 - 1];
    let err = obs.encode_state(&pos, &goals, &mut s).unwrap_err();
    assert_eq!(err, ObsError::Buffer { what: "state", got: 47, expected: 48 });
    assert_eq!(err.to_string(), "state buffer holds 47 floats, expected 48");

    // No agents: empty buffers are fine.
    obs.encode(&[], &[], &none(0), AgentIndex::OneHot, &mut [], &mut []).unwrap();
}

// ---------------------------------------------------------------- purity

#[test]
fn encode_is_pure_and_leaves_the_observer_clean() {
    let (g, pos, goals) = four_agents();
    let lay = ObsLayout::new(5, 4);
    let mut obs = Observer::new(&g, lay).unwrap();
    let (wl, vl) = (4 * lay.window_len(), 4 * lay.vector_len());

    // Garbage in the buffers does not leak through: every entry is written.
    let mut w1 = vec![f32::NAN; wl];
    let mut v1 = vec![f32::NAN; vl];
    obs.encode(&pos, &goals, &none(pos.len()), AgentIndex::OneHot, &mut w1, &mut v1).unwrap();
    let mut w2 = vec![7.0; wl];
    let mut v2 = vec![-3.0; vl];
    obs.encode(&pos, &goals, &none(pos.len()), AgentIndex::OneHot, &mut w2, &mut v2).unwrap();
    assert_eq!(w1, w2);
    assert_eq!(v1, v2);
    assert!(w1.iter().chain(&v1).all(|x| x.is_finite()));

    // A different crowd afterwards renders as on a fresh observer: nothing of
    // the first call (agents, goals) is left behind.
    let pos_b = cells(&g, &[(0, 0), (8, 8), (4, 3), (5, 5)]);
    let goals_b = cells(&g, &[(1, 1), (7, 7), (2, 2), (0, 8)]);
    let fresh = encode(&g, lay, &pos_b, &goals_b, AgentIndex::Zeros);
    let mut wb = vec![0.0; wl];
    let mut vb = vec![0.0; vl];
    obs.encode(&pos_b, &goals_b, &none(pos_b.len()), AgentIndex::Zeros, &mut wb, &mut vb).unwrap();
    assert_eq!(wb, fresh.windows);
    assert_eq!(vb, fresh.vectors);
    // Fewer agents than before, on the cells the first crowd used.
    let pos_c = cells(&g, &[(5, 4)]);
    let goals_c = cells(&g, &[(4, 4)]);
    let fresh_c = encode(&g, lay, &pos_c, &goals_c, AgentIndex::OneHot);
    let mut wc = vec![0.0; lay.window_len()];
    let mut vc = vec![0.0; lay.vector_len()];
    obs.encode(&pos_c, &goals_c, &none(pos_c.len()), AgentIndex::OneHot, &mut wc, &mut vc).unwrap();
    assert_eq!(wc, fresh_c.windows);
    assert_eq!(vc, fresh_c.vectors);
    fresh_c.assert_channel(0, 1, &["....."; 5]);
    fresh_c.assert_channel(0, 2, &["....."; 5]);

    // A refused call leaves it clean too.
    let small = ObsLayout::new(5, 2);
    let mut obs2 = Observer::new(&g, small).unwrap();
    let mut w3 = vec![0.0; 4 * small.window_len()];
    let mut v3 = vec![0.0; 4 * small.vector_len()];
    assert!(obs2.encode(&pos, &goals, &none(pos.len()), AgentIndex::OneHot, &mut w3, &mut v3).is_err());
    assert!(obs2.encode(&pos, &goals[..3], &none(pos.len()), AgentIndex::Zeros, &mut w3, &mut v3).is_err());
    obs2.encode(&pos_c, &goals_c, &none(pos_c.len()), AgentIndex::OneHot, &mut wc, &mut vc[..small.vector_len()]).unwrap();
    assert_eq!(wc, fresh_c.windows);
    assert_eq!(obs2.layout(), small);

    // encode_state is pure as well.
    let mut s1 = vec![f32::NAN; STATE_CHANNELS * 81];
    let mut s2 = vec![5.0; STATE_CHANNELS * 81];
    obs.encode_state(&pos, &goals, &mut s1).unwrap();
    obs.encode_state(&pos, &goals, &mut s2).unwrap();
    assert_eq!(s1, s2);
}

/// The module documentation, written out naively: one agent window and
/// vector at a time.
fn reference_encode(
    grid: &Grid,
    lay: ObsLayout,
    pos: &[Cell],
    goals: &[Cell],
    arrived: &[bool],
    index: AgentIndex,
) -> (Vec<f32>, Vec<f32>) {
    let (fov, r) = (lay.fov, (lay.fov / 2) as i32);
    let area = fov * fov;
    let mut windows = vec![0.0; pos.len() * lay.window_len()];
    let mut vectors = vec![0.0; pos.len() * lay.vector_len()];
    let xy = |c: Cell| {
        let (x, y) = grid.xy(c);
        (x as i32, y as i32)
    };
    let at = |(px, py): (i32, i32)| ((py + r) as usize) * fov + (px + r) as usize;
    for i in 0..pos.len() {
        let (x, y) = xy(pos[i]);
        let win = &mut windows[i * lay.window_len()..(i + 1) * lay.window_len()];
        for wy in 0..fov as i32 {
            for wx in 0..fov as i32 {
                let (mx, my) = (x - r + wx, y - r + wy);
                let w = wy as usize * fov + wx as usize;
                if !grid.is_free_xy(mx as i64, my as i64) {
                    win[w] = 1.0;
                }
            }
        }
        for j in 0..pos.len() {
            let (ox, oy) = xy(pos[j]);
            let (dx, dy) = (ox - x, oy - y);
            if j == i || dx.abs() > r || dy.abs() > r {
                continue;
            }
            win[area + at((dx, dy))] = 1.0;
            let (gx, gy) = xy(goals[j]);
            win[2 * area + at(project(gx - x, gy - y, r))] = 1.0;
        }
        let (gx, gy) = xy(goals[i]);
        let (dx, dy) = (gx - x, gy - y);
        win[3 * area + at(project(dx, dy, r))] = 1.0;
        // Whether `action` from free cell `c` gets strictly closer to the goal.
        let dist = if lay.heuristic_channels || lay.heuristic_vector { grid.distances(goals[i]) } else { Vec::new() };
        let closer = |c: Cell, action: Action| {
            grid.apply(c, action).is_some_and(|n| dist[c as usize] != UNREACHABLE && dist[n as usize] < dist[c as usize])
        };
        if lay.heuristic_channels {
            for wy in 0..fov as i32 {
                for wx in 0..fov as i32 {
                    let (mx, my) = (x - r + wx, y - r + wy);
                    if !grid.is_free_xy(mx as i64, my as i64) {
                        continue;
                    }
                    let c = grid.cell(mx as u32, my as u32);
                    for (a, &action) in Action::ALL[1..].iter().enumerate() {
                        if closer(c, action) {
                            win[(OBS_CHANNELS + a) * area + wy as usize * fov + wx as usize] = 1.0;
                        }
                    }
                }
            }
        }
        let v = &mut vectors[i * lay.vector_len()..(i + 1) * lay.vector_len()];
        let d = ((dx * dx + dy * dy) as f32).sqrt();
        if d > 0.0 {
            v[0] = dx as f32 / d;
            v[1] = dy as f32 / d;
        }
        v[2] = d;
        let mut base = VECTOR_BASE;
        if lay.heuristic_vector {
            for (a, &action) in Action::ALL[1..].iter().enumerate() {
                v[3 + a] = if closer(pos[i], action) { 1.0 } else { 0.0 };
            }
            base += HEURISTIC_CHANNELS;
        }
        v[base - 1] = if arrived[i] { 1.0 } else { 0.0 };
        if index == AgentIndex::OneHot {
            v[base + i] = 1.0;
        }
    }
    (windows, vectors)
}

#[test]
fn encode_matches_a_naive_reference_on_random_worlds() {
    use cpl_common::{Rng, WorldSpec};
    let mut rng = Rng::new(77);
    // Small and large crowds (more than a hundred agents takes any crowd
    // size special-casing into account), many window sides.
    let specs = [(6, 5, 0.2, 3), (12, 9, 0.3, 20), (20, 20, 0.1, 150), (25, 18, 0.15, 260), (3, 30, 0.0, 40)];
    for (n, &(width, height, density, agents)) in specs.iter().enumerate() {
        let w = WorldSpec { width, height, density, agents }.generate(&mut Rng::derive(9, n as u64)).unwrap();
        let heuristics = [(false, false), (true, false), (false, true), (true, true)];
        for (fov, (heuristic_channels, heuristic_vector)) in
            [1, 3, 5, 7, 11, 13].into_iter().flat_map(|f| heuristics.map(|h| (f, h)))
        {
            let index_width = agents + rng.below(3) as usize;
            let lay = ObsLayout { heuristic_channels, heuristic_vector, ..ObsLayout::new(fov, index_width) };
            let mut obs = Observer::new(&w.grid, lay).unwrap();
            for index in [AgentIndex::Zeros, AgentIndex::OneHot] {
                // The starts, then the agents scattered over random free cells.
                for round in 0..3 {
                    let mut free: Vec<Cell> = (0..w.grid.num_cells() as Cell).filter(|&c| w.grid.is_free(c)).collect();
                    let pos: Vec<Cell> = if round == 0 {
                        w.starts.clone()
                    } else {
                        rng.shuffle(&mut free);
                        free[..agents].to_vec()
                    };
                    // The same observer meets new goals (the heuristic's
                    // cache) in the last round.
                    let goals = if round == 2 {
                        rng.shuffle(&mut free);
                        free[..agents].to_vec()
                    } else {
                        w.goals.clone()
                    };
                    let arrived: Vec<bool> = pos.iter().map(|_| rng.below(2) == 1).collect();
                    let (want_w, want_v) = reference_encode(&w.grid, lay, &pos, &goals, &arrived, index);
                    let mut got_w = vec![f32::NAN; want_w.len()];
                    let mut got_v = vec![f32::NAN; want_v.len()];
                    obs.encode(&pos, &goals, &arrived, index, &mut got_w, &mut got_v).unwrap();
                    let what = format!(
                        "spec {n}, fov {fov}, heuristic {heuristic_channels}/{heuristic_vector}, {index:?}, round {round}"
                    );
                    assert_eq!(got_w, want_w, "{what}");
                    for (g, e) in got_v.iter().zip(&want_v) {
                        assert!((g - e).abs() < 1e-6, "{what}: vector");
                    }
                }
            }
        }
    }
}

#[test]
fn agents_are_rendered_independently_of_the_batch_order() {
    // Reversing the batch reverses the windows; vectors follow, except for
    // the one-hot index, which names the slot.
    let (g, pos, goals) = four_agents();
    let lay = ObsLayout::new(5, 4);
    let a = encode(&g, lay, &pos, &goals, AgentIndex::Zeros);
    let rp: Vec<Cell> = pos.iter().rev().copied().collect();
    let rg: Vec<Cell> = goals.iter().rev().copied().collect();
    let b = encode(&g, lay, &rp, &rg, AgentIndex::Zeros);
    for i in 0..4 {
        for c in 0..OBS_CHANNELS {
            assert_eq!(a.channel(i, c), b.channel(3 - i, c));
        }
        assert_eq!(a.vector(i), b.vector(3 - i));
    }
}
