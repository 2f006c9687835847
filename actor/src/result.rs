//! Result files in the format LaCAM writes, so existing MAPF tools (Kei18's
//! mapf-visualizer among them) read them:
//!
//! ```text
//! agents=2
//! map_file=8_0.1_3.map
//! solver=pibt
//! solved=1
//! soc=11
//! makespan=7
//! comp_time=0
//! ca=0
//! co=0
//! tm=11
//! seed=123
//! starts=(0,0),(5,3),
//! goals=(4,2),(1,1),
//! solution=
//! 0:(0,0),(5,3),
//! 1:(1,0),(4,3),
//! ```
//!
//! `x` is the column and `y` the row; the solution lists every timestep from
//! t = 0 (the starts) to the last executed step. `comp_time` is in
//! milliseconds; `ca`, `co`, `tm` are ours.

use std::fmt::Write as _;
use std::path::Path;

use cpl_common::movingai::FormatError;
use cpl_common::{Cell, Grid, VertexRule};

use crate::rollout::Rollout;

/// What the result file says besides the trajectory.
pub struct ResultHeader<'a> {
    pub map_file: &'a str,
    pub solver: &'a str,
    pub comp_time_ms: f64,
    pub seed: u64,
    /// Written as `vertex_rule=` only when it is not the default.
    pub vertex_rule: VertexRule,
}

/// The text of a result file.
pub fn result_text(grid: &Grid, header: &ResultHeader<'_>, r: &Rollout) -> String {
    let m = &r.metrics;
    let mut s = String::with_capacity(64 + r.trajectory.len() * 8);
    let _ = write!(
        s,
        "agents={}\nmap_file={}\nsolver={}\nsolved={}\nsoc={}\nmakespan={}\ncomp_time={:.3}\nca={}\nco={}\ntm={}\nseed={}\n",
        r.agents,
        header.map_file,
        header.solver,
        m.success as u8,
        r.soc,
        m.makespan,
        header.comp_time_ms,
        m.ca,
        m.co,
        m.tm,
        header.seed,
    );
    if header.vertex_rule != VertexRule::default() {
        let _ = writeln!(s, "vertex_rule={}", header.vertex_rule);
    }
    s.push_str("starts=");
    push_cells(&mut s, grid, r.at(0));
    s.push_str("goals=");
    push_cells(&mut s, grid, &r.goals);
    s.push_str("solution=\n");
    for t in 0..r.timesteps() {
        let _ = write!(s, "{t}:");
        push_cells(&mut s, grid, r.at(t));
    }
    s
}

fn push_cells(s: &mut String, grid: &Grid, cells: &[Cell]) {
    for &c in cells {
        let (x, y) = grid.xy(c);
        let _ = write!(s, "({x},{y}),");
    }
    s.push('\n');
}

/// A result file read back, as `cpl-actor render` needs it. Positions are
/// `(x, y)` as written; nothing here knows the map yet.
#[derive(Clone, Debug, PartialEq)]
pub struct ResultFile {
    pub agents: usize,
    /// Every `key=value` header line before `solution=`, in file order.
    pub header: Vec<(String, String)>,
    pub starts: Vec<(u32, u32)>,
    pub starts_line: usize,
    pub goals: Vec<(u32, u32)>,
    pub goals_line: usize,
    /// `agents` positions per timestep, from t = 0.
    pub solution: Vec<(u32, u32)>,
    /// The 1-based line of each timestep, for errors found later.
    pub solution_lines: Vec<usize>,
}

impl ResultFile {
    /// Timesteps in the solution, t = 0 included.
    pub fn timesteps(&self) -> usize {
        self.solution_lines.len()
    }

    /// A header value by key.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.header.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }
}

fn result_err(path: &Path, line: usize, message: impl Into<String>) -> FormatError {
    FormatError::Parse { path: path.to_path_buf(), line, message: message.into() }
}

/// Reads a result file.
pub fn read_result(path: &Path) -> Result<ResultFile, FormatError> {
    let text = std::fs::read_to_string(path).map_err(|source| FormatError::Io { path: path.to_path_buf(), source })?;
    parse_result(&text, path)
}

