//! Summary tables: means per (agents, density) cell, laid out like Table II
//! of the CPL paper, optionally beside a reference solver's results, and
//! the list of instance files a run skipped as invalid.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use cpl_common::{EpisodeMetrics, MetricMeans};

use crate::eval::InstanceResult;
use crate::instances::InstanceError;

/// The files [`write_summaries`] may write (with the per-instance result
/// files, everything eval puts in its output folder).
pub const SUMMARY_FILES: [&str; 3] = ["summary.csv", "summary.md", "skipped.csv"];

/// One reference result (a row of a file like `pico-20x20-lacam.csv`).
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceRow {
    pub solved: bool,
    /// Present for solved instances; unsolved rows may leave it empty.
    pub makespan: Option<u32>,
}

/// A reference solver's results by instance name.
#[derive(Clone, Debug, Default)]
pub struct Reference {
    pub name: String,
    pub rows: HashMap<String, ReferenceRow>,
}

#[derive(Debug, thiserror::Error)]
pub enum SummaryError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}:{line}: {message}")]
    Parse { path: PathBuf, line: usize, message: String },
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
}

impl Reference {
    /// Reads a CSV with a header naming at least `instance`, `solved` and
    /// `makespan`.
    pub fn read(path: &Path) -> Result<Reference, SummaryError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SummaryError::Read { path: path.to_path_buf(), source })?;
        let err = |line: usize, message: String| SummaryError::Parse { path: path.to_path_buf(), line, message };
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
        let Some((_, header)) = lines.next() else {
            return Err(err(1, "empty file: expected a header with instance,solved,makespan".into()));
        };
        let cols: Vec<&str> = header.split(',').map(str::trim).collect();
        let col = |name: &str| {
            cols.iter().position(|c| *c == name).ok_or_else(|| err(1, format!("header has no '{name}' column")))
        };
        let (ci, cs, cm) = (col("instance")?, col("solved")?, col("makespan")?);
        let mut rows = HashMap::new();
        for (i, line) in lines {
            let n = i + 1;
            let f: Vec<&str> = line.split(',').map(str::trim).collect();
            if f.len() != cols.len() {
                return Err(err(n, format!("{} fields, the header has {}", f.len(), cols.len())));
            }
            let solved = match f[cs] {
                "1" => true,
                "0" => false,
                other => return Err(err(n, format!("solved must be 0 or 1, got '{other}'"))),
            };
            let makespan = match (f[cm], solved) {
                ("", false) => None,
                (v, _) => Some(v.parse().map_err(|_| {
                    err(n, format!("makespan must be a whole number (empty only when unsolved), got '{v}'"))
                })?),
            };
            if rows.insert(f[ci].to_string(), ReferenceRow { solved, makespan }).is_some() {
                return Err(err(n, format!("instance '{}' appears twice", f[ci])));
            }
        }
        let name = path.file_stem().and_then(|s| s.to_str()).unwrap_or("reference").to_string();
        Ok(Reference { name, rows })
    }
}

/// The means of one (agents, density) cell.
#[derive(Clone, Debug, PartialEq)]
pub struct CellSummary {
    pub agents: usize,
    pub density: f64,
    pub means: MetricMeans,
    /// Mean sum of costs (see [`crate::rollout::sum_of_costs`]).
    pub soc: f64,
    pub reference: Option<ReferenceSummary>,
}

/// How a cell compares with the reference.
#[derive(Clone, Debug, PartialEq)]
pub struct ReferenceSummary {
    /// Instances of the cell the reference has a row for.
    pub covered: usize,
    /// Reference success rate over those, in percent.
    pub sr: f64,
    /// Instances both solve.
    pub both_solved: usize,
    /// Mean of (our makespan - reference makespan) over those; `None` if
    /// there are none.
    pub ms_gap: Option<f64>,
}

