//! Black-box tests of the movement and collision rules of `cpl_common::env`.
//!
//! Every scenario asserts the exact positions after the step, the outcome of
//! every agent, every individual reward, the team reward, and the CA/CO/TM
//! counts the step added. Goals are placed where no agent reaches them in the
//! tested step unless the test is about arriving.

use cpl_common::grid::{Action, Cell, Grid};
use cpl_common::{Env, Instance, Outcome, Rng, VertexRule, WorldSpec};

use Action::{Down, Left, Right, Stay, Up};
use Outcome::{Blocked, Illegal, Moved, Stayed};

const MOVE: f32 = -0.3;
const HIT: f32 = -2.0;
const STAY_OFF: f32 = -0.5;
const STAY_ON: f32 = 0.0;

type Xy = (u32, u32);

fn instance(rows: &[&str], starts: &[Xy], goals: &[Xy]) -> Instance {
    Instance::from_xy(Grid::from_ascii(rows), starts, goals)
}

fn xy_positions(env: &Env) -> Vec<Xy> {
    env.positions().iter().map(|&c| env.grid().xy(c)).collect()
}

/// What one step must produce.
struct Expect<'a> {
    pos: &'a [Xy],
    outcomes: &'a [Outcome],
    rewards: &'a [f32],
    team: f32,
    ca: u32,
    co: u32,
    tm: u32,
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() < 1e-4
}

#[track_caller]
fn step_and_check(env: &mut Env, actions: &[Action], e: Expect) {
    let before = env.metrics();
    let t = env.t();
    let step = env.step(actions);
    let after = env.metrics();
    assert_eq!(xy_positions(env), e.pos, "positions");
    assert_eq!(env.outcomes(), e.outcomes, "outcomes");
    assert_eq!(env.rewards(), e.rewards, "individual rewards");
    assert!(close(step.team_reward, e.team), "team reward {} != {}", step.team_reward, e.team);
    assert_eq!(after.ca - before.ca, e.ca, "CA of the step");
    assert_eq!(after.co - before.co, e.co, "CO of the step");
    assert_eq!(after.tm - before.tm, e.tm, "TM of the step");
    assert_eq!(env.t(), t + 1, "one step taken");
    // The rest of these tests never finish an episode.
    assert!(!step.done && !step.success);
}

const OPEN3: [&str; 3] = ["...", "...", "..."];

// ---------------------------------------------------------------- rule 1

#[test]
fn illegal_move_off_top_edge() {
    let inst = instance(&OPEN3, &[(0, 0), (1, 0), (2, 0)], &[(0, 2), (1, 2), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Up, Up, Up],
        Expect {
            pos: &[(0, 0), (1, 0), (2, 0)],
            outcomes: &[Illegal, Illegal, Illegal],
            rewards: &[STAY_OFF, STAY_OFF, STAY_OFF],
            team: 3.0 * STAY_OFF,
            ca: 0,
            co: 3,
            tm: 0,
        },
    );
}

#[test]
fn illegal_move_off_bottom_edge() {
    let inst = instance(&OPEN3, &[(0, 2), (1, 2), (2, 2)], &[(0, 0), (1, 0), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Down, Down, Down],
        Expect {
            pos: &[(0, 2), (1, 2), (2, 2)],
            outcomes: &[Illegal, Illegal, Illegal],
            rewards: &[STAY_OFF, STAY_OFF, STAY_OFF],
            team: 3.0 * STAY_OFF,
            ca: 0,
            co: 3,
            tm: 0,
        },
    );
}

#[test]
fn illegal_move_off_left_edge() {
    // (0, 1) moving left must not wrap to (2, 0).
    let inst = instance(&OPEN3, &[(0, 0), (0, 1), (0, 2)], &[(2, 0), (2, 1), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Left, Left, Left],
        Expect {
            pos: &[(0, 0), (0, 1), (0, 2)],
            outcomes: &[Illegal, Illegal, Illegal],
            rewards: &[STAY_OFF, STAY_OFF, STAY_OFF],
            team: 3.0 * STAY_OFF,
            ca: 0,
            co: 3,
            tm: 0,
        },
    );
}

