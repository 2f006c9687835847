//! Reading a config: the file, then each `--set section.key=value` in
//! order, validated once all are in.

use std::path::Path;

use serde::Deserialize;

use super::{ConfigError, TrainConfig};

impl TrainConfig {
    pub fn load(path: &Path) -> Result<TrainConfig, ConfigError> {
        TrainConfig::load_with(Some(path), &[])
    }

    /// The config of `path` (the defaults without one), then each of `sets`
    /// (`section.key=value`, the value in TOML, or a bare string) applied
    /// in order, validated once all are in.
    pub fn load_with(path: Option<&Path>, sets: &[String]) -> Result<TrainConfig, ConfigError> {
        let table = match path {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
                table_of(path, &text)?
            }
            None => toml::Table::new(),
        };
        with_sets(table, sets)
    }

    /// What `train` and `serve` run without `--config`: the shipped 8-agent
    /// recipe ([`BUILT_IN`], configs/cpl-8.toml) with [`BUILT_IN_SETS`]
    /// (14 minutes, a shorter stage 1), then each of `sets`. It ends with an 8-agent team
    /// network (docs/learning.md, "The main command"); `--resume` with a
    /// larger `run.time_limit_secs` goes on with the full curriculum.
    pub fn built_in_with(sets: &[String]) -> Result<TrainConfig, ConfigError> {
        let table = table_of(Path::new(BUILT_IN_NAME), BUILT_IN)?;
        let sets: Vec<String> = BUILT_IN_SETS.iter().map(|s| s.to_string()).chain(sets.iter().cloned()).collect();
        with_sets(table, &sets)
    }
}

/// The recipe `train` runs without `--config`.
pub const BUILT_IN: &str = include_str!("../../../configs/cpl-8.toml");
/// Where [`BUILT_IN`] comes from, for its errors and the banner.
pub const BUILT_IN_NAME: &str = "configs/cpl-8.toml (built in)";
/// What the main command changes in [`BUILT_IN`]: a quarter-hour job into
/// the folder README names, with the end-of-run evaluation on 100 worlds.
/// Stage 1 runs 1,000 episodes instead of 1,500, so stage 2 gets the
/// minutes: measured here beside another run, the greedy 8-agent
/// evaluation at the end solved 53 % (1,000) against 46 % (1,500), and 62 %
/// (1,000) alone; docs/learning.md, "The main command".
pub const BUILT_IN_SETS: [&str; 4] = [
    "run.time_limit_secs=840",
    "run.out_dir=runs/default",
    "run.final_eval_worlds=25",
    "curriculum.stage1_episodes=1000",
];

/// The table of the config text `text` read from `path`, checked to be a
/// config (unknown keys and wrong types name the file).
fn table_of(path: &Path, text: &str) -> Result<toml::Table, ConfigError> {
    let parse = |message: String| ConfigError::Parse { path: path.to_path_buf(), message };
    let table: toml::Table = toml::from_str(text).map_err(|e| parse(e.to_string()))?;
    TrainConfig::deserialize(table.clone()).map_err(|e| parse(e.to_string()))?;
    Ok(table)
}