/// Parses result-file text; `path` is only used in errors. Header keys other
/// than `agents`, `starts`, `goals` and `solution` are kept but not required,
/// so LaCAM's own files (with keys we do not write) read too.
pub fn parse_result(text: &str, path: &Path) -> Result<ResultFile, FormatError> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    let mut header = Vec::new();
    let mut agents = None;
    let mut starts = None;
    let mut goals = None;
    let mut solution_line = 0;
    for (n, line) in lines.by_ref() {
        if line.trim().is_empty() {
            continue;
        }
        let Some((key, value)) = line.split_once('=') else {
            let message = format!("expected a 'key=value' header line ('solution=' before the timesteps), got '{line}'");
            return Err(result_err(path, n, message));
        };
        match key {
            "solution" => {
                solution_line = n;
                break;
            }
            "agents" => {
                let k = value.trim().parse().ok().filter(|&k: &usize| k > 0);
                agents = Some(k.ok_or_else(|| {
                    result_err(path, n, format!("agents must be a whole number of at least 1, got '{value}'"))
                })?);
            }
            "starts" => starts = Some((n, parse_cells(value, path, n)?)),
            "goals" => goals = Some((n, parse_cells(value, path, n)?)),
            _ => {}
        }
        header.push((key.to_string(), value.to_string()));
    }
    let missing = |what: &str| FormatError::File { path: path.to_path_buf(), message: format!("no '{what}=' line") };
    if solution_line == 0 {
        return Err(missing("solution"));
    }
    let agents = agents.ok_or_else(|| missing("agents"))?;
    let (starts_line, starts) = starts.ok_or_else(|| missing("starts"))?;
    let (goals_line, goals) = goals.ok_or_else(|| missing("goals"))?;
    for (line, what, cells) in [(starts_line, "starts", &starts), (goals_line, "goals", &goals)] {
        if cells.len() != agents {
            return Err(result_err(path, line, format!("{what} lists {} cells, agents={agents}", cells.len())));
        }
    }
    let mut solution = Vec::new();
    let mut solution_lines = Vec::new();
    for (n, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let expected = solution_lines.len();
        let Some((t, cells)) = line.split_once(':') else {
            return Err(result_err(path, n, format!("expected timestep line '{expected}:(x,y),...', got '{line}'")));
        };
        if t.trim().parse::<usize>().ok() != Some(expected) {
            return Err(result_err(path, n, format!("expected timestep {expected}, got '{t}'")));
        }
        let cells = parse_cells(cells, path, n)?;
        if cells.len() != agents {
            let message = format!("timestep {expected} lists {} cells, agents={agents}", cells.len());
            return Err(result_err(path, n, message));
        }
        solution.extend(cells);
        solution_lines.push(n);
    }
    if solution_lines.is_empty() {
        let message = "the solution has no timesteps (expected at least '0:' with the starts)";
        return Err(result_err(path, solution_line, message));
    }
    Ok(ResultFile { agents, header, starts, starts_line, goals, goals_line, solution, solution_lines })
}

/// `(x,y),(x,y),...` with an optional trailing comma.
fn parse_cells(text: &str, path: &Path, line: usize) -> Result<Vec<(u32, u32)>, FormatError> {
    let mut cells = Vec::new();
    let mut rest = text.trim();
    while !rest.is_empty() {
        let bad = || result_err(path, line, format!("expected cells as '(x,y),(x,y),...', got '{}'", text.trim()));
        let inner = rest.strip_prefix('(').ok_or_else(bad)?;
        let (pair, after) = inner.split_once(')').ok_or_else(bad)?;
        let (x, y) = pair.split_once(',').ok_or_else(bad)?;
        let coord = |v: &str| {
            v.trim().parse::<u32>().map_err(|_| {
                result_err(path, line, format!("cell {}: '{}' is not a whole number", cells.len() + 1, v.trim()))
            })
        };
        cells.push((coord(x)?, coord(y)?));
        rest = after.trim_start();
        rest = rest.strip_prefix(',').unwrap_or(rest).trim_start();
    }
    Ok(cells)
}

#[cfg(test)]
mod tests {
    use cpl_common::Instance;

    use super::*;
    use crate::policy::Pibt;
    use crate::rollout::rollout;

    #[test]
    fn a_written_result_reads_back() {
        let grid = Grid::from_ascii(&["....", ".@..", "...."]);
        let instance = Instance::from_xy(grid, &[(0, 0), (3, 2)], &[(3, 2), (0, 0)]);
        let r = rollout(&instance, &mut Pibt::default(), 64, 1, VertexRule::StopAll);
        let header =
            ResultHeader { map_file: "x.map", solver: "pibt", comp_time_ms: 0.5, seed: 1, vertex_rule: VertexRule::StopAll };
        let text = result_text(&instance.grid, &header, &r);
        let file = parse_result(&text, Path::new("x.txt")).unwrap();
        let xy = |cells: &[Cell]| cells.iter().map(|&c| instance.grid.xy(c)).collect::<Vec<_>>();
        assert_eq!(file.agents, 2);
        assert_eq!(file.starts, xy(&instance.starts));
        assert_eq!(file.goals, xy(&instance.goals));
        assert_eq!(file.solution, xy(&r.trajectory));
        assert_eq!(file.timesteps(), r.timesteps());
        assert_eq!(file.get("solver"), Some("pibt"));
        assert_eq!(file.get("makespan"), Some(r.metrics.makespan.to_string().as_str()));
        assert_eq!((file.starts_line, file.goals_line, file.solution_lines[0]), (12, 13, 15));
    }

    #[test]
    fn malformed_results_name_the_line() {
        let good = "agents=1\nstarts=(0,0),\ngoals=(1,0),\nsolution=\n0:(0,0),\n1:(1,0),\n";
        let err = |text: &str| parse_result(text, Path::new("r.txt")).unwrap_err().to_string();
        assert_eq!(
            err(&good.replace("agents=1", "agents=x")),
            "r.txt:1: agents must be a whole number of at least 1, got 'x'"
        );
        assert_eq!(err(&good.replace("goals=(1,0),", "goals=(1,-1),")), "r.txt:3: cell 1: '-1' is not a whole number");
        assert_eq!(err(&good.replace("1:(1,0),", "1:(1,0),(2,0),")), "r.txt:6: timestep 1 lists 2 cells, agents=1");
        assert_eq!(
            err(&good.replace("solution=\n", "")),
            "r.txt:4: expected a 'key=value' header line ('solution=' before the timesteps), got '0:(0,0),'"
        );
        assert_eq!(err("agents=1\nstarts=(0,0),\ngoals=(1,0),\n"), "r.txt: no 'solution=' line");
        assert_eq!(err(&good.replace("starts=(0,0),\n", "")), "r.txt: no 'starts=' line");
        assert_eq!(
            err("agents=1\nstarts=(0,0),\ngoals=(1,0),\nsolution=\n"),
            "r.txt:4: the solution has no timesteps (expected at least '0:' with the starts)"
        );
    }
}
