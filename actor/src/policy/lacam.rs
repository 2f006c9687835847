//! LaCAM, lazy constraints addition search for MAPF (Okumura, AAAI 2023),
//! the complete search-based baseline, following the reference `lacam`
//! (Kei18; its minimal Python port, `pylacam`):
//!
//! - A high-level depth-first search over configurations (every agent's
//!   cell), from the starts to the goals. Each configuration keeps PIBT's
//!   priorities (its parent's, plus 1 for an agent off its goal, the
//!   fractional part for one on it) and the agents' order by them.
//! - Its successors are made lazily: each configuration holds a
//!   breadth-first tree of constraints ("agent `order[0]` goes to cell v,
//!   then agent `order[1]` to cell u, ..."), and each visit takes the next
//!   constraint set, grows the tree one agent deeper under it, and asks
//!   PIBT ([`Inheritance::generate`]) for a configuration that obeys it.
//!   A configuration seen before is revisited instead of added. Since the
//!   constraint trees eventually enumerate every successor, the search is
//!   complete: given time, it finds a solution whenever one exists.
//!
//! Guided LaCAM (`guided-lacam:PATH`) generates configurations with guided
//! PIBT instead: at each configuration it expands, every agent's network
//! runs on its own view of that configuration (its LSTM state the one it
//! had at the parent configuration), and its Q-values order its next
//! cells ([`QOrder`], the `--guide` orders of guided play). A forward pass
//! costs milliseconds where PIBT's own order costs microseconds, so once
//! the network has seen [`NET_AGENT_STEPS`] agent observations the
//! configurations expanded from then on use PIBT's order: the search stays
//! complete and keeps most of its speed on the hard worlds.
//!
//! The policy plans the whole solution when an episode starts, within its
//! time budget, then plays it. A search that runs out of time or space
//! plays nothing (every agent stays), so the world counts as unsolved, as
//! in the reference figures (`shared/benchmarks/pico-20x20-lacam.csv`).

use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant};

use std::path::Path;

use cpl_common::nets::LstmState;
use cpl_common::{Action, AgentIndex, Cell, Env, Rng};

use super::guided::{GuideOrder, QOrder};
use super::learned::load_network;
use super::network::NetworkDriver;
use super::pibt::{DistanceOrder, Inheritance, Preferences};
use super::{DistanceTables, LearnedError, LearnedOptions, Policy};

/// The reference's budget per world.
pub const DEFAULT_BUDGET: Duration = Duration::from_secs(5);

/// How many agent observations guided LaCAM puts through the network per
/// world: 25,000 / team size configurations (3,125 at 8 agents, 390 at
/// 64), about half of a 5 s budget on this machine. A count, not a time,
/// so the same seed gives the same plan however busy the machine is.
pub const NET_AGENT_STEPS: usize = 25_000;

/// Guided LaCAM's order when none is named, chosen on the validation
/// worlds (docs/baselines.md, "Guided LaCAM"): `dist-q`, PIBT's order with
/// the network breaking its ties. In guided play a deterministic order can
/// cycle; here the search's revisits break the cycle.
pub const GUIDED_LACAM_ORDER: GuideOrder = GuideOrder::DistQ;

const NONE: u32 = u32::MAX;

/// One configuration of the high-level search.
struct Node {
    config: Vec<Cell>,
    parent: u32,
    priority: Vec<f64>,
    /// Agents by decreasing priority (ties by index).
    order: Vec<u32>,
    /// Constraint sets still to try, as indices into [`Search::constraints`].
    tree: VecDeque<u32>,
    /// Guided: which agents have stood on their goals (the observation's
    /// `arrived`), the LSTM states the network starts from here (`None`
    /// once the network's share is spent), and, once expanded, the
    /// Q-values here and the states after them.
    arrived: Vec<bool>,
    state: Option<LstmState>,
    q: Vec<f32>,
    state_after: Option<LstmState>,
}

/// A constraint set, as a chain: the agent `who` goes to `to`, and so do
/// the constraints of `parent` (`depth` of them in all, this one included).
#[derive(Clone, Copy)]
struct Constraint {
    parent: u32,
    who: u32,
    to: Cell,
    depth: u32,
}

/// What a search found, for the tests and the log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SearchReport {
    pub solved: bool,
    /// Configurations generated.
    pub nodes: usize,
    pub elapsed: Duration,
}

/// Guided LaCAM's network and preferences.
struct NetGuide {
    driver: NetworkDriver,
    index: AgentIndex,
    prefs: QOrder,
}

pub struct Lacam {
    budget: Duration,
    prefs: DistanceOrder,
    guide: Option<NetGuide>,
    core: Inheritance,
    /// The plan being played: configurations from the starts to the goals.
    plan: Vec<Vec<Cell>>,
    t: usize,
    report: SearchReport,
}

impl Lacam {
    pub fn new(budget: Duration) -> Lacam {
        Lacam {
            budget,
            prefs: DistanceOrder { dist: DistanceTables::default(), rng: Rng::new(0) },
            guide: None,
            core: Inheritance::default(),
            plan: Vec::new(),
            t: 0,
            report: SearchReport::default(),
        }
    }