/// `table` with each of `sets` applied in order, validated once all are in.
fn with_sets(mut table: toml::Table, sets: &[String]) -> Result<TrainConfig, ConfigError> {
    for arg in sets {
        let set = |message: String| ConfigError::Set { arg: arg.clone(), message };
        let (key, raw) = arg.split_once('=').ok_or_else(|| set("expected section.key=value".into()))?;
        let (section, field) = key
            .trim()
            .split_once('.')
            .filter(|(s, f)| !s.is_empty() && !f.is_empty() && !f.contains('.'))
            .ok_or_else(|| set(format!("'{key}' is not section.key (e.g. train.n_step)")))?;
        let raw = raw.trim();
        let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(raw.to_string()));
        let entry = table.entry(section.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        let toml::Value::Table(section_table) = entry else {
            return Err(set(format!("'{section}' is not a section")));
        };
        section_table.insert(field.to_string(), value);
        TrainConfig::deserialize(table.clone()).map_err(|e| set(e.to_string().trim().to_string()))?;
    }
    let cfg = TrainConfig::deserialize(table).map_err(|e| ConfigError::Invalid(e.to_string()))?;
    cfg.validate()?;
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use cpl_common::VertexRule;

    use super::*;
    use crate::config::CurriculumConfig;

    #[test]
    fn set_overrides_apply_in_order_and_name_the_one_that_is_wrong() {
        let d = std::env::temp_dir().join(format!("cpl-config-set-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let file = d.join("c.toml");
        std::fs::write(&file, "[env]\nagents = 4\n[train]\nn_step = 2\n").unwrap();
        let sets = |s: &[&str]| s.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let cfg = TrainConfig::load_with(
            Some(&file),
            &sets(&["train.n_step=3", "env.density_max = 0.25", "run.out_dir=/tmp/x y", "train.n_step=4"]),
        )
        .unwrap();
        assert_eq!((cfg.env.agents, cfg.train.n_step, cfg.env.density_max), (4, 4, 0.25), "the last --set wins");
        assert_eq!(cfg.run.out_dir, PathBuf::from("/tmp/x y"), "a bare string");
        let none = TrainConfig::load_with(None, &sets(&["curriculum.last_stage=1"])).unwrap();
        assert_eq!(none, TrainConfig { curriculum: CurriculumConfig { last_stage: 1, ..Default::default() }, ..Default::default() });
        let err = |s: &[&str]| TrainConfig::load_with(Some(&file), &sets(s)).unwrap_err().to_string();
        let e = err(&["train.n_step=3", "train.nstep=3"]);
        assert!(e.starts_with("--set train.nstep=3: ") && e.contains("unknown field `nstep`"), "{e}");
        let e = err(&["train.n_step=many"]);
        assert!(e.starts_with("--set train.n_step=many: ") && e.contains("many"), "{e}");
        assert!(err(&["n_step=3"]).contains("'n_step' is not section.key"));
        assert!(err(&["train.n_step"]).contains("expected section.key=value"));
        assert!(err(&["env.agents.x=1"]).contains("is not section.key"));
        // Validation sees the result: n_step above the counted steps.
        assert!(err(&["train.n_step=99"]).contains("train.n_step = 99: expected 1 to 8"));
        assert!(err(&["train.progress_reward=-0.1"]).contains("train.progress_reward = -0.1: expected 0 or more"));
        assert!(err(&["train.progress_reward=nan"]).contains("train.progress_reward = NaN: expected 0 or more"));
        assert!(err(&["train.blocking_penalty=-1"]).contains("train.blocking_penalty = -1: expected 0 or more"));
        let e = err(&["env.vertex_rule=first"]);
        assert!(e.starts_with("--set env.vertex_rule=first: ") && e.contains("`lowest-index`"), "{e}");
        let first = TrainConfig::load_with(Some(&file), &sets(&["env.vertex_rule=lowest-index"])).unwrap();
        assert_eq!(first.run_spec().vertex_rule, VertexRule::LowestIndex, "the actors are told");
        assert!(err(&["train.explore_guide=1.5"]).contains("train.explore_guide = 1.5: expected [0, 1]"));
        let guided = TrainConfig::load_with(Some(&file), &sets(&["train.explore_guide=0.5"])).unwrap();
        assert_eq!(guided.run_spec().explore_guide, 0.5, "the actors are told");
        assert!(err(&["train.yield_radius=6"]).contains("train.yield_radius = 6: expected 1 to 5"));
        let yielding = TrainConfig::load_with(Some(&file), &sets(&["train.yield_after=4", "train.yield_radius=5"])).unwrap();
        let spec = yielding.run_spec();
        assert_eq!((spec.yield_after, spec.yield_radius), (4, 5), "the actors are told");
        std::fs::write(&file, "[env]\nagnets = 4\n").unwrap();
        let e = err(&["train.n_step=3"]);
        assert!(e.contains("c.toml") && e.contains("agnets"), "a bad file is the file's error: {e}");
    }

    /// The main command's recipe is configs/cpl-8.toml, the shipped one,
    /// with only the time limit, the folder, the end-of-run evaluation and
    /// stage 1's length changed, and `--set` still applies on top of it.
    #[test]
    fn the_built_in_recipe_is_the_shipped_one_for_a_quarter_hour() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/cpl-8.toml");
        let mut shipped = TrainConfig::load(&file).unwrap();
        let built_in = TrainConfig::built_in_with(&[]).unwrap();
        assert_eq!(built_in.run.time_limit_secs, 840);
        assert_eq!(built_in.run.out_dir, PathBuf::from("runs/default"));
        assert_eq!(built_in.run.final_eval_worlds, 25);
        assert_eq!(built_in.curriculum.stage1_episodes, 1000);
        shipped.run = built_in.run.clone();
        shipped.curriculum.stage1_episodes = 1000;
        assert_eq!(built_in, shipped);
        let longer = TrainConfig::built_in_with(&["run.time_limit_secs=21600".into()]).unwrap();
        assert_eq!(longer.run.time_limit_secs, 21600, "--set applies after the built-in changes");
    }
}
