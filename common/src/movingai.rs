//! The MovingAI benchmark formats: `.map` grids and `.scen` agent lists.
//!
//! A `.map` file is a header (`type octile`, `height H`, `width W`, in either
//! order, then `map`) and `H` rows of `W` characters: `.`, `G` and `S` are
//! passable; `@`, `O`, `T` and `W` are blocked. A `.scen` file is `version 1`
//! and one tab-separated row per agent: `bucket map width height start_x
//! start_y goal_x goal_y optimal_length`; the first `k` rows are the `k`
//! agents (agent 0 first), and each names the map it is for. `(0, 0)` is the
//! top-left cell and `x` is the column.
//!
//! Every refusal names the file, the line (1-based) and the problem.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::grid::{Cell, Grid};
use crate::world::{Instance, MAX_SIDE};

#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Parse { path: PathBuf, line: usize, message: String },
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
}

fn parse_err(path: &Path, line: usize, message: impl Into<String>) -> FormatError {
    FormatError::Parse { path: path.to_path_buf(), line, message: message.into() }
}

fn read(path: &Path) -> Result<String, FormatError> {
    std::fs::read_to_string(path).map_err(|source| FormatError::Io { path: path.to_path_buf(), source })
}

/// Reads a `.map` file.
pub fn read_map(path: &Path) -> Result<Grid, FormatError> {
    parse_map(&read(path)?, path)
}

/// Parses `.map` text; `path` is only used in errors.
pub fn parse_map(text: &str, path: &Path) -> Result<Grid, FormatError> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    let mut width = None;
    let mut height = None;
    let mut saw_type = false;
    let mut map_line = 0;
    for (n, line) in lines.by_ref() {
        let mut words = line.split_whitespace();
        match (words.next(), words.next(), words.next()) {
            (None, _, _) => continue,
            (Some("type"), Some("octile"), None) => saw_type = true,
            (Some("type"), Some(other), None) => {
                let message = format!("map type must be 'octile' (MovingAI grid maps), got '{other}'");
                return Err(parse_err(path, n, message));
            }
            (Some(key @ ("height" | "width")), Some(v), None) => {
                let v: u32 = v
                    .parse()
                    .ok()
                    .filter(|v| (1..=MAX_SIDE).contains(v))
                    .ok_or_else(|| parse_err(path, n, format!("{key} must be a whole number from 1 to {MAX_SIDE}, got '{v}'")))?;
                if key == "height" { height = Some(v) } else { width = Some(v) }
            }
            (Some("map"), None, _) => {
                map_line = n;
                break;
            }
            _ => {
                return Err(parse_err(
                    path,
                    n,
                    format!("expected a header line ('type octile', 'height H', 'width W' or 'map'), got '{line}'"),
                ));
            }
        }
    }
    if map_line == 0 {
        return Err(FormatError::File { path: path.to_path_buf(), message: "no 'map' line ends the header".into() });
    }
    let missing = |what: &str| parse_err(path, map_line, format!("header has no '{what}' line before 'map'"));
    if !saw_type {
        return Err(missing("type"));
    }
    let width = width.ok_or_else(|| missing("width"))?;
    let height = height.ok_or_else(|| missing("height"))?;
    let mut blocked = Vec::with_capacity(width as usize * height as usize);
    let mut rows = 0u32;
    let mut last = map_line;
    for (n, line) in lines {
        last = n;
        if rows == height {
            if line.trim().is_empty() {
                continue;
            }
            return Err(parse_err(path, n, format!("more than the {height} map rows the header announces")));
        }
        let len = line.chars().count();
        if len != width as usize {
            return Err(parse_err(path, n, format!("map row has {len} cells, the header says width {width}")));
        }
        for (col, ch) in line.chars().enumerate() {
            blocked.push(match ch {
                '.' | 'G' | 'S' => false,
                '@' | 'O' | 'T' | 'W' => true,
                other => {
                    return Err(parse_err(
                        path,
                        n,
                        format!("column {col}: '{other}' is not a map cell (passable: . G S; blocked: @ O T W)"),
                    ));
                }
            });
        }
        rows += 1;
    }
    if rows < height {
        return Err(parse_err(path, last, format!("the map has {rows} rows, the header says height {height}")));
    }
    Ok(Grid::new(width, height, blocked))
}

