//! Finding benchmark instances on disk: pairs `{name}.map` + `{name}.scen`,
//! named `{agents}_{density}_{id}` as in the shared PICO set and as
//! `cpl-actor generate` writes them.

use std::path::{Path, PathBuf};

use cpl_common::Instance;
use cpl_common::movingai::{self, FormatError};

/// One instance pair on disk.
#[derive(Clone, Debug, PartialEq)]
pub struct InstanceFile {
    /// File stem shared by the map and the scenario.
    pub name: String,
    pub map: PathBuf,
    pub scen: PathBuf,
    /// Agents to use: the first `agents` scenario rows.
    pub agents: usize,
    /// Nominal obstacle density, from the name.
    pub density: f64,
    /// World number within its (agents, density) cell, from the name.
    pub id: u64,
}

impl InstanceFile {
    pub fn load(&self) -> Result<Instance, FormatError> {
        movingai::read_instance(&self.map, &self.scen, Some(self.agents))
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
    fn keeps(&self, f: &InstanceFile) -> bool {
        (self.agents.is_empty() || self.agents.contains(&f.agents))
            && (self.densities.is_empty() || self.densities.iter().any(|d| (d - f.density).abs() < 1e-9))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum InstanceError {
    #[error("instance directory {0} does not exist or is not a directory")]
    NoDir(PathBuf),
    #[error("cannot list {path}: {source}")]
    List { path: PathBuf, source: std::io::Error },
    #[error("{0}: instance names must look like {{agents}}_{{density}}_{{id}} (for example 8_0.1_3.map)")]
    Name(PathBuf),
    #[error("{map} has no scenario beside it (expected {scen})")]
    NoScen { map: PathBuf, scen: PathBuf },
    #[error("no instances in {dir} match {filter}")]
    NoneMatch { dir: PathBuf, filter: String },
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

/// Every instance in `dir` that `filter` keeps, sorted by agents, density, id.
pub fn discover(dir: &Path, filter: &Filter) -> Result<Vec<InstanceFile>, InstanceError> {
    if !dir.is_dir() {
        return Err(InstanceError::NoDir(dir.to_path_buf()));
    }
    let list_err = |source| InstanceError::List { path: dir.to_path_buf(), source };
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(list_err)? {
        let path = entry.map_err(list_err)?.path();
        if path.extension().and_then(|e| e.to_str()) != Some("map") {
            continue;
        }
        let Some(name) = path.file_stem().and_then(|s| s.to_str()).map(str::to_string) else {
            return Err(InstanceError::Name(path));
        };
        let Some((agents, density, id)) = parse_name(&name) else {
            return Err(InstanceError::Name(path));
        };
        let scen = path.with_extension("scen");
        if !scen.is_file() {
            return Err(InstanceError::NoScen { map: path, scen });
        }
        let file = InstanceFile { name, map: path, scen, agents, density, id };
        if filter.keeps(&file) {
            found.push(file);
        }
    }
    if found.is_empty() {
        let describe = |v: Vec<String>| if v.is_empty() { "any".to_string() } else { v.join(", ") };
        let filter = format!(
            "agents {} and density {}",
            describe(filter.agents.iter().map(|a| a.to_string()).collect()),
            describe(filter.densities.iter().map(|d| format!("{d:?}")).collect()),
        );
        return Err(InstanceError::NoneMatch { dir: dir.to_path_buf(), filter });
    }
    found.sort_by(|a, b| {
        (a.agents, a.density, a.id, &a.name).partial_cmp(&(b.agents, b.density, b.id, &b.name)).expect("densities are finite")
    });
    Ok(found)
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