/// Groups results into cells ordered by agents, then density.
pub fn summarize(results: &[InstanceResult], reference: Option<&Reference>) -> Vec<CellSummary> {
    let mut cells: BTreeMap<(usize, u64), Vec<&InstanceResult>> = BTreeMap::new();
    for r in results {
        // Densities are in [0, 1), so their bit patterns sort like the values.
        cells.entry((r.agents, r.density.to_bits())).or_default().push(r);
    }
    cells
        .into_iter()
        .map(|((agents, density), rs)| {
            let metrics: Vec<&EpisodeMetrics> = rs.iter().map(|r| &r.metrics).collect();
            let reference = reference.map(|reference| {
                let mut s = ReferenceSummary { covered: 0, sr: 0.0, both_solved: 0, ms_gap: None };
                let mut gap = 0.0;
                for r in &rs {
                    let Some(row) = reference.rows.get(&r.name) else { continue };
                    s.covered += 1;
                    s.sr += row.solved as u32 as f64;
                    if let (true, Some(ms)) = (row.solved && r.metrics.success, row.makespan) {
                        s.both_solved += 1;
                        gap += r.metrics.makespan as f64 - ms as f64;
                    }
                }
                if s.covered > 0 {
                    s.sr *= 100.0 / s.covered as f64;
                }
                if s.both_solved > 0 {
                    s.ms_gap = Some(gap / s.both_solved as f64);
                }
                s
            });
            let soc = rs.iter().map(|r| r.soc as f64).sum::<f64>() / rs.len() as f64;
            CellSummary { agents, density: f64::from_bits(density), means: MetricMeans::of(metrics), soc, reference }
        })
        .collect()
}

/// `summary.csv`: `agents,density,instances,CA,CO,SR,MS,CR,TM,SoC`, and with a
/// reference `ref_instances,ref_SR,both_solved,MS_gap`.
pub fn summary_csv(cells: &[CellSummary]) -> String {
    let with_ref = cells.iter().any(|c| c.reference.is_some());
    let mut s = String::from("agents,density,instances,CA,CO,SR,MS,CR,TM,SoC");
    if with_ref {
        s.push_str(",ref_instances,ref_SR,both_solved,MS_gap");
    }
    s.push('\n');
    for c in cells {
        let m = &c.means;
        let _ = write!(
            s,
            "{},{:?},{},{:.3},{:.3},{:.1},{:.2},{:.4},{:.1},{:.1}",
            c.agents, c.density, m.episodes, m.ca, m.co, m.sr, m.ms, m.cr, m.tm, c.soc
        );
        if let Some(r) = &c.reference {
            let gap = r.ms_gap.map(|g| format!("{g:.2}")).unwrap_or_default();
            let _ = write!(s, ",{},{:.1},{},{}", r.covered, r.sr, r.both_solved, gap);
        }
        s.push('\n');
    }
    s
}

/// `summary.md`: the per-cell table, then SR and MS pivoted into agents x
/// densities like Table II.
pub fn summary_markdown(title: &str, cells: &[CellSummary], reference: Option<&Reference>) -> String {
    let mut s = format!("# {title}\n\n");
    let ref_name = reference.map(|r| r.name.as_str()).unwrap_or("reference");
    s.push_str("| agents | density | instances | CA | CO | SR % | MS | CR | TM | SoC |");
    let with_ref = cells.iter().any(|c| c.reference.is_some());
    if with_ref {
        let _ = write!(s, " {ref_name} SR % | both solved | MS gap |");
    }
    s.push('\n');
    s.push_str("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    if with_ref {
        s.push_str("---:|---:|---:|");
    }
    s.push('\n');
    for c in cells {
        let m = &c.means;
        let _ = write!(
            s,
            "| {} | {:.0}% | {} | {:.1} | {:.1} | {:.0} | {:.1} | {:.2} | {:.0} | {:.0} |",
            c.agents,
            c.density * 100.0,
            m.episodes,
            m.ca,
            m.co,
            m.sr,
            m.ms,
            m.cr,
            m.tm,
            c.soc
        );
        if let Some(r) = &c.reference {
            let gap = r.ms_gap.map(|g| format!("{g:+.1}")).unwrap_or_else(|| "-".into());
            let _ = write!(s, " {:.0} | {} | {} |", r.sr, r.both_solved, gap);
        }
        s.push('\n');
    }
    let densities: Vec<u64> = {
        let mut d: Vec<u64> = cells.iter().map(|c| c.density.to_bits()).collect();
        d.sort();
        d.dedup();
        d
    };
    let mut agents: Vec<usize> = cells.iter().map(|c| c.agents).collect();
    agents.dedup();
    let header: Vec<String> = densities.iter().map(|&d| format!("{:.0}%", f64::from_bits(d) * 100.0)).collect();
    for (label, pick) in [("SR %", 0), ("MS", 1), ("SoC", 2)] {
        let _ = write!(s, "\n{label} by agents (rows) and obstacle density (columns):\n\n| agents | {} |\n|---:|", header.join(" | "));
        s.push_str(&"---:|".repeat(densities.len()));
        s.push('\n');
        for &a in &agents {
            let _ = write!(s, "| {a} |");
            for &d in &densities {
                match cells.iter().find(|c| c.agents == a && c.density.to_bits() == d) {
                    Some(c) if pick == 0 => {
                        let _ = write!(s, " {:.0} |", c.means.sr);
                    }
                    Some(c) if pick == 1 => {
                        let _ = write!(s, " {:.1} |", c.means.ms);
                    }
                    Some(c) => {
                        let _ = write!(s, " {:.0} |", c.soc);
                    }
                    None => s.push_str(" - |"),
                }
            }
            s.push('\n');
        }
    }
    s.push_str(LEGEND);
    if with_ref {
        let _ = write!(
            s,
            "- {ref_name} SR %: the reference's success rate on the instances of the cell it has results for.\n\
             - both solved: instances solved by the policy and by {ref_name}.\n\
             - MS gap: the policy's makespan minus {ref_name}'s, averaged over the instances both solve.\n"
        );
    }
    s
}

