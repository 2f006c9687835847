//! The short greedy evaluation `train` prints when it stops: the run's
//! network, acting greedily from each agent's own view, on fresh seeded
//! validation worlds (never the PICO test set) at the paper's densities,
//! through the same harness as `cpl-actor eval`. Worlds and result files
//! stay in `<out_dir>/final-eval/`.

use std::path::Path;

use anyhow::{Context, Result};
use cpl_actor::eval::{EvalOptions, evaluate};
use cpl_actor::generate::generate;
use cpl_actor::instances::{Filter, discover};
use cpl_actor::policy::PolicySpec;
use cpl_actor::summary::{summarize, summary_markdown};
use cpl_common::{VertexRule, WorldSpec};

use crate::config::TrainConfig;

/// Seed of the validation worlds: fixed, so runs compare on the same ones.
const VALIDATION_SEED: u64 = 20_261_215;

/// Evaluates `checkpoint` greedily on `cfg.run.final_eval_worlds` worlds
/// per density; returns the summary as a Markdown table.
pub fn final_eval(cfg: &TrainConfig, checkpoint: &Path, stage: u8) -> Result<String> {
    let root = cfg.run.out_dir.join("final-eval");
    let worlds = root.join("worlds");
    if root.exists() {
        std::fs::remove_dir_all(&root).with_context(|| format!("clearing {}", root.display()))?;
    }
    let agents = if stage == 1 { 1 } else { cfg.env.agents };
    for (i, density) in [0.0, 0.1, 0.2, 0.3].into_iter().enumerate() {
        let spec = WorldSpec { width: cfg.env.size, height: cfg.env.size, density, agents };
        generate(&spec, cfg.run.final_eval_worlds, VALIDATION_SEED + i as u64, &worlds)
            .context("generating the validation worlds")?;
    }
    let files = discover(&worlds, &Filter::default())?;
    let opts = EvalOptions {
        policy: PolicySpec::Checkpoint(checkpoint.to_path_buf()),
        max_steps: cfg.env.max_steps,
        seed: 0,
        learned: Default::default(),
        progress: false,
        vertex_rule: cfg.env.vertex_rule,
    };
    let results = evaluate(&files, &opts, &root.join("results")).context("evaluating the final network")?;
    let cells = summarize(&results, None);
    let rule = match cfg.env.vertex_rule {
        VertexRule::StopAll => String::new(),
        rule => format!(", vertex rule {rule}"),
    };
    let title =
        format!("greedy, {} validation worlds per density (stage-{stage} network{rule})", cfg.run.final_eval_worlds);
    Ok(summary_markdown(&title, &cells, None))
}