/// One row of a `.scen` file.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenEntry {
    pub bucket: u32,
    pub map: String,
    pub width: u32,
    pub height: u32,
    pub start: (u32, u32),
    pub goal: (u32, u32),
    pub optimal_length: f64,
    /// 1-based line in the file, for errors found later.
    pub line: usize,
}

/// Reads a `.scen` file.
pub fn read_scen(path: &Path) -> Result<Vec<ScenEntry>, FormatError> {
    parse_scen(&read(path)?, path)
}

/// Parses `.scen` text; `path` is only used in errors.
pub fn parse_scen(text: &str, path: &Path) -> Result<Vec<ScenEntry>, FormatError> {
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end_matches('\r')));
    match lines.by_ref().find(|(_, l)| !l.trim().is_empty()) {
        Some((_, l)) if matches!(l.split_whitespace().collect::<Vec<_>>()[..], ["version", "1"]) => {}
        Some((n, l)) => return Err(parse_err(path, n, format!("expected 'version 1', got '{l}'"))),
        None => return Err(FormatError::File { path: path.to_path_buf(), message: "empty scenario file".into() }),
    }
    const NAMES: [&str; 9] =
        ["bucket", "map", "width", "height", "start_x", "start_y", "goal_x", "goal_y", "optimal_length"];
    let mut entries = Vec::new();
    for (n, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = if line.contains('\t') {
            line.split('\t').map(str::trim).collect()
        } else {
            line.split_whitespace().collect()
        };
        if fields.len() != 9 {
            return Err(parse_err(
                path,
                n,
                format!("expected 9 fields ({}), found {}", NAMES.join(" "), fields.len()),
            ));
        }
        let int = |i: usize| -> Result<u32, FormatError> {
            fields[i].parse().map_err(|_| {
                parse_err(path, n, format!("field {} ({}): expected a whole number, got '{}'", i + 1, NAMES[i], fields[i]))
            })
        };
        let optimal_length: f64 = fields[8]
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite() && *v >= 0.0)
            .ok_or_else(|| parse_err(path, n, format!("field 9 (optimal_length): expected a non-negative number, got '{}'", fields[8])))?;
        entries.push(ScenEntry {
            bucket: int(0)?,
            map: fields[1].to_string(),
            width: int(2)?,
            height: int(3)?,
            start: (int(4)?, int(5)?),
            goal: (int(6)?, int(7)?),
            optimal_length,
            line: n,
        });
    }
    Ok(entries)
}