/// What the columns mean, as the CPL paper's Table II defines them; means
/// are per episode (one episode per instance).
const LEGEND: &str = "\nColumns (means over the cell's instances):\n\n\
- CA: collisions with agents, the moves another agent stopped (one per agent and step).\n\
- CO: collisions with obstacles, moves tried into an obstacle or off the map.\n\
- SR %: success rate, the share of instances in which every agent stood on its goal before the step cap.\n\
- MS: makespan, the steps until success (the step cap when unsolved).\n\
- CR: collision rate, CA / MS of each instance.\n\
- TM: total moves, the moves (not time) the agents made, stays excluded.\n\
- SoC: sum of costs, per agent the timestep from which it stays on its goal (the step cap when it ends off it), summed.\n";

/// The `summary.md` section on skipped files.
fn skipped_markdown(skipped: &[InstanceError]) -> String {
    if skipped.is_empty() {
        return "\nSkipped invalid files (--skip-invalid): none.\n".to_string();
    }
    let mut s = format!("\nSkipped invalid files (--skip-invalid), {}, also in skipped.csv:\n\n", skipped.len());
    for e in skipped {
        let _ = writeln!(s, "- {e}");
    }
    s
}

/// `skipped.csv`: `file,problem`, one row per skipped file.
pub fn skipped_csv(skipped: &[InstanceError]) -> String {
    let quote = |v: &str| format!("\"{}\"", v.replace('"', "\"\""));
    let mut s = String::from("file,problem\n");
    for e in skipped {
        let file = e.file().map(|p| p.display().to_string()).unwrap_or_default();
        let _ = writeln!(s, "{},{}", quote(&file), quote(&e.to_string()));
    }
    s
}

/// Writes `summary.csv` and `summary.md` into `out`, and with `skipped`
/// (a run that skips invalid files) `skipped.csv`, listing those files in
/// `summary.md` too.
pub fn write_summaries(
    out: &Path,
    title: &str,
    cells: &[CellSummary],
    reference: Option<&Reference>,
    skipped: Option<&[InstanceError]>,
) -> Result<(), SummaryError> {
    let mut md = summary_markdown(title, cells, reference);
    let mut files = vec![("summary.csv", summary_csv(cells))];
    if let Some(skipped) = skipped {
        md.push_str(&skipped_markdown(skipped));
        files.push(("skipped.csv", skipped_csv(skipped)));
    }
    files.push(("summary.md", md));
    for (name, text) in files {
        let path = out.join(name);
        std::fs::write(&path, text).map_err(|source| SummaryError::Write { path, source })?;
    }
    Ok(())
}
