//! `cpl-actor eval`: runs a policy on benchmark instances, in parallel over
//! instances, and writes one result file per instance.

use std::path::{Path, PathBuf};
use std::time::Instant;

use cpl_common::EpisodeMetrics;
use cpl_common::movingai::FormatError;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use crate::instances::InstanceFile;
use crate::policy::{LearnedError, PolicySpec};
use crate::result::{ResultHeader, result_text};
use crate::rollout::rollout;

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub policy: PolicySpec,
    /// Step cap per episode (256 in the paper).
    pub max_steps: u32,
    /// Base seed of the policies' randomness; each instance derives its own
    /// from this and its name, so a result does not depend on the filter.
    pub seed: u64,
    /// Exploration rate of a learned policy during evaluation (0: greedy).
    pub epsilon: f64,
    /// Show a progress bar on standard error.
    pub progress: bool,
}

/// One evaluated instance.
#[derive(Clone, Debug, PartialEq)]
pub struct InstanceResult {
    pub name: String,
    pub agents: usize,
    pub density: f64,
    pub metrics: EpisodeMetrics,
    pub soc: u64,
    pub result_file: PathBuf,
}

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: std::io::Error },
    #[error("policy {policy}: {message}")]
    Policy { policy: String, message: String },
    #[error("policy {policy} drives teams of at most {max} agents; {instance} has {agents}")]
    TeamTooLarge { policy: String, max: usize, instance: String, agents: usize },
}

/// The per-instance seed: `seed` mixed with an FNV-1a hash of the name.
pub fn instance_seed(seed: u64, name: &str) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for b in name.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3);
    }
    h ^ seed.rotate_left(17)
}

/// Evaluates `files` and writes `{name}.txt` for each into `out`. Every
/// instance is read and checked before the first one runs, so a malformed
/// file stops the run before any work is spent.
pub fn evaluate(files: &[InstanceFile], opts: &EvalOptions, out: &Path) -> Result<Vec<InstanceResult>, EvalError> {
    let instances = files.par_iter().map(|f| f.load()).collect::<Result<Vec<_>, _>>()?;
    let policy_err = |e: &LearnedError| EvalError::Policy { policy: opts.policy.to_string(), message: e.to_string() };
    // Build one policy up front, so a bad checkpoint or a team too large for
    // it is reported before any work is spent.
    let probe = opts.policy.build(opts.epsilon).map_err(|e| policy_err(&e))?;
    if let Some(max) = probe.max_agents()
        && let Some(f) = files.iter().find(|f| f.agents > max) {
            return Err(EvalError::TeamTooLarge {
                policy: opts.policy.to_string(),
                max,
                instance: f.name.clone(),
                agents: f.agents,
            });
        }
    drop(probe);
    std::fs::create_dir_all(out).map_err(|source| EvalError::Write { path: out.to_path_buf(), source })?;
    let bar = if opts.progress { ProgressBar::new(files.len() as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} ({eta} left)")
            .expect("static template"),
    );
    bar.set_prefix(format!("eval {}", opts.policy));
    let solver = opts.policy.to_string();
    let results = files
        .par_iter()
        .zip(&instances)
        .map_init(
            || opts.policy.build(opts.epsilon),
            |policy, (file, instance)| {
                let policy = policy.as_mut().map_err(|e| policy_err(e))?;
                let seed = instance_seed(opts.seed, &file.name);
                let started = Instant::now();
                let r = rollout(instance, policy.as_mut(), opts.max_steps, seed);
                let comp_time_ms = started.elapsed().as_secs_f64() * 1e3;
                let map_file = file.map.file_name().and_then(|n| n.to_str()).unwrap_or("");
                let header = ResultHeader { map_file, solver: &solver, comp_time_ms, seed };
                let path = out.join(format!("{}.txt", file.name));
                std::fs::write(&path, result_text(&instance.grid, &header, &r))
                    .map_err(|source| EvalError::Write { path: path.clone(), source })?;
                bar.inc(1);
                Ok(InstanceResult {
                    name: file.name.clone(),
                    agents: file.agents,
                    density: file.density,
                    metrics: r.metrics,
                    soc: r.soc,
                    result_file: path,
                })
            },
        )
        .collect::<Result<Vec<_>, EvalError>>();
    bar.finish_and_clear();
    results
}