    /// Guided LaCAM with the network at `path` (`guided-lacam:PATH`);
    /// `opts.guide` and `opts.epsilon` shape its preferences as in guided
    /// play.
    pub fn guided(path: &Path, opts: LearnedOptions, budget: Duration) -> Result<Lacam, LearnedError> {
        let (driver, index) = load_network(path, opts)?;
        let mut lacam = Lacam::new(budget);
        lacam.guide = Some(NetGuide { driver, index, prefs: QOrder::new(&opts) });
        Ok(lacam)
    }

    /// The last search's outcome.
    pub fn report(&self) -> &SearchReport {
        &self.report
    }

    fn search(&mut self, env: &Env) -> Option<Vec<Vec<Cell>>> {
        let started = Instant::now();
        let deadline = started + self.budget;
        let cells = env.grid().num_cells() as f64;
        let goals = env.goals();
        let dist = &self.prefs.dist;
        let start = env.positions().to_vec();
        let priority: Vec<f64> = start.iter().enumerate().map(|(i, &s)| dist.get(i, s) as f64 / cells).collect();
        let mut root = Search::node(start, NONE, priority);
        root.arrived = env.arrived().to_vec();
        if let Some(g) = &self.guide {
            root.state = Some(g.driver.initial_state(env.num_agents()).expect("an LSTM state for a validated team"));
        }
        let mut net_left = NET_AGENT_STEPS / env.num_agents().max(1);
        let stopped = vec![false; env.num_agents()];
        let mut s = Search { nodes: vec![root], constraints: Vec::new(), explored: HashMap::new() };
        s.explored.insert(s.nodes[0].config.clone(), 0);
        s.constraints.push(Constraint { parent: NONE, who: NONE, to: 0, depth: 0 });
        s.nodes[0].tree.push_back(0);
        let mut open: Vec<u32> = vec![0];
        let (mut fixed, mut next) = (Vec::new(), Vec::new());
        let mut visits = 0u64;
        let found = loop {
            let Some(&n) = open.last() else { break None };
            visits += 1;
            if visits.is_multiple_of(256) && Instant::now() >= deadline {
                break None;
            }
            let node = &mut s.nodes[n as usize];
            if node.config == goals {
                break Some(n);
            }
            let Some(c) = node.tree.pop_front() else {
                open.pop();
                continue;
            };
            let constraint = s.constraints[c as usize];
            if (constraint.depth as usize) < node.order.len() {
                // One agent deeper: every cell the next agent may take.
                let i = node.order[constraint.depth as usize];
                let here = node.config[i as usize];
                let mut options = [here; 5];
                let mut m = 1;
                for v in env.grid().neighbours(here) {
                    options[m] = v;
                    m += 1;
                }
                self.prefs.rng.shuffle(&mut options[..m]);
                for &to in &options[..m] {
                    let id = s.constraints.len() as u32;
                    s.constraints.push(Constraint { parent: c, who: i, to, depth: constraint.depth + 1 });
                    s.nodes[n as usize].tree.push_back(id);
                }
            }
            fixed.clear();
            let mut k = c;
            while k != NONE && s.constraints[k as usize].who != NONE {
                let cc = s.constraints[k as usize];
                fixed.push((cc.who, cc.to));
                k = cc.parent;
            }
            fixed.reverse();
            let node = &mut s.nodes[n as usize];
            if let Some(g) = &mut self.guide
                && node.q.is_empty()
                && net_left > 0
                && let Some(state) = &node.state
            {
                net_left -= 1;
                let after = g
                    .driver
                    .step_at(&node.config, goals, &node.arrived, &stopped, g.index, state)
                    .expect("network step on validated shapes");
                node.q = g.driver.last_q().to_vec();
                node.state_after = Some(after);
            }
            let node = &s.nodes[n as usize];
            let prefs: &mut dyn Preferences = match &mut self.guide {
                Some(g) if !node.q.is_empty() => {
                    g.prefs.q.clone_from(&node.q);
                    &mut g.prefs
                }
                _ => &mut self.prefs,
            };
            if !self.core.generate(env, &node.config, &node.order, &fixed, prefs, &mut next) {
                continue;
            }
            match s.explored.get(&next) {
                Some(&known) => open.push(known),
                None => {
                    let priority = node
                        .priority
                        .iter()
                        .enumerate()
                        .map(|(i, &p)| if next[i] == goals[i] { p - p.floor() } else { p + 1.0 })
                        .collect();
                    let arrived = node.arrived.iter().zip(next.iter().zip(goals)).map(|(&a, (c, g))| a || c == g).collect();
                    let state = node.state_after.clone();
                    let id = s.nodes.len() as u32;
                    let mut child = Search::node(next.clone(), n, priority);
                    child.arrived = arrived;
                    child.state = state;
                    child.tree.push_back(0);
                    s.nodes.push(child);
                    s.explored.insert(next.clone(), id);
                    open.push(id);
                }
            }
        };
        self.report = SearchReport { solved: found.is_some(), nodes: s.nodes.len(), elapsed: started.elapsed() };
        let mut n = found?;
        let mut plan = Vec::new();
        while n != NONE {
            let node = &mut s.nodes[n as usize];
            plan.push(std::mem::take(&mut node.config));
            n = node.parent;
        }
        plan.reverse();
        Some(plan)
    }
}

