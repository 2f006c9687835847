//! `cpl-actor eval`: runs a policy on benchmark instances, in parallel over
//! instances, and writes one result file per instance into an output folder
//! that holds no earlier results (or whose earlier results it clears first).

use std::path::{Path, PathBuf};
use std::time::Instant;

use cpl_common::{EpisodeMetrics, VertexRule};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use crate::instances::{InstanceError, InstanceFile, LoadedInstance, load_all, parse_name};
use crate::policy::{LearnedError, LearnedOptions, PolicySpec};
use crate::result::{ResultHeader, result_text};
use crate::rollout::rollout;
use crate::summary::SUMMARY_FILES;

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub policy: PolicySpec,
    /// Step cap per episode (256 in the paper).
    pub max_steps: u32,
    /// Base seed of the policies' randomness; each instance derives its own
    /// from this and its name, so a result does not depend on the filter.
    pub seed: u64,
    /// How a learned policy acts (greedy by default).
    pub learned: LearnedOptions,
    /// Show a progress bar on standard error.
    pub progress: bool,
    /// How the environment settles vertex conflicts (the default: all
    /// claimants stay).
    pub vertex_rule: VertexRule,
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
    Instances(#[from] InstanceError),
    #[error(
        "output folder {dir} already holds results of an earlier eval ({count} files, {example} among them); \
         pass --overwrite to replace them, or choose another folder"
    )]
    OutputInUse { dir: PathBuf, count: usize, example: String },
    #[error("cannot list {path}: {source}")]
    List { path: PathBuf, source: std::io::Error },
    #[error("cannot remove the old result {path}: {source}")]
    Remove { path: PathBuf, source: std::io::Error },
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

/// Whether `path` is a file eval writes: a summary, or `{name}.txt` for an
/// instance name.
pub fn is_eval_output(path: &Path) -> bool {
    let Some(file) = path.file_name().and_then(|n| n.to_str()) else { return false };
    SUMMARY_FILES.contains(&file) || file.strip_suffix(".txt").is_some_and(|stem| parse_name(stem).is_some())
}

/// Makes `out` ready for a run: creates it, and refuses it if an earlier
/// eval left results there, unless `overwrite`, which removes those (and
/// only those: other files stay).
pub fn prepare_output(out: &Path, overwrite: bool) -> Result<(), EvalError> {
    if out.is_dir() {
        let list_err = |source| EvalError::List { path: out.to_path_buf(), source };
        let mut old = Vec::new();
        for entry in std::fs::read_dir(out).map_err(list_err)? {
            let path = entry.map_err(list_err)?.path();
            if path.is_file() && is_eval_output(&path) {
                old.push(path);
            }
        }
        old.sort();
        if let Some(first) = old.first()
            && !overwrite
        {
            let example = first.file_name().unwrap_or_default().to_string_lossy().into_owned();
            return Err(EvalError::OutputInUse { dir: out.to_path_buf(), count: old.len(), example });
        }
        for path in old {
            std::fs::remove_file(&path).map_err(|source| EvalError::Remove { path, source })?;
        }
    }
    std::fs::create_dir_all(out).map_err(|source| EvalError::Write { path: out.to_path_buf(), source })
}

/// Evaluates `files` and writes `{name}.txt` for each into `out`. Every
/// instance is read and checked before the first one runs, so malformed
/// files stop the run before any work is spent, and the error names them
/// all.
pub fn evaluate(files: &[InstanceFile], opts: &EvalOptions, out: &Path) -> Result<Vec<InstanceResult>, EvalError> {
    let (instances, invalid) = load_all(files);
    if !invalid.is_empty() {
        return Err(InstanceError::Invalid(invalid).into());
    }
    check_policy(&instances, opts)?;
    std::fs::create_dir_all(out).map_err(|source| EvalError::Write { path: out.to_path_buf(), source })?;
    run(&instances, opts, out)
}

/// What `cpl-actor eval` does: evaluates instances already read into an
/// output folder that [`prepare_output`] readies, once the policy is known
/// to load (so a bad checkpoint clears no old results).
pub fn evaluate_into_fresh(
    instances: &[LoadedInstance],
    opts: &EvalOptions,
    out: &Path,
    overwrite: bool,
) -> Result<Vec<InstanceResult>, EvalError> {
    check_policy(instances, opts)?;
    prepare_output(out, overwrite)?;
    run(instances, opts, out)
}

fn policy_err(opts: &EvalOptions, e: &LearnedError) -> EvalError {
    EvalError::Policy { policy: opts.policy.to_string(), message: e.to_string() }
}

/// Builds one policy up front, so a bad checkpoint or a team too large for
/// it is reported before any work is spent.
fn check_policy(instances: &[LoadedInstance], opts: &EvalOptions) -> Result<(), EvalError> {
    let probe = opts.policy.build(opts.learned).map_err(|e| policy_err(opts, &e))?;
    if let Some(max) = probe.max_agents()
        && let Some(f) = instances.iter().map(|l| &l.file).find(|f| f.agents > max)
    {
        return Err(EvalError::TeamTooLarge {
            policy: opts.policy.to_string(),
            max,
            instance: f.name.clone(),
            agents: f.agents,
        });
    }
    Ok(())
}

fn run(instances: &[LoadedInstance], opts: &EvalOptions, out: &Path) -> Result<Vec<InstanceResult>, EvalError> {
    let bar = if opts.progress { ProgressBar::new(instances.len() as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} ({eta} left)")
            .expect("static template"),
    );
    bar.set_prefix(format!("eval {}", opts.policy));
    let solver = opts.policy.to_string();
    let results = instances
        .par_iter()
        .map_init(
            || opts.policy.build(opts.learned),
            |policy, LoadedInstance { file, instance }| {
                let policy = policy.as_mut().map_err(|e| policy_err(opts, e))?;
                let seed = instance_seed(opts.seed, &file.name);
                let started = Instant::now();
                let r = rollout(instance, policy.as_mut(), opts.max_steps, seed, opts.vertex_rule);
                let comp_time_ms = started.elapsed().as_secs_f64() * 1e3;
                let map_file = file.map.file_name().and_then(|n| n.to_str()).unwrap_or("");
                let header = ResultHeader { map_file, solver: &solver, comp_time_ms, seed, vertex_rule: opts.vertex_rule };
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
