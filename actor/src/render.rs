//! `cpl-actor render`: one episode, from a map and a result file, drawn as an
//! animated SVG that a browser plays by itself (SMIL, no script) and as PNG
//! stills of chosen steps, rasterised in pure Rust by resvg.
//!
//! This file reads and checks the episode and finds its collisions; [`draw`]
//! turns it into SVG.
//!
//! # Collisions
//!
//! The metrics count one agent collision (CA) for every agent the
//! environment stops, judged on the moves the agents *asked for*
//! ([`cpl_common::env`]): two movers asking for one cell (a vertex
//! conflict), two asking to swap, or a move into the cell of an agent that
//! stays. A result file holds only the executed positions, in which the
//! environment never leaves a vertex conflict or a swap, so those collisions
//! cannot be read back from the file alone. [`Episode::replay`] (`--replay`)
//! runs the file's solver again with the file's seed, insists that it
//! reproduces the trajectory exactly, and marks every agent it stopped at its
//! step, with the rule that stopped it. Without a replay the marks are the
//! vertex conflicts and swaps of the executed positions themselves, which a
//! file from another solver (or a broken one) may have.

mod draw;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use cpl_common::env::Outcome;
use cpl_common::movingai::{self, FormatError};
use cpl_common::{Action, Cell, Env, Instance, VertexRule};

use crate::instances::parse_name;
use crate::policy::PolicySpec;
use crate::result::{ResultFile, read_result};

pub use draw::{HOLD_STEPS, Style, agent_colour, animated_svg, still_svg, xml_escape};

/// `cpl-actor render`'s flags.
#[derive(Clone, Debug, clap::Args)]
pub struct RenderArgs {
    /// The world's .map file; its .scen (same stem) must sit beside it.
    #[arg(long)]
    pub instance: PathBuf,
    /// A result file in LaCAM's format (as `cpl-actor eval` writes them).
    #[arg(long)]
    pub result: PathBuf,
    /// Where the animated SVG goes.
    #[arg(long)]
    pub out: PathBuf,
    /// Milliseconds per timestep in the animation.
    #[arg(long, default_value_t = 300)]
    pub step_ms: u32,
    /// Pixels per grid cell.
    #[arg(long, default_value_t = 24)]
    pub cell: u32,
    /// Also write a PNG strip of the timesteps given by --at.
    #[arg(long, requires = "at")]
    pub png: Option<PathBuf>,
    /// Timesteps for the PNG strip, comma-separated (0 is the starts).
    #[arg(long, value_delimiter = ',', requires = "png")]
    pub at: Vec<usize>,
    /// Rerun the file's solver (its solver= and seed=, epsilon 0, no --unstick or --yield-after) to mark which
    /// agents it stopped and why: executed positions alone never show the collisions the metrics count.
    #[arg(long)]
    pub replay: bool,
}

/// Runs `cpl-actor render`.
pub fn run_command(args: RenderArgs) -> Result<()> {
    let style = Style::new(args.cell, args.step_ms)?;
    let mut episode = Episode::load(&args.instance, &args.result)?;
    if args.replay {
        episode.replay().with_context(|| format!("replaying {}", args.result.display()))?;
    }
    write(&args.out, animated_svg(&episode, &style).as_bytes())?;
    if let Some(png) = &args.png {
        let last = episode.timesteps() - 1;
        if let Some(t) = args.at.iter().find(|&&t| t > last) {
            bail!("--at {t}: the episode has timesteps 0 to {last}");
        }
        write(png, &still_png(&episode, &args.at, &style)?)?;
    }
    tracing::info!(
        out = %args.out.display(),
        timesteps = episode.timesteps(),
        collisions = episode.collisions.len(),
        "rendered"
    );
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// A PNG of the still frames of `steps`, side by side.
pub fn still_png(episode: &Episode, steps: &[usize], style: &Style) -> Result<Vec<u8>> {
    let svg = still_svg(episode, steps, style);
    let tree = resvg::usvg::Tree::from_str(&svg, &resvg::usvg::Options::default())
        .context("the still frames' SVG does not parse (a bug in the renderer)")?;
    let size = tree.size().to_int_size();
    let mut pixmap = resvg::tiny_skia::Pixmap::new(size.width(), size.height())
        .with_context(|| format!("cannot make a {}x{} image", size.width(), size.height()))?;
    resvg::render(&tree, resvg::tiny_skia::Transform::identity(), &mut pixmap.as_mut());
    pixmap.encode_png().context("encoding the PNG")
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("{map} has no scenario beside it (expected {scen})")]
    NoScen { map: PathBuf, scen: PathBuf },
    #[error("{result}: agents={found}, but the instance {map} has {expected} agents")]
    AgentCount { result: PathBuf, map: PathBuf, found: usize, expected: usize },
    #[error("{result}:{line}: {message}")]
    Mismatch { result: PathBuf, line: usize, message: String },
    #[error("{0}")]
    Replay(String),
}

