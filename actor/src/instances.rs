//! Finding benchmark instances on disk: pairs `{name}.map` + `{name}.scen`,
//! named `{agents}_{density}_{id}` as in the shared PICO set and as
//! `cpl-actor generate` writes them.
//!
//! The name is a promise about the files, and loading holds it to it: the
//! scenario has exactly `agents` rows, and the map's obstacle fraction is
//! close to `density` ([`density_tolerance`]). Every problem found is kept,
//! so one run can name every bad file in a folder, not just the first.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use cpl_common::Instance;
use cpl_common::movingai::{self, FormatError};
use rayon::prelude::*;

/// One instance pair on disk.
#[derive(Clone, Debug, PartialEq)]
pub struct InstanceFile {
    /// File stem shared by the map and the scenario.
    pub name: String,
    pub map: PathBuf,
    pub scen: PathBuf,
    /// Agents, from the name: the scenario must have this many rows.
    pub agents: usize,
    /// Nominal obstacle density, from the name.
    pub density: f64,
    /// World number within its (agents, density) cell, from the name.
    pub id: u64,
}

/// How far a map's obstacle fraction may be from the density in its name.
///
/// Measured on the shared PICO set (1,600 maps of 400 cells): the largest
/// gaps are 0.095 for maps named 0.2 (118 of 400 cells blocked), 0.085 for
/// 0.3, 0.055 for 0.1, and 0.02 for 0.0 (PICO's empty maps hold up to 8
/// obstacles); hence a floor of 0.1. `cpl-actor generate` blocks each cell
/// with probability `density`, so on small maps the fraction spreads by
/// `sqrt(d (1 - d) / cells)`; five of those keep a false refusal below one
/// in a million maps. On 20x20 this still refuses a 10 % map named 0.3.
pub fn density_tolerance(named: f64, cells: usize) -> f64 {
    let spread = (named * (1.0 - named) / cells.max(1) as f64).sqrt();
    (5.0 * spread).max(0.1)
}

impl InstanceFile {
    /// Reads the pair and checks it against its name.
    pub fn load(&self) -> Result<Instance, InstanceError> {
        let instance = movingai::read_instance(&self.map, &self.scen, None)?;
        if instance.num_agents() != self.agents {
            return Err(InstanceError::AgentCount {
                scen: self.scen.clone(),
                named: self.agents,
                rows: instance.num_agents(),
            });
        }
        let grid = &instance.grid;
        let tolerance = density_tolerance(self.density, grid.num_cells());
        if (grid.density() - self.density).abs() > tolerance {
            return Err(InstanceError::Density {
                map: self.map.clone(),
                named: self.density,
                obstacles: grid.obstacle_count(),
                cells: grid.num_cells(),
                actual: grid.density(),
                tolerance,
            });
        }
        Ok(instance)
    }
}

/// Which instances to take.
#[derive(Clone, Debug, Default)]
pub struct Filter {
    /// Agent counts to keep; empty keeps all.
    pub agents: Vec<usize>,
    /// Densities to keep; empty keeps all.
    pub densities: Vec<f64>,
}

impl Filter {
    fn keeps(&self, agents: usize, density: f64) -> bool {
        (self.agents.is_empty() || self.agents.contains(&agents))
            && (self.densities.is_empty() || self.densities.iter().any(|d| (d - density).abs() < 1e-9))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum InstanceError {
    #[error("instance directory {0} does not exist or is not a directory")]
    NoDir(PathBuf),
    #[error("cannot list {path}: {source}")]
    List { path: PathBuf, source: std::io::Error },
    #[error("folder {0} holds no .scen files (instances are {{agents}}_{{density}}_{{id}}.map/.scen pairs)")]
    Empty(PathBuf),
    #[error("{0}: instance names must look like {{agents}}_{{density}}_{{id}} (for example 8_0.1_3.map)")]
    Name(PathBuf),
    #[error("{map} has no scenario beside it (expected {scen})")]
    NoScen { map: PathBuf, scen: PathBuf },
    #[error("{scen} has no map beside it (expected {map})")]
    NoMap { scen: PathBuf, map: PathBuf },
    #[error("no instances in {dir} match {filter}")]
    NoneMatch { dir: PathBuf, filter: String },
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("{scen}: the name says {named} agents, the scenario has {rows} rows")]
    AgentCount { scen: PathBuf, named: usize, rows: usize },
    #[error(
        "{map}: the name says obstacle density {named:?}, the map has {obstacles} obstacles in {cells} cells \
         ({actual:.3}), more than {tolerance:.3} away"
    )]
    Density { map: PathBuf, named: f64, obstacles: usize, cells: usize, actual: f64, tolerance: f64 },
    #[error(
        "{} invalid instance file(s); nothing was evaluated (fix or remove them, or pass --skip-invalid to \
         evaluate the rest):{}",
        .0.len(),
        list(.0)
    )]
    Invalid(Vec<InstanceError>),
    #[error("every selected instance in {dir} is invalid, nothing is left to evaluate:{}", list(.invalid))]
    AllInvalid { dir: PathBuf, invalid: Vec<InstanceError> },
}