/// The instance of the first `agents` rows of a scenario on `grid` (all rows
/// if `agents` is `None`), refusing rows that do not fit the map, agents on
/// obstacles, shared starts or goals, and goals no free path leads to.
pub fn instance_from_scen(
    grid: &Grid,
    entries: &[ScenEntry],
    agents: Option<usize>,
    scen_path: &Path,
) -> Result<Instance, FormatError> {
    let k = agents.unwrap_or(entries.len());
    if k == 0 || k > entries.len() {
        return Err(FormatError::File {
            path: scen_path.to_path_buf(),
            message: format!("asked for {k} agents, the scenario has {} rows", entries.len()),
        });
    }
    let mut starts = Vec::with_capacity(k);
    let mut goals = Vec::with_capacity(k);
    let mut start_of: HashMap<Cell, usize> = HashMap::with_capacity(k);
    let mut goal_of: HashMap<Cell, usize> = HashMap::with_capacity(k);
    for e in &entries[..k] {
        let err = |m: String| parse_err(scen_path, e.line, m);
        if (e.width, e.height) != (grid.width(), grid.height()) {
            return Err(err(format!(
                "scenario is for a {}x{} map, the map is {}x{}",
                e.width,
                e.height,
                grid.width(),
                grid.height()
            )));
        }
        let cell = |what: &str, (x, y): (u32, u32), seen: &mut HashMap<Cell, usize>| {
            if x >= grid.width() || y >= grid.height() {
                return Err(err(format!("{what} ({x},{y}) is outside the {}x{} map", grid.width(), grid.height())));
            }
            let c = grid.cell(x, y);
            if grid.is_blocked(c) {
                return Err(err(format!("{what} ({x},{y}) is on an obstacle")));
            }
            if let Some(other) = seen.insert(c, e.line) {
                return Err(err(format!("{what} ({x},{y}) is also the {what} of line {other}")));
            }
            Ok(c)
        };
        starts.push(cell("start", e.start, &mut start_of)?);
        goals.push(cell("goal", e.goal, &mut goal_of)?);
    }
    // An agent walled off from its goal can never succeed; without this the
    // episode runs to the step cap and nothing says why.
    let (region, _) = grid.regions();
    for (i, e) in entries[..k].iter().enumerate() {
        if region[starts[i] as usize] != region[goals[i] as usize] {
            let ((sx, sy), (gx, gy)) = (e.start, e.goal);
            return Err(parse_err(
                scen_path,
                e.line,
                format!("agent {i} cannot reach its goal: no free path joins start ({sx},{sy}) to goal ({gx},{gy})"),
            ));
        }
    }
    Ok(Instance { grid: grid.clone(), starts, goals })
}

/// Checks that the first `k` rows name `map` (by file name: MovingAI rows
/// may carry a folder, as in `maps/arena.map`).
fn check_map_names(entries: &[ScenEntry], k: usize, map: &Path, scen_path: &Path) -> Result<(), FormatError> {
    let expected = map.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    for e in entries.iter().take(k) {
        let named = e.map.rsplit(['/', '\\']).next().unwrap_or_default();
        if named != expected {
            return Err(parse_err(
                scen_path,
                e.line,
                format!("the row names map '{}', but this scenario is paired with '{expected}'", e.map),
            ));
        }
    }
    Ok(())
}

/// Reads a map and the first `agents` rows of a scenario on it (all rows if
/// `agents` is `None`); those rows must name the map.
pub fn read_instance(map: &Path, scen: &Path, agents: Option<usize>) -> Result<Instance, FormatError> {
    let grid = read_map(map)?;
    let entries = read_scen(scen)?;
    check_map_names(&entries, agents.unwrap_or(entries.len()), map, scen)?;
    instance_from_scen(&grid, &entries, agents, scen)
}

/// `.map` text of `grid`.
pub fn map_text(grid: &Grid) -> String {
    let mut s = format!("type octile\nheight {}\nwidth {}\nmap\n", grid.height(), grid.width());
    for row in grid.blocked_mask().chunks(grid.width() as usize) {
        s.extend(row.iter().map(|&b| if b { '@' } else { '.' }));
        s.push('\n');
    }
    s
}

/// `.scen` text of `instance`, naming `map_name`, with each agent's
/// single-agent shortest-path length as `optimal_length`.
pub fn scen_text(instance: &Instance, map_name: &str) -> String {
    let g = &instance.grid;
    let mut s = String::from("version 1\n");
    for (&start, &goal) in instance.starts.iter().zip(&instance.goals) {
        let (sx, sy) = g.xy(start);
        let (gx, gy) = g.xy(goal);
        let d = g.distances(goal)[start as usize];
        let _ = writeln!(s, "0\t{map_name}\t{}\t{}\t{sx}\t{sy}\t{gx}\t{gy}\t{d}", g.width(), g.height());
    }
    s
}