/// What kind of collision stopped an agent (or, unreplayed, what the
/// executed positions show).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CollisionKind {
    /// Two or more agents in, or asking for, one cell: that cell.
    Vertex(Cell),
    /// Two agents swapping, or asking to swap: this agent's cell and the other's.
    Swap(Cell, Cell),
    /// Replayed only: asked for the cell of an agent that stayed (rule 4).
    Blocked,
    /// Replayed only: asked to move off the map or into an obstacle (CO).
    Obstacle,
}

/// One agent's collision in the step that ends at timestep `step`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Collision {
    pub step: usize,
    pub agent: usize,
    pub kind: CollisionKind,
}

/// One episode, checked against its instance.
#[derive(Clone, Debug)]
pub struct Episode {
    pub instance: Instance,
    /// `agents` cells per timestep, from t = 0 (the starts).
    pub trajectory: Vec<Cell>,
    pub collisions: Vec<Collision>,
    /// Whether [`Episode::collisions`] came from a replay.
    pub replayed: bool,
    /// The result file's own header, for the caption and the replay.
    pub header: Vec<(String, String)>,
}

impl Episode {
    /// Reads `map`, the `.scen` beside it and `result`, and checks that they
    /// belong together: the agent count, every start and goal, every
    /// position on a free cell, every move to a 4-neighbour or the same cell.
    pub fn load(map: &Path, result: &Path) -> Result<Episode, RenderError> {
        let scen = map.with_extension("scen");
        if !scen.is_file() {
            return Err(RenderError::NoScen { map: map.to_path_buf(), scen });
        }
        let file = read_result(result)?;
        let grid = movingai::read_map(map)?;
        let entries = movingai::read_scen(&scen)?;
        // A `{agents}_{density}_{id}` world uses that many scenario rows; any
        // other takes the first rows, as many as the result has agents.
        let stem = map.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        let expected = parse_name(stem).map_or(file.agents.min(entries.len()), |(agents, _, _)| agents);
        if expected != file.agents {
            return Err(RenderError::AgentCount {
                result: result.to_path_buf(),
                map: map.to_path_buf(),
                found: file.agents,
                expected,
            });
        }
        let instance = movingai::instance_from_scen(&grid, &entries, Some(expected), &scen)?;
        let trajectory = check(&file, &instance, &entries, result, &scen)?;
        let collisions = executed_collisions(&trajectory, expected);
        Ok(Episode { instance, trajectory, collisions, replayed: false, header: file.header })
    }

    pub fn agents(&self) -> usize {
        self.instance.starts.len()
    }

    /// Timesteps, t = 0 included.
    pub fn timesteps(&self) -> usize {
        self.trajectory.len() / self.agents()
    }

    pub fn at(&self, t: usize) -> &[Cell] {
        let k = self.agents();
        &self.trajectory[t * k..(t + 1) * k]
    }