#[test]
fn illegal_move_off_right_edge() {
    // (2, 0) moving right must not wrap to (0, 1).
    let inst = instance(&OPEN3, &[(2, 0), (2, 1), (2, 2)], &[(0, 0), (0, 1), (0, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Right],
        Expect {
            pos: &[(2, 0), (2, 1), (2, 2)],
            outcomes: &[Illegal, Illegal, Illegal],
            rewards: &[STAY_OFF, STAY_OFF, STAY_OFF],
            team: 3.0 * STAY_OFF,
            ca: 0,
            co: 3,
            tm: 0,
        },
    );
}

#[test]
fn illegal_moves_on_a_one_cell_wide_map() {
    let inst = instance(&[".", ".", "."], &[(0, 0), (0, 2)], &[(0, 2), (0, 1)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Left, Right],
        Expect {
            pos: &[(0, 0), (0, 2)],
            outcomes: &[Illegal, Illegal],
            rewards: &[STAY_OFF, STAY_OFF],
            team: 2.0 * STAY_OFF,
            ca: 0,
            co: 2,
            tm: 0,
        },
    );
    step_and_check(
        &mut env,
        &[Up, Down],
        Expect {
            pos: &[(0, 0), (0, 2)],
            outcomes: &[Illegal, Illegal],
            rewards: &[STAY_OFF, STAY_OFF],
            team: 2.0 * STAY_OFF,
            ca: 0,
            co: 2,
            tm: 0,
        },
    );
}

#[test]
fn illegal_move_into_obstacle_from_each_side() {
    let rows = ["...", ".@.", "..."];
    let inst = instance(&rows, &[(1, 0), (0, 1), (2, 1), (1, 2)], &[(0, 0), (2, 0), (0, 2), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Down, Right, Left, Up],
        Expect {
            pos: &[(1, 0), (0, 1), (2, 1), (1, 2)],
            outcomes: &[Illegal; 4],
            rewards: &[STAY_OFF; 4],
            team: 4.0 * STAY_OFF,
            ca: 0,
            co: 4,
            tm: 0,
        },
    );
}

#[test]
fn illegal_move_on_own_goal_gets_the_stay_on_goal_reward() {
    // Agent 0 starts on its goal; agent 1 keeps the episode running.
    let inst = instance(&OPEN3, &[(0, 0), (2, 2)], &[(0, 0), (0, 2)]);
    let mut env = Env::new(&inst, 100);
    assert!(!env.is_done());
    step_and_check(
        &mut env,
        &[Up, Stay],
        Expect {
            pos: &[(0, 0), (2, 2)],
            outcomes: &[Illegal, Stayed],
            rewards: &[STAY_ON, STAY_OFF],
            team: STAY_OFF,
            ca: 0,
            co: 1,
            tm: 0,
        },
    );
}

#[test]
fn illegal_mover_stays_and_blocks_the_agent_behind_it() {
    let rows = ["....", "..@.", "...."];
    // Agent 0 runs into the obstacle, agent 1 wanted its cell.
    let inst = instance(&rows, &[(1, 1), (0, 1)], &[(3, 0), (3, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right],
        Expect {
            pos: &[(1, 1), (0, 1)],
            outcomes: &[Illegal, Blocked],
            rewards: &[STAY_OFF, HIT],
            team: STAY_OFF + HIT,
            ca: 1,
            co: 1,
            tm: 0,
        },
    );
}

// ---------------------------------------------------------------- rule 2

#[test]
fn vertex_conflict_of_two_agents() {
    // Both want (1, 1); agent 2 moves freely elsewhere.
    let inst = instance(&OPEN3, &[(0, 1), (2, 1), (0, 0)], &[(0, 2), (2, 2), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Left, Right],
        Expect {
            pos: &[(0, 1), (2, 1), (1, 0)],
            outcomes: &[Blocked, Blocked, Moved],
            rewards: &[HIT, HIT, MOVE],
            team: 2.0 * HIT + MOVE,
            ca: 2,
            co: 0,
            tm: 1,
        },
    );
}

#[test]
fn vertex_conflict_of_three_agents() {
    let inst = instance(&OPEN3, &[(0, 1), (2, 1), (1, 0)], &[(0, 0), (2, 2), (0, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Left, Down],
        Expect {
            pos: &[(0, 1), (2, 1), (1, 0)],
            outcomes: &[Blocked; 3],
            rewards: &[HIT; 3],
            team: 3.0 * HIT,
            ca: 3,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn vertex_conflict_of_four_agents() {
    let inst = instance(&OPEN3, &[(0, 1), (2, 1), (1, 0), (1, 2)], &[(0, 0), (2, 2), (0, 2), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Left, Down, Up],
        Expect {
            pos: &[(0, 1), (2, 1), (1, 0), (1, 2)],
            outcomes: &[Blocked; 4],
            rewards: &[HIT; 4],
            team: 4.0 * HIT,
            ca: 4,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn vertex_conflict_on_a_cell_being_vacated() {
    // Agent 0 leaves (1, 1) to the right; agents 1 and 2 both want (1, 1).
    // The two claimants stop, the leaver goes.
    let inst = instance(&OPEN3, &[(1, 1), (0, 1), (1, 0)], &[(0, 0), (0, 2), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Down],
        Expect {
            pos: &[(2, 1), (0, 1), (1, 0)],
            outcomes: &[Moved, Blocked, Blocked],
            rewards: &[MOVE, HIT, HIT],
            team: MOVE + 2.0 * HIT,
            ca: 2,
            co: 0,
            tm: 1,
        },
    );
}

// ---------------------------------------------------------------- rule 2, lowest index first

fn lowest_first(inst: &Instance) -> Env {
    Env::new(inst, 100).with_vertex_rule(VertexRule::LowestIndex)
}

#[test]
fn lowest_index_takes_a_free_cell_two_agents_ask_for() {
    // The scene of `vertex_conflict_of_two_agents`: now agent 0 enters.
    let inst = instance(&OPEN3, &[(0, 1), (2, 1), (0, 0)], &[(0, 2), (2, 2), (2, 0)]);
    let mut env = lowest_first(&inst);
    step_and_check(
        &mut env,
        &[Right, Left, Right],
        Expect {
            pos: &[(1, 1), (2, 1), (1, 0)],
            outcomes: &[Moved, Blocked, Moved],
            rewards: &[MOVE, HIT, MOVE],
            team: HIT + 2.0 * MOVE,
            ca: 1,
            co: 0,
            tm: 2,
        },
    );
    // The rule is kept across a reset.
    env.reset(&inst);
    assert_eq!(env.vertex_rule(), VertexRule::LowestIndex);
}

#[test]
fn lowest_index_is_the_agent_index_not_the_side() {
    // The same scene with the two claimants' indices swapped: agent 0,
    // now on the right, enters.
    let inst = instance(&OPEN3, &[(2, 1), (0, 1)], &[(2, 2), (0, 2)]);
    let mut env = lowest_first(&inst);
    step_and_check(
        &mut env,
        &[Left, Right],
        Expect {
            pos: &[(1, 1), (0, 1)],
            outcomes: &[Moved, Blocked],
            rewards: &[MOVE, HIT],
            team: MOVE + HIT,
            ca: 1,
            co: 0,
            tm: 1,
        },
    );
}

#[test]
fn lowest_index_of_four_claimants_enters() {
    let inst = instance(&OPEN3, &[(0, 1), (2, 1), (1, 0), (1, 2)], &[(0, 0), (2, 2), (0, 2), (2, 0)]);
    let mut env = lowest_first(&inst);
    step_and_check(
        &mut env,
        &[Right, Left, Down, Up],
        Expect {
            pos: &[(1, 1), (2, 1), (1, 0), (1, 2)],
            outcomes: &[Moved, Blocked, Blocked, Blocked],
            rewards: &[MOVE, HIT, HIT, HIT],
            team: MOVE + 3.0 * HIT,
            ca: 3,
            co: 0,
            tm: 1,
        },
    );
}

#[test]
fn lowest_index_follows_into_a_cell_being_vacated() {
    // Agent 0 leaves (1, 1); of agents 1 and 2, agent 1 follows it in.
    let inst = instance(&OPEN3, &[(1, 1), (0, 1), (1, 0)], &[(0, 0), (0, 2), (2, 2)]);
    let mut env = lowest_first(&inst);
    step_and_check(
        &mut env,
        &[Right, Right, Down],
        Expect {
            pos: &[(2, 1), (1, 1), (1, 0)],
            outcomes: &[Moved, Moved, Blocked],
            rewards: &[MOVE, MOVE, HIT],
            team: 2.0 * MOVE + HIT,
            ca: 1,
            co: 0,
            tm: 2,
        },
    );
}

#[test]
fn lowest_index_stays_when_the_cell_stays_occupied() {
    // Agent 2 holds (1, 1); agents 0 and 1 both ask for it: both stay.
    let inst = instance(&OPEN3, &[(0, 1), (2, 1), (1, 1)], &[(0, 2), (2, 2), (0, 0)]);
    let mut env = lowest_first(&inst);
    step_and_check(
        &mut env,
        &[Right, Left, Stay],
        Expect {
            pos: &[(0, 1), (2, 1), (1, 1)],
            outcomes: &[Blocked, Blocked, Stayed],
            rewards: &[HIT, HIT, STAY_OFF],
            team: 2.0 * HIT + STAY_OFF,
            ca: 2,
            co: 0,
            tm: 0,
        },
    );
}

// ---------------------------------------------------------------- rule 4, single

#[test]
fn mover_into_an_agent_that_stays_by_choice() {
    let inst = instance(&OPEN3, &[(0, 1), (1, 1)], &[(0, 0), (2, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Stay],
        Expect {
            pos: &[(0, 1), (1, 1)],
            outcomes: &[Blocked, Stayed],
            rewards: &[HIT, STAY_OFF],
            team: HIT + STAY_OFF,
            ca: 1,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn mover_into_an_agent_resting_on_its_goal() {
    // The occupant rests on its goal (0 reward); the intruder is stopped.
    let inst = instance(&OPEN3, &[(1, 0), (1, 1)], &[(2, 2), (1, 1)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Down, Stay],
        Expect {
            pos: &[(1, 0), (1, 1)],
            outcomes: &[Blocked, Stayed],
            rewards: &[HIT, STAY_ON],
            team: HIT + STAY_ON,
            ca: 1,
            co: 0,
            tm: 0,
        },
    );
}

// ---------------------------------------------------------------- rule 3

#[test]
fn edge_conflict_horizontal_swap() {
    let inst = instance(&OPEN3, &[(0, 1), (1, 1), (2, 0)], &[(0, 0), (2, 2), (0, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Left, Stay],
        Expect {
            pos: &[(0, 1), (1, 1), (2, 0)],
            outcomes: &[Blocked, Blocked, Stayed],
            rewards: &[HIT, HIT, STAY_OFF],
            team: 2.0 * HIT + STAY_OFF,
            ca: 2,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn edge_conflict_vertical_swap() {
    let inst = instance(&OPEN3, &[(2, 1), (2, 2)], &[(0, 0), (0, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Down, Up],
        Expect {
            pos: &[(2, 1), (2, 2)],
            outcomes: &[Blocked, Blocked],
            rewards: &[HIT, HIT],
            team: 2.0 * HIT,
            ca: 2,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn swap_stops_the_agents_following_into_it() {
    // 0 <-> 1 swap on row 1; 2 follows 0 from the left, 3 follows 1 from the
    // right. Nobody moves, four collisions.
    let rows = ["....", "....", "...."];
    let inst = instance(&rows, &[(1, 1), (2, 1), (0, 1), (3, 1)], &[(0, 0), (3, 0), (0, 2), (3, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Left, Right, Left],
        Expect {
            pos: &[(1, 1), (2, 1), (0, 1), (3, 1)],
            outcomes: &[Blocked; 4],
            rewards: &[HIT; 4],
            team: 4.0 * HIT,
            ca: 4,
            co: 0,
            tm: 0,
        },
    );
}

// ---------------------------------------------------------------- following

#[test]
fn following_train_moves_together() {
    let rows = ["....", "....", "...."];
    let inst = instance(&rows, &[(0, 1), (1, 1), (2, 1)], &[(0, 0), (1, 0), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Right],
        Expect {
            pos: &[(1, 1), (2, 1), (3, 1)],
            outcomes: &[Moved; 3],
            rewards: &[MOVE; 3],
            team: 3.0 * MOVE,
            ca: 0,
            co: 0,
            tm: 3,
        },
    );
}

#[test]
fn following_train_vertical_with_reversed_indices() {
    // Head has the highest index here, tail the lowest.
    let rows = ["..", "..", "..", "..", ".."];
    let inst = instance(&rows, &[(0, 4), (0, 3), (0, 2), (0, 1)], &[(1, 0), (1, 1), (1, 2), (1, 3)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Up, Up, Up, Up],
        Expect {
            pos: &[(0, 3), (0, 2), (0, 1), (0, 0)],
            outcomes: &[Moved; 4],
            rewards: &[MOVE; 4],
            team: 4.0 * MOVE,
            ca: 0,
            co: 0,
            tm: 4,
        },
    );
}

#[test]
fn following_train_around_a_corner() {
    // An L-shaped train: (0,2) -> (0,1) -> (0,0) -> (1,0) -> (2,0).
    let inst = instance(&OPEN3, &[(0, 2), (0, 1), (0, 0), (1, 0)], &[(2, 2), (1, 1), (2, 1), (1, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Up, Up, Right, Right],
        Expect {
            pos: &[(0, 1), (0, 0), (1, 0), (2, 0)],
            outcomes: &[Moved; 4],
            rewards: &[MOVE; 4],
            team: 4.0 * MOVE,
            ca: 0,
            co: 0,
            tm: 4,
        },
    );
}

// ---------------------------------------------------------------- rule 4, chains

#[test]
fn chain_with_head_blocked_by_a_stayer_cascades() {
    let rows = ["....", "....", "...."];
    // 0, 1, 2 push right towards 3, which stays.
    let inst = instance(&rows, &[(0, 1), (1, 1), (2, 1), (3, 1)], &[(0, 0), (1, 0), (2, 0), (3, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Right, Stay],
        Expect {
            pos: &[(0, 1), (1, 1), (2, 1), (3, 1)],
            outcomes: &[Blocked, Blocked, Blocked, Stayed],
            rewards: &[HIT, HIT, HIT, STAY_OFF],
            team: 3.0 * HIT + STAY_OFF,
            ca: 3,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn chain_with_head_against_the_map_edge_cascades() {
    let rows = ["....", "....", "...."];
    let inst = instance(&rows, &[(0, 1), (1, 1), (2, 1), (3, 1)], &[(0, 0), (1, 0), (2, 0), (3, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Right, Right],
        Expect {
            pos: &[(0, 1), (1, 1), (2, 1), (3, 1)],
            outcomes: &[Blocked, Blocked, Blocked, Illegal],
            rewards: &[HIT, HIT, HIT, STAY_OFF],
            team: 3.0 * HIT + STAY_OFF,
            ca: 3,
            co: 1,
            tm: 0,
        },
    );
}

#[test]
fn long_chain_cascade_in_both_index_orders() {
    // Eight agents push left against a wall at x = 0 ... whichever order the
    // indices run along the chain.
    let rows = ["@.........", ".........."];
    let xs: Vec<u32> = (1..=8).collect();
    for reversed in [false, true] {
        let mut starts: Vec<Xy> = xs.iter().map(|&x| (x, 0)).collect();
        let mut goals: Vec<Xy> = xs.iter().map(|&x| (x, 1)).collect();
        if reversed {
            starts.reverse();
            goals.reverse();
        }
        let inst = instance(&rows, &starts, &goals);
        let mut env = Env::new(&inst, 100);
        let mut outcomes = vec![Blocked; 8];
        let mut rewards = vec![HIT; 8];
        let head = if reversed { 7 } else { 0 };
        outcomes[head] = Illegal;
        rewards[head] = STAY_OFF;
        step_and_check(
            &mut env,
            &[Left; 8],
            Expect {
                pos: &starts,
                outcomes: &outcomes,
                rewards: &rewards,
                team: 7.0 * HIT + STAY_OFF,
                ca: 7,
                co: 1,
                tm: 0,
            },
        );
    }
}

#[test]
fn chain_blocked_by_a_vertex_conflict_at_its_head() {
    // 0 -> 1 -> (2,1) <- 2 from above: 1 and 2 conflict, 0 is stopped behind 1.
    let rows = ["....", "....", "...."];
    let inst = instance(&rows, &[(0, 1), (1, 1), (2, 0), (3, 2)], &[(0, 0), (0, 2), (3, 0), (1, 2)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Down, Left],
        Expect {
            pos: &[(0, 1), (1, 1), (2, 0), (2, 2)],
            outcomes: &[Blocked, Blocked, Blocked, Moved],
            rewards: &[HIT, HIT, HIT, MOVE],
            team: 3.0 * HIT + MOVE,
            ca: 3,
            co: 0,
            tm: 1,
        },
    );
}

#[test]
fn chain_blocked_by_a_swap_at_its_head() {
    // 0 follows 1, which tries to swap with 2.
    let rows = ["....", "....", "...."];
    let inst = instance(&rows, &[(0, 1), (1, 1), (2, 1)], &[(0, 0), (1, 0), (2, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Right, Left],
        Expect {
            pos: &[(0, 1), (1, 1), (2, 1)],
            outcomes: &[Blocked; 3],
            rewards: &[HIT; 3],
            team: 3.0 * HIT,
            ca: 3,
            co: 0,
            tm: 0,
        },
    );
}

// ---------------------------------------------------------------- rotations

#[test]
fn rotation_of_four_in_a_2x2_square() {
    let rows = ["...", "...", "..."];
    let sq = [(0, 0), (1, 0), (1, 1), (0, 1)];
    let goals = [(2, 0), (2, 1), (2, 2), (1, 2)];
    // Clockwise: each agent moves to the next corner of the square.
    let inst = instance(&rows, &sq, &goals);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Down, Left, Up],
        Expect {
            pos: &[(1, 0), (1, 1), (0, 1), (0, 0)],
            outcomes: &[Moved; 4],
            rewards: &[MOVE; 4],
            team: 4.0 * MOVE,
            ca: 0,
            co: 0,
            tm: 4,
        },
    );
    // And back, counter-clockwise.
    step_and_check(
        &mut env,
        &[Left, Up, Right, Down],
        Expect { pos: &sq, outcomes: &[Moved; 4], rewards: &[MOVE; 4], team: 4.0 * MOVE, ca: 0, co: 0, tm: 4 },
    );
}

/// The twelve cells around the 2x2 obstacle block of a 4x4 map, clockwise
/// from the top-left corner, and the clockwise move out of each.
fn ring12() -> (Vec<Xy>, Vec<Action>) {
    let cells = vec![(0, 0), (1, 0), (2, 0), (3, 0), (3, 1), (3, 2), (3, 3), (2, 3), (1, 3), (0, 3), (0, 2), (0, 1)];
    let moves = vec![Right, Right, Right, Down, Down, Down, Left, Left, Left, Up, Up, Up];
    (cells, moves)
}

#[test]
fn rotation_of_twelve_around_a_2x2_obstacle_block() {
    let rows = ["....", ".@@.", ".@@.", "...."];
    let (ring, moves) = ring12();
    // Goals: a permutation of the ring cells that nobody reaches this step.
    let goals: Vec<Xy> = (0..12).map(|i| ring[(i + 6) % 12]).collect();
    let inst = instance(&rows, &ring, &goals);
    let mut env = Env::new(&inst, 100);
    let next: Vec<Xy> = (0..12).map(|i| ring[(i + 1) % 12]).collect();
    step_and_check(
        &mut env,
        &moves,
        Expect { pos: &next, outcomes: &[Moved; 12], rewards: &[MOVE; 12], team: 12.0 * MOVE, ca: 0, co: 0, tm: 12 },
    );
}

#[test]
fn rotation_of_four_with_a_follower_stops_everyone() {
    // The 2x2 rotation of the test above, plus agent 4 at (2, 0) trying to
    // follow agent 1 into (1, 0), which agent 0 is entering: a vertex
    // conflict that stops 0 and 4, and then the whole cycle.
    let rows = ["...", "...", "..."];
    let inst = instance(&rows, &[(0, 0), (1, 0), (1, 1), (0, 1), (2, 0)], &[(2, 1), (2, 2), (1, 2), (0, 2), (0, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Right, Down, Left, Up, Left],
        Expect {
            pos: &[(0, 0), (1, 0), (1, 1), (0, 1), (2, 0)],
            outcomes: &[Blocked; 5],
            rewards: &[HIT; 5],
            team: 5.0 * HIT,
            ca: 5,
            co: 0,
            tm: 0,
        },
    );
}

#[test]
fn cycle_around_a_2x2_block_with_a_follower_outside_it() {
    // Four agents circle clockwise round the 2x2 block (a train on the ring),
    // and agent 4 follows the last of them onto the ring from outside.
    let rows = [".....", ".@@..", ".@@..", "....."];
    // Ring cells (0,0),(1,0),(2,0),(3,0),(3,1): the train heads right then down.
    let inst = instance(&rows, &[(3, 1), (3, 0), (2, 0), (1, 0), (0, 0)], &[(0, 3), (1, 3), (2, 3), (4, 3), (4, 0)]);
    let mut env = Env::new(&inst, 100);
    step_and_check(
        &mut env,
        &[Down, Down, Right, Right, Right],
        Expect {
            pos: &[(3, 2), (3, 1), (3, 0), (2, 0), (1, 0)],
            outcomes: &[Moved; 5],
            rewards: &[MOVE; 5],
            team: 5.0 * MOVE,
            ca: 0,
            co: 0,
            tm: 5,
        },
    );
}

#[test]
fn ring_with_one_agent_holding_still_stops_the_whole_ring() {
    let rows = ["....", ".@@.", ".@@.", "...."];
    let (ring, mut moves) = ring12();
    let goals: Vec<Xy> = (0..12).map(|i| ring[(i + 6) % 12]).collect();
    let inst = instance(&rows, &ring, &goals);
    let mut env = Env::new(&inst, 100);
    moves[5] = Stay;
    let mut outcomes = vec![Blocked; 12];
    let mut rewards = vec![HIT; 12];
    outcomes[5] = Stayed;
    rewards[5] = STAY_OFF;
    step_and_check(
        &mut env,
        &moves,
        Expect {
            pos: &ring,
            outcomes: &outcomes,
            rewards: &rewards,
            team: 11.0 * HIT + STAY_OFF,
            ca: 11,
            co: 0,
            tm: 0,
        },
    );
}

// ---------------------------------------------------------------- order independence

/// A scenario exercising every rule at once on a 7x5 map.
fn mixed_scenario() -> (Instance, Vec<Action>) {
    let rows = [".......", "...@...", ".......", ".......", "......."];
    let starts = [
        (0, 0), // 0: swap with 1
        (1, 0), // 1
        (2, 0), // 2: follows into 1's cell -> blocked by the swap
        (3, 0), // 3: into the obstacle below -> illegal
        (4, 1), // 4: into the obstacle from the right -> illegal
        (0, 2), // 5: train head, moves down
        (0, 1), // 6: train, follows 5
        (2, 2), // 7: vertex conflict on (2,3) with 8
        (2, 4), // 8
        (1, 2), // 9: follows into 7's cell -> blocked by cascade
        (5, 3), // 10: stays
        (4, 3), // 11: into 10 -> blocked
        (6, 0), // 12: rotation of four with 13, 14, 15
        (6, 1), // 13
        (5, 1), // 14
        (5, 0), // 15
    ];
    let actions = vec![Right, Left, Left, Down, Left, Down, Down, Down, Up, Right, Stay, Right, Down, Left, Up, Right];
    let goals = [
        (0, 4),
        (1, 4),
        (3, 4),
        (4, 4),
        (5, 4),
        (6, 4),
        (6, 3),
        (6, 2),
        (3, 2),
        (4, 2),
        (5, 2),
        (3, 3),
        (1, 3),
        (0, 3),
        (1, 1),
        (2, 1),
    ];
    (instance(&rows, &starts, &goals), actions)
}

#[test]
fn mixed_scenario_outcomes() {
    let (inst, actions) = mixed_scenario();
    let mut env = Env::new(&inst, 100);
    let step = env.step(&actions);
    let expected = [
        Blocked, Blocked, Blocked, Illegal, Illegal, Moved, Moved, Blocked, Blocked, Blocked, Stayed, Blocked, Moved,
        Moved, Moved, Moved,
    ];
    assert_eq!(env.outcomes(), &expected);
    assert_eq!(
        xy_positions(&env),
        vec![
            (0, 0),
            (1, 0),
            (2, 0),
            (3, 0),
            (4, 1),
            (0, 3),
            (0, 2),
            (2, 2),
            (2, 4),
            (1, 2),
            (5, 3),
            (4, 3),
            (6, 1),
            (5, 1),
            (5, 0),
            (6, 0)
        ]
    );
    let m = env.metrics();
    assert_eq!((m.ca, m.co, m.tm), (7, 2, 6));
    assert!(close(step.team_reward, 7.0 * HIT + 3.0 * STAY_OFF + 6.0 * MOVE));
}

fn permuted_instance(inst: &Instance, perm: &[usize]) -> Instance {
    // Agent i of the new instance is agent perm[i] of the old one.
    Instance {
        grid: inst.grid.clone(),
        starts: perm.iter().map(|&p| inst.starts[p]).collect(),
        goals: perm.iter().map(|&p| inst.goals[p]).collect(),
    }
}

#[track_caller]
fn assert_permuted_step_matches(inst: &Instance, actions: &[Action], perm: &[usize]) {
    let mut base = Env::new(inst, 100);
    let base_step = base.step(actions);
    let pinst = permuted_instance(inst, perm);
    let pactions: Vec<Action> = perm.iter().map(|&p| actions[p]).collect();
    let mut env = Env::new(&pinst, 100);
    let step = env.step(&pactions);
    for (i, &p) in perm.iter().enumerate() {
        assert_eq!(env.positions()[i], base.positions()[p], "position, perm {perm:?}");
        assert_eq!(env.outcomes()[i], base.outcomes()[p], "outcome, perm {perm:?}");
        assert_eq!(env.rewards()[i], base.rewards()[p], "reward, perm {perm:?}");
    }
    assert_eq!(env.metrics(), base.metrics());
    assert!(close(step.team_reward, base_step.team_reward));
    assert_eq!((step.done, step.success), (base_step.done, base_step.success));
}

#[test]
fn order_independence_on_the_mixed_scenario() {
    let (inst, actions) = mixed_scenario();
    let k = inst.num_agents();
    let reversed: Vec<usize> = (0..k).rev().collect();
    assert_permuted_step_matches(&inst, &actions, &reversed);
    let mut rng = Rng::new(0x5eed);
    for _ in 0..300 {
        let mut perm: Vec<usize> = (0..k).collect();
        rng.shuffle(&mut perm);
        assert_permuted_step_matches(&inst, &actions, &perm);
    }
}

fn permutations(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![vec![]];
    }
    let mut out = Vec::new();
    for p in permutations(n - 1) {
        for pos in 0..=p.len() {
            let mut q = p.clone();
            q.insert(pos, n - 1);
            out.push(q);
        }
    }
    out
}

#[test]
fn order_independence_over_all_permutations_of_small_scenarios() {
    let rows = ["....", "....", "...."];
    // Cycle of four plus follower; chain into vertex conflict; chain into swap.
    let cases: Vec<(Instance, Vec<Action>)> = vec![
        (
            instance(&rows, &[(0, 0), (1, 0), (1, 1), (0, 1), (2, 0)], &[(3, 0), (3, 1), (3, 2), (2, 2), (1, 2)]),
            vec![Right, Down, Left, Up, Left],
        ),
        (
            instance(&rows, &[(0, 1), (1, 1), (2, 0), (3, 2), (3, 1)], &[(0, 0), (0, 2), (3, 0), (1, 2), (1, 0)]),
            vec![Right, Right, Down, Left, Up],
        ),
        (
            instance(
                &rows,
                &[(0, 1), (1, 1), (2, 1), (3, 1), (0, 0), (1, 0)],
                &[(0, 2), (1, 2), (2, 2), (3, 2), (2, 0), (3, 0)],
            ),
            vec![Right, Right, Left, Left, Right, Right],
        ),
        (
            instance(
                &rows,
                &[(0, 0), (1, 0), (1, 1), (0, 1), (2, 1), (3, 1)],
                &[(3, 0), (2, 0), (3, 2), (2, 2), (1, 2), (0, 2)],
            ),
            vec![Right, Down, Left, Up, Stay, Left],
        ),
    ];
    for (inst, actions) in &cases {
        for perm in permutations(inst.num_agents()) {
            assert_permuted_step_matches(inst, actions, &perm);
        }
    }
}

// ---------------------------------------------------------------- randomized property

/// An independent statement of rules 1-4: intended moves judged first, then
/// stops propagated to a fixed point.
fn reference_outcomes(grid: &Grid, pos: &[Cell], actions: &[Action], rule: VertexRule) -> Vec<Outcome> {
    let k = pos.len();
    let mut target = pos.to_vec();
    let mut out = vec![Stayed; k];
    for i in 0..k {
        match grid.apply(pos[i], actions[i]) {
            None => out[i] = Illegal,
            Some(c) if c == pos[i] => out[i] = Stayed,
            Some(c) => {
                target[i] = c;
                out[i] = Moved;
            }
        }
    }
    let intended: Vec<bool> = out.iter().map(|&o| o == Moved).collect();
    for i in 0..k {
        if !intended[i] {
            continue;
        }
        let before = match rule {
            VertexRule::StopAll => k,
            VertexRule::LowestIndex => i,
        };
        let rival = (0..before).any(|j| j != i && intended[j] && target[j] == target[i]);
        let swap = (0..k).any(|j| j != i && intended[j] && target[j] == pos[i] && target[i] == pos[j]);
        if rival || swap {
            out[i] = Blocked;
        }
    }
    loop {
        let mut changed = false;
        for i in 0..k {
            if out[i] == Moved && (0..k).any(|j| j != i && out[j] != Moved && pos[j] == target[i]) {
                out[i] = Blocked;
                changed = true;
            }
        }
        if !changed {
            break out;
        }
    }
}

#[test]
fn random_joint_actions_never_break_the_invariants() {
    random_joint_actions(VertexRule::StopAll);
}

#[test]
fn random_joint_actions_never_break_the_invariants_lowest_index_first() {
    random_joint_actions(VertexRule::LowestIndex);
}

fn random_joint_actions(rule: VertexRule) {
    let mut rng = Rng::new(20_240_601);
    let mut steps = 0;
    let mut counts = [0usize; 4];
    for world in 0..250u64 {
        let width = 2 + rng.below(10);
        let height = 1 + rng.below(10);
        let density = [0.0, 0.1, 0.2, 0.35][rng.below(4) as usize];
        let cells = (width * height) as usize;
        // From a sparse to a very crowded world.
        let mut agents = 1 + rng.below((cells as u32 * 3 / 4).max(1)) as usize;
        let inst = loop {
            let spec = WorldSpec { width, height, density, agents };
            match spec.generate(&mut Rng::derive(world, agents as u64)) {
                Ok(inst) => break inst,
                Err(_) => agents = (agents / 2).max(1),
            }
        };
        let k = inst.num_agents();
        let grid = inst.grid.clone();
        let mut env = Env::new(&inst, 10_000).with_vertex_rule(rule);
        let mut arrived: Vec<bool> = inst.starts.iter().zip(&inst.goals).map(|(s, g)| s == g).collect();
        for _ in 0..40 {
            if env.is_done() {
                break;
            }
            let old: Vec<Cell> = env.positions().to_vec();
            let actions: Vec<Action> = (0..k).map(|_| Action::ALL[rng.below(5) as usize]).collect();
            let expected = reference_outcomes(&grid, &old, &actions, rule);
            let before = env.metrics();
            let step = env.step(&actions);
            steps += 1;
            let after = env.metrics();
            let new = env.positions();
            assert_eq!(env.outcomes(), &expected[..], "world {world}: outcomes");
            for o in &expected {
                counts[*o as usize] += 1;
            }
            // Invariants of the executed move.
            let mut seen = vec![false; grid.num_cells()];
            for i in 0..k {
                assert!(grid.is_free(new[i]), "world {world}: agent {i} on an obstacle");
                assert!(!seen[new[i] as usize], "world {world}: vertex conflict at {}", new[i]);
                seen[new[i] as usize] = true;
                let (x0, y0) = grid.xy(old[i]);
                let (x1, y1) = grid.xy(new[i]);
                assert!(x0.abs_diff(x1) + y0.abs_diff(y1) <= 1, "world {world}: agent {i} jumped");
                assert_eq!(new[i] != old[i], env.outcomes()[i] == Moved);
                if new[i] == old[i] {
                    continue;
                }
                for j in 0..k {
                    assert!(!(j != i && new[i] == old[j] && new[j] == old[i]), "world {world}: swap {i} {j}");
                }
            }
            // Counters and rewards follow from the outcomes.
            let n = |o: Outcome| expected.iter().filter(|&&e| e == o).count() as u32;
            assert_eq!(after.ca - before.ca, n(Blocked));
            assert_eq!(after.co - before.co, n(Illegal));
            assert_eq!(after.tm - before.tm, n(Moved));
            let mut team = 0.0;
            for i in 0..k {
                let on_goal = new[i] == inst.goals[i];
                let r = match expected[i] {
                    Moved if on_goal && !arrived[i] => {
                        arrived[i] = true;
                        assert_eq!(env.rewards()[i], 20.0);
                        continue;
                    }
                    Moved => MOVE,
                    Blocked => HIT,
                    Stayed | Illegal if on_goal => STAY_ON,
                    Stayed | Illegal => STAY_OFF,
                };
                assert_eq!(env.rewards()[i], r, "world {world}: reward of {i}");
                team += r;
            }
            let all = (0..k).all(|i| new[i] == inst.goals[i]);
            assert_eq!(step.success, all);
            if all {
                team += 20.0 * k as f32;
            }
            assert!(close(step.team_reward, team), "{} != {team}", step.team_reward);
            // Order independence: a reversed agent order gives the reversed
            // result (lowest index first depends on the order by design).
            if rule == VertexRule::StopAll && steps % 7 == 0 {
                let perm: Vec<usize> = (0..k).rev().collect();
                let pinst = Instance {
                    grid: grid.clone(),
                    starts: perm.iter().map(|&p| old[p]).collect(),
                    goals: perm.iter().map(|&p| inst.goals[p]).collect(),
                };
                let mut penv = Env::new(&pinst, 10_000);
                if !penv.is_done() {
                    penv.step(&perm.iter().map(|&p| actions[p]).collect::<Vec<_>>());
                    for (i, &p) in perm.iter().enumerate() {
                        assert_eq!(penv.positions()[i], new[p]);
                        assert_eq!(penv.outcomes()[i], env.outcomes()[p]);
                    }
                }
            }
        }
    }
    assert!(steps > 5000, "{steps}");
    // The random walks did hit every outcome often.
    assert!(counts.iter().all(|&c| c > 1000), "{counts:?}");
}

// ---------------------------------------------------------------- misc API

#[test]
fn legal_actions_follow_edges_and_obstacles() {
    let rows = [".@.", "...", "..@"];
    let inst = instance(&rows, &[(0, 0), (1, 1), (2, 1)], &[(0, 2), (1, 2), (2, 0)]);
    let env = Env::new(&inst, 10);
    // Order: Stay, Up, Down, Left, Right.
    assert_eq!(env.legal_actions(0), [true, false, true, false, false]);
    assert_eq!(env.legal_actions(1), [true, false, true, true, true]);
    assert_eq!(env.legal_actions(2), [true, true, false, true, false]);
    let mut mask = vec![false; 15];
    env.legal_actions_into(&mut mask);
    assert_eq!(&mask[..5], &env.legal_actions(0));
    assert_eq!(&mask[5..10], &env.legal_actions(1));
    assert_eq!(&mask[10..], &env.legal_actions(2));
}

#[test]
fn legal_actions_ignore_other_agents() {
    // Other agents do not make a move illegal; only the map does.
    let inst = instance(&OPEN3, &[(0, 0), (1, 0)], &[(2, 2), (0, 2)]);
    let env = Env::new(&inst, 10);
    assert_eq!(env.legal_actions(0), [true, false, true, false, true]);
}

#[test]
#[should_panic(expected = "one action per agent")]
fn step_with_the_wrong_number_of_actions_panics() {
    let inst = instance(&OPEN3, &[(0, 0), (1, 0)], &[(2, 2), (0, 2)]);
    let mut env = Env::new(&inst, 10);
    env.step(&[Stay]);
}

#[test]
#[should_panic(expected = "mask buffer size")]
fn legal_actions_into_a_wrong_buffer_panics() {
    let inst = instance(&OPEN3, &[(0, 0)], &[(2, 2)]);
    let env = Env::new(&inst, 10);
    env.legal_actions_into(&mut [false; 4]);
}

#[test]
fn a_lingering_episode_runs_on_without_a_second_arrival_or_team_bonus() {
    let inst = instance(&["...."], &[(0, 0)], &[(1, 0)]);
    let mut env = Env::new(&inst, 10);
    let first = env.step(&[Right]);
    assert!(first.done && first.success && env.solved());
    assert_eq!((env.rewards()[0], first.team_reward), (20.0, 20.0), "arrival, and the team bonus 20 * 1");
    env.linger(3);
    assert!(!env.is_done() && env.solved(), "solved, and running on");
    let mut walk = |action, at: Xy, reward: f32, on_goal: bool| {
        let step = env.step(&[action]);
        assert_eq!(xy_positions(&env), [at]);
        assert_eq!(env.rewards(), [reward]);
        assert!(close(step.team_reward, reward), "no team bonus while lingering: {}", step.team_reward);
        assert_eq!(step.success, on_goal);
        assert!(env.solved());
        step.done
    };
    assert!(!walk(Right, (2, 0), MOVE, false));
    assert!(!walk(Left, (1, 0), MOVE, true), "back on the goal: no second +20, and it does not end");
    assert!(walk(Stay, (1, 0), STAY_ON, true), "ends three steps after the arrival");
    assert_eq!(env.t(), 4);
}

#[test]
fn only_a_solved_episode_lingers() {
    let inst = instance(&["...."], &[(0, 0)], &[(3, 0)]);
    let mut env = Env::new(&inst, 1);
    assert!(env.step(&[Right]).done && !env.solved());
    env.linger(5);
    assert!(env.is_done(), "cut at the cap: no lingering");
}
