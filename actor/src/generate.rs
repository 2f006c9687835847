//! `cpl-actor generate`: random instances written as MovingAI files.

use std::path::{Path, PathBuf};

use cpl_common::movingai::{map_text, scen_text};
use cpl_common::{Rng, WorldSpec};

use crate::instances::instance_name;

#[derive(Debug, thiserror::Error)]
pub enum GenerateError {
    #[error(transparent)]
    World(#[from] cpl_common::world::WorldError),
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
}

/// Writes `count` worlds of `spec` into `out` as `{agents}_{density}_{id}`
/// pairs. World `id` is drawn from `Rng::derive(seed, id)`, so any one of
/// them can be regenerated alone. Returns the map paths.
pub fn generate(spec: &WorldSpec, count: u64, seed: u64, out: &Path) -> Result<Vec<PathBuf>, GenerateError> {
    spec.validate()?;
    let write = |path: PathBuf, text: String| {
        std::fs::write(&path, text).map_err(|source| GenerateError::Write { path: path.clone(), source })?;
        Ok::<_, GenerateError>(path)
    };
    std::fs::create_dir_all(out).map_err(|source| GenerateError::Write { path: out.to_path_buf(), source })?;
    let mut maps = Vec::with_capacity(count as usize);
    for id in 0..count {
        let instance = spec.generate(&mut Rng::derive(seed, id))?;
        let name = instance_name(spec.agents, spec.density, id);
        let map_name = format!("{name}.map");
        write(out.join(format!("{name}.scen")), scen_text(&instance, &map_name))?;
        maps.push(write(out.join(&map_name), map_text(&instance.grid))?);
    }
    Ok(maps)
}