    /// A header value of the result file.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.header.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    /// Runs the file's solver again with its seed (a learned policy
    /// greedily, as `cpl-actor eval` does by default) and replaces the
    /// collisions with the agents it stopped. Refuses if the replay does not
    /// reproduce the trajectory.
    pub fn replay(&mut self) -> Result<(), RenderError> {
        let fail = |m: String| RenderError::Replay(m);
        let solver = self.get("solver").ok_or_else(|| fail("the result file names no solver= to replay".into()))?;
        let spec: PolicySpec = solver.parse().map_err(|e| fail(format!("solver={solver}: {e}")))?;
        let seed_text = self.get("seed").ok_or_else(|| fail("the result file has no seed= to replay with".into()))?;
        let seed: u64 = seed_text.trim().parse().map_err(|_| fail(format!("seed={seed_text}: not a whole number")))?;
        let opts = crate::policy::LearnedOptions { guide: spec.default_guide(), ..Default::default() };
        let mut policy = spec.build(opts).map_err(|e| fail(format!("solver={solver}: {e}")))?;
        if let Some(max) = policy.max_agents().filter(|&max| max < self.agents()) {
            let agents = self.agents();
            return Err(fail(format!("{solver} drives teams of at most {max} agents; the episode has {agents}")));
        }
        let rule: VertexRule = match self.get("vertex_rule") {
            None => VertexRule::default(),
            Some(text) => text.trim().parse().map_err(|e: String| fail(format!("vertex_rule={text}: {e}")))?,
        };
        let steps = self.timesteps() - 1;
        let mut env = Env::new(&self.instance, steps as u32).with_vertex_rule(rule);
        policy.reset(&env, seed);
        let grid = &self.instance.grid;
        let mut actions = vec![Action::Stay; self.agents()];
        let mut collisions = Vec::new();
        for t in 1..=steps {
            if env.is_done() {
                return Err(fail(format!("{solver} finished at timestep {}, the file goes on to {steps}", t - 1)));
            }
            policy.act(&env, &mut actions);
            let here = env.positions().to_vec();
            let asked: Vec<Option<Cell>> = here.iter().zip(&actions).map(|(&c, &a)| grid.apply(c, a)).collect();
            env.step(&actions);
            for (agent, outcome) in env.outcomes().iter().enumerate() {
                let kind = match outcome {
                    Outcome::Blocked => stopped_by(agent, &here, &asked),
                    Outcome::Illegal => CollisionKind::Obstacle,
                    Outcome::Stayed | Outcome::Moved => continue,
                };
                collisions.push(Collision { step: t, agent, kind });
            }
            if let Some(i) = (0..self.agents()).find(|&i| env.positions()[i] != self.at(t)[i]) {
                let (x, y) = grid.xy(env.positions()[i]);
                let (fx, fy) = grid.xy(self.at(t)[i]);
                return Err(fail(format!(
                    "{solver} with seed {seed} puts agent {i} at ({x},{y}) at timestep {t}, the file at ({fx},{fy}): \
                     the file was not written by this solver, seed and epsilon 0 (without --unstick or --yield-after)"
                )));
            }
        }
        self.collisions = collisions;
        self.replayed = true;
        Ok(())
    }
}

/// Which rule stopped mover `agent`, judged on the asked-for cells as the
/// environment judges them: a shared target first, then a swap, else a chain.
fn stopped_by(agent: usize, here: &[Cell], asked: &[Option<Cell>]) -> CollisionKind {
    let moves = |j: usize| asked[j].is_some_and(|c| c != here[j]);
    let Some(target) = asked[agent] else { return CollisionKind::Obstacle };
    let others = (0..here.len()).filter(|&j| j != agent && moves(j));
    if others.clone().any(|j| asked[j] == Some(target)) {
        return CollisionKind::Vertex(target);
    }
    if others.clone().any(|j| here[j] == target && asked[j] == Some(here[agent])) {
        return CollisionKind::Swap(here[agent], target);
    }
    CollisionKind::Blocked
}