fn list(errors: &[InstanceError]) -> String {
    errors.iter().map(|e| format!("\n  {e}")).collect()
}

impl InstanceError {
    /// The file the problem is in, for errors about one file.
    pub fn file(&self) -> Option<&Path> {
        match self {
            InstanceError::Name(p) | InstanceError::NoScen { map: p, .. } | InstanceError::NoMap { scen: p, .. } => {
                Some(p)
            }
            InstanceError::AgentCount { scen: p, .. } | InstanceError::Density { map: p, .. } => Some(p),
            InstanceError::Format(
                FormatError::Io { path, .. } | FormatError::Parse { path, .. } | FormatError::File { path, .. },
            ) => Some(path),
            _ => None,
        }
    }
}

/// Parses `{agents}_{density}_{id}`.
pub fn parse_name(name: &str) -> Option<(usize, f64, u64)> {
    let mut parts = name.split('_');
    let agents = parts.next()?.parse().ok().filter(|&a: &usize| a > 0)?;
    let density = parts.next()?.parse().ok().filter(|d: &f64| (0.0..1.0).contains(d))?;
    let id = parts.next()?.parse().ok()?;
    parts.next().is_none().then_some((agents, density, id))
}

/// The `{agents}_{density}_{id}` stem; densities print as `0.0`, `0.1`, `0.25`.
pub fn instance_name(agents: usize, density: f64, id: u64) -> String {
    format!("{agents}_{density:?}_{id}")
}

/// What a folder holds: the pairs `filter` keeps, and every file that
/// cannot be one (a bad name, a map or scenario without its partner).
#[derive(Debug, Default)]
pub struct Discovery {
    /// Sorted by agents, density, id.
    pub files: Vec<InstanceFile>,
    pub invalid: Vec<InstanceError>,
}

/// Every instance pair in `dir` that `filter` keeps, and the files that
/// are not pairs. Fails only when there is nothing to report on: no such
/// folder, no instance files at all, or none the filter keeps.
pub fn discover_all(dir: &Path, filter: &Filter) -> Result<Discovery, InstanceError> {
    if !dir.is_dir() {
        return Err(InstanceError::NoDir(dir.to_path_buf()));
    }
    let list_err = |source| InstanceError::List { path: dir.to_path_buf(), source };
    // Name -> (has .map, has .scen), in name order so reports are stable.
    let mut stems: BTreeMap<String, (bool, bool)> = BTreeMap::new();
    let mut found = Discovery::default();
    for entry in std::fs::read_dir(dir).map_err(list_err)? {
        let path = entry.map_err(list_err)?.path();
        let kind = path.extension().and_then(|e| e.to_str());
        if !matches!(kind, Some("map" | "scen")) {
            continue;
        }
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else {
            found.invalid.push(InstanceError::Name(path));
            continue;
        };
        let slot = stems.entry(stem.to_string()).or_default();
        if kind == Some("map") { slot.0 = true } else { slot.1 = true }
    }
    if stems.is_empty() && found.invalid.is_empty() {
        return Err(InstanceError::Empty(dir.to_path_buf()));
    }
    for (name, (has_map, has_scen)) in stems {
        let (map, scen) = (dir.join(format!("{name}.map")), dir.join(format!("{name}.scen")));
        let Some((agents, density, id)) = parse_name(&name) else {
            found.invalid.push(InstanceError::Name(if has_map { map } else { scen }));
            continue;
        };
        if !filter.keeps(agents, density) {
            continue;
        }
        match (has_map, has_scen) {
            (true, true) => found.files.push(InstanceFile { name, map, scen, agents, density, id }),
            (true, false) => found.invalid.push(InstanceError::NoScen { map, scen }),
            _ => found.invalid.push(InstanceError::NoMap { scen, map }),
        }
    }
    if found.files.is_empty() && found.invalid.is_empty() {
        let describe = |v: Vec<String>| if v.is_empty() { "any".to_string() } else { v.join(", ") };
        let filter = format!(
            "agents {} and density {}",
            describe(filter.agents.iter().map(|a| a.to_string()).collect()),
            describe(filter.densities.iter().map(|d| format!("{d:?}")).collect()),
        );
        return Err(InstanceError::NoneMatch { dir: dir.to_path_buf(), filter });
    }
    found.files.sort_by(|a, b| {
        let key = |f: &InstanceFile| (f.agents, f.density.to_bits(), f.id);
        // Densities are in [0, 1), so their bit patterns sort like the values.
        key(a).cmp(&key(b)).then_with(|| a.name.cmp(&b.name))
    });
    Ok(found)
}