struct Search {
    nodes: Vec<Node>,
    constraints: Vec<Constraint>,
    explored: HashMap<Vec<Cell>, u32>,
}

impl Search {
    fn node(config: Vec<Cell>, parent: u32, priority: Vec<f64>) -> Node {
        let mut order: Vec<u32> = (0..config.len() as u32).collect();
        // Stable: equal priorities keep index order.
        order.sort_by(|&a, &b| priority[b as usize].total_cmp(&priority[a as usize]));
        Node { config, parent, priority, order, tree: VecDeque::new(), arrived: Vec::new(), state: None, q: Vec::new(), state_after: None }
    }
}

impl Policy for Lacam {
    fn reset(&mut self, env: &Env, seed: u64) {
        self.prefs.dist.reset(env);
        self.prefs.rng = Rng::new(seed);
        if let Some(g) = &mut self.guide {
            g.prefs.dist.reset(env);
            g.prefs.rng = Rng::new(seed);
            // The harness checks team sizes before running (see `eval`).
            g.driver.reset(env).expect("observer for a validated instance");
        }
        self.core.size_for(env);
        self.plan = self.search(env).unwrap_or_default();
        self.t = 0;
    }

    fn act(&mut self, env: &Env, actions: &mut [Action]) {
        let grid = env.grid();
        let on_plan = self.plan.get(self.t).is_some_and(|c| c.as_slice() == env.positions());
        match self.plan.get(self.t + 1) {
            Some(next) if on_plan => {
                for (i, a) in actions.iter_mut().enumerate() {
                    *a = Action::between(grid.xy(env.positions()[i]), grid.xy(next[i])).unwrap_or(Action::Stay);
                }
                self.t += 1;
            }
            _ => actions.fill(Action::Stay),
        }
    }

    /// Guided: the widest team the network's one-hot index admits.
    fn max_agents(&self) -> Option<usize> {
        self.guide.as_ref().map(|g| g.driver.layout().index_width)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::{Instance, WorldSpec};

    #[test]
    fn solves_a_corridor_swap_pibt_cannot() {
        // Two agents must trade ends of a corridor with one side pocket:
        //   . . . . .
        //   @ @ . @ @
        // Agent 0 at (0,0) wants (4,0), agent 1 at (4,0) wants (0,0).
        let grid = cpl_common::Grid::from_ascii(&[".....", "@@.@@"]);
        let inst = Instance::from_xy(grid, &[(0, 0), (4, 0)], &[(4, 0), (0, 0)]);
        let env = Env::new(&inst, 64);
        let mut lacam = Lacam::new(Duration::from_secs(5));
        lacam.reset(&env, 1);
        assert!(lacam.report().solved, "{:?}", lacam.report());
        let r = crate::rollout::rollout(&inst, &mut lacam, 64, 1, cpl_common::VertexRule::StopAll);
        assert!(r.metrics.success, "{:?}", r.metrics);
    }

    #[test]
    fn an_unsolvable_world_ends_within_the_budget_and_everyone_stays() {
        // A corridor with no room to pass: the two can never trade ends.
        let grid = cpl_common::Grid::from_ascii(&["...."]);
        let inst = Instance::from_xy(grid, &[(0, 0), (3, 0)], &[(3, 0), (0, 0)]);
        let env = Env::new(&inst, 16);
        let mut lacam = Lacam::new(Duration::from_millis(200));
        lacam.reset(&env, 1);
        assert!(!lacam.report().solved);
        let mut actions = vec![Action::Up; 2];
        lacam.act(&env, &mut actions);
        assert_eq!(actions, vec![Action::Stay; 2]);
    }

    #[test]
    fn random_worlds_are_solved_without_conflicts() {
        let mut rng = Rng::new(7);
        for (agents, density) in [(8, 0.1), (16, 0.2), (32, 0.3)] {
            let spec = WorldSpec { width: 12, height: 12, density, agents };
            let inst = spec.generate(&mut rng).unwrap();
            let mut lacam = Lacam::new(Duration::from_secs(10));
            let r = crate::rollout::rollout(&inst, &mut lacam, 256, 3, cpl_common::VertexRule::StopAll);
            assert!(r.metrics.success, "{agents} agents at {density}: {:?}", lacam.report());
            for t in 1..r.timesteps() {
                let (a, b) = (r.at(t - 1), r.at(t));
                for i in 0..agents {
                    for j in i + 1..agents {
                        assert_ne!(b[i], b[j], "vertex conflict at t={t}");
                        assert!(!(a[i] == b[j] && a[j] == b[i]), "swap at t={t}");
                    }
                }
            }
        }
    }
}