/// The file's trajectory as cells, after checking it against the instance.
fn check(
    file: &ResultFile,
    instance: &Instance,
    entries: &[movingai::ScenEntry],
    result: &Path,
    scen: &Path,
) -> Result<Vec<Cell>, RenderError> {
    let grid = &instance.grid;
    let err = |line: usize, message: String| RenderError::Mismatch { result: result.to_path_buf(), line, message };
    for (what, line, listed, wanted) in [
        ("start", file.starts_line, &file.starts, &instance.starts),
        ("goal", file.goals_line, &file.goals, &instance.goals),
    ] {
        for (i, (&xy, &cell)) in listed.iter().zip(wanted).enumerate() {
            let (x, y) = grid.xy(cell);
            if xy != (x, y) {
                return Err(err(
                    line,
                    format!(
                        "agent {i}'s {what} is ({},{}), the scenario gives ({x},{y}) ({}:{})",
                        xy.0,
                        xy.1,
                        scen.display(),
                        entries[i].line
                    ),
                ));
            }
        }
    }
    let k = file.agents;
    let mut cells = Vec::with_capacity(file.solution.len());
    for (t, &line) in file.solution_lines.iter().enumerate() {
        for (i, &(x, y)) in file.solution[t * k..(t + 1) * k].iter().enumerate() {
            if x >= grid.width() || y >= grid.height() {
                let (w, h) = (grid.width(), grid.height());
                return Err(err(line, format!("agent {i} at ({x},{y}) is outside the {w}x{h} map")));
            }
            let c = grid.cell(x, y);
            if grid.is_blocked(c) {
                return Err(err(line, format!("agent {i} at ({x},{y}) is on an obstacle")));
            }
            if t == 0 && c != instance.starts[i] {
                return Err(err(line, format!("agent {i} is at ({x},{y}) at timestep 0, not on its start")));
            }
            if t > 0 {
                let (px, py) = grid.xy(cells[(t - 1) * k + i]);
                if Action::between((px, py), (x, y)).is_none() {
                    return Err(err(line, format!("agent {i} jumps from ({px},{py}) to ({x},{y}), not a 4-neighbour")));
                }
            }
            cells.push(c);
        }
    }
    Ok(cells)
}

/// The vertex conflicts (agents sharing a cell) and swaps (two agents
/// trading cells in one step) in an executed trajectory, one per agent
/// involved, as the metrics count agents.
fn executed_collisions(trajectory: &[Cell], k: usize) -> Vec<Collision> {
    let mut out = Vec::new();
    for (step, now) in trajectory.chunks(k).enumerate() {
        for (agent, &c) in now.iter().enumerate() {
            let shared = now.iter().enumerate().any(|(j, &d)| j != agent && d == c);
            if shared {
                out.push(Collision { step, agent, kind: CollisionKind::Vertex(c) });
            }
        }
        if step == 0 {
            continue;
        }
        let before = &trajectory[(step - 1) * k..step * k];
        for agent in 0..k {
            let moved = before[agent] != now[agent];
            if moved && (0..k).any(|j| j != agent && before[agent] == now[j] && before[j] == now[agent]) {
                out.push(Collision { step, agent, kind: CollisionKind::Swap(before[agent], now[agent]) });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn executed_collisions_find_shared_cells_and_swaps() {
        // Three agents on a row of cells 0..4; t=1: agents 0 and 1 swap,
        // t=2: agents 1 and 2 share cell 3.
        let traj = [0, 1, 3, /**/ 1, 0, 3, /**/ 1, 3, 3];
        let found = executed_collisions(&traj, 3);
        assert_eq!(
            found,
            vec![
                Collision { step: 1, agent: 0, kind: CollisionKind::Swap(0, 1) },
                Collision { step: 1, agent: 1, kind: CollisionKind::Swap(1, 0) },
                Collision { step: 2, agent: 1, kind: CollisionKind::Vertex(3) },
                Collision { step: 2, agent: 2, kind: CollisionKind::Vertex(3) },
            ]
        );
        // Following into a cell being left is no collision.
        assert!(executed_collisions(&[0, 1, /**/ 1, 2], 2).is_empty());
    }

    #[test]
    fn stopped_agents_are_classified_by_the_first_rule_that_applies() {
        // Agents at 0 and 2 both ask for 1; agent 3 asks for 4, whose
        // occupant asks for 3; agent 5 asks for 6, where agent 6 stays.
        let here = [0, 2, 3, 4, 5, 6];
        let asked = [Some(1), Some(1), Some(4), Some(3), Some(6), Some(6)];
        assert_eq!(stopped_by(0, &here, &asked), CollisionKind::Vertex(1));
        assert_eq!(stopped_by(1, &here, &asked), CollisionKind::Vertex(1));
        assert_eq!(stopped_by(2, &here, &asked), CollisionKind::Swap(3, 4));
        assert_eq!(stopped_by(4, &here, &asked), CollisionKind::Blocked);
    }
}