/// Every instance pair in `dir` that `filter` keeps, sorted by agents,
/// density, id; any file that is not part of a pair is an error.
pub fn discover(dir: &Path, filter: &Filter) -> Result<Vec<InstanceFile>, InstanceError> {
    let found = discover_all(dir, filter)?;
    if !found.invalid.is_empty() {
        return Err(InstanceError::Invalid(found.invalid));
    }
    Ok(found.files)
}

/// An instance read from its files.
#[derive(Clone, Debug)]
pub struct LoadedInstance {
    pub file: InstanceFile,
    pub instance: Instance,
}

/// Loads every file (in parallel); returns those that load, in order, and
/// the problems of those that do not.
pub fn load_all(files: &[InstanceFile]) -> (Vec<LoadedInstance>, Vec<InstanceError>) {
    let loads: Vec<_> = files.par_iter().map(|f| f.load().map(|instance| (f, instance))).collect();
    let mut loaded = Vec::with_capacity(loads.len());
    let mut invalid = Vec::new();
    for l in loads {
        match l {
            Ok((file, instance)) => loaded.push(LoadedInstance { file: file.clone(), instance }),
            Err(e) => invalid.push(e),
        }
    }
    (loaded, invalid)
}

/// What [`select`] found.
#[derive(Debug)]
pub struct Selection {
    pub instances: Vec<LoadedInstance>,
    /// Skipped files, each with its problem.
    pub invalid: Vec<InstanceError>,
}

/// The instances to evaluate in `dir`: those `filter` keeps that load. Any
/// invalid file is an error that names them all, unless `skip_invalid`,
/// which returns them beside the valid instances.
pub fn select(dir: &Path, filter: &Filter, skip_invalid: bool) -> Result<Selection, InstanceError> {
    let Discovery { files, mut invalid } = discover_all(dir, filter)?;
    let (instances, unloadable) = load_all(&files);
    invalid.extend(unloadable);
    if !invalid.is_empty() && !skip_invalid {
        return Err(InstanceError::Invalid(invalid));
    }
    if instances.is_empty() {
        return Err(InstanceError::AllInvalid { dir: dir.to_path_buf(), invalid });
    }
    Ok(Selection { instances, invalid })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names() {
        assert_eq!(parse_name("8_0.1_3"), Some((8, 0.1, 3)));
        assert_eq!(parse_name("64_0.0_99"), Some((64, 0.0, 99)));
        assert_eq!(parse_name("8_0.1"), None);
        assert_eq!(parse_name("8_1.5_3"), None);
        assert_eq!(parse_name("0_0.1_3"), None);
        assert_eq!(parse_name("8_0.1_3_x"), None);
        assert_eq!(parse_name("random-32-32-10"), None);
        assert_eq!(instance_name(8, 0.0, 4), "8_0.0_4");
        assert_eq!(instance_name(16, 0.3, 12), "16_0.3_12");
    }
}
