//! The committed configs and the shipped models: each config loads and
//! validates, the ablation and the larger teams differ from cpl-8 only where
//! their comments say, and each shipped model's sidecar holds its config.

use std::path::Path;

use crate::config::TrainConfig;

#[test]
fn every_shipped_config_loads_and_validates() {
    let dir = repo_file("configs");
    let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.retain(|p| p.extension().is_some_and(|e| e == "toml"));
    assert!(files.len() >= 4, "{files:?}");
    for file in files {
        let cfg = TrainConfig::load(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        cfg.validate().unwrap_or_else(|e| panic!("{}: {e}", file.display()));
    }
}

/// The ablation is the default run with the curriculum taken away: the
/// two files may differ in nothing else (but stage 2's budget, which a
/// start at stage 3 does not use), so a change to cpl-8 that is
/// not made to its ablation fails here. Its stage 3 runs as many
/// episodes as cpl-8's three stages (and the shipped run's sidecar
/// counted): the paper's ablation compares "the same total number of
/// episodes".
#[test]
fn the_non_cpl_ablation_is_cpl_8_without_the_curriculum() {
    let cpl = TrainConfig::load(&repo_file("configs/cpl-8.toml")).unwrap();
    let mut ablation = TrainConfig::load(&repo_file("configs/non-cpl-8.toml")).unwrap();
    assert_eq!((cpl.curriculum.start_stage, ablation.curriculum.start_stage), (1, 3));
    let c = &cpl.curriculum;
    assert_eq!(ablation.curriculum.stage3_episodes, c.stage1_episodes + c.stage2_episodes + c.stage3_episodes);
    // The shipped run counted as many, but for the few episodes in flight
    // when its curriculum ended.
    let (_, shipped) = learner_state("models/cpl-8.safetensors");
    let budget = ablation.curriculum.stage3_episodes;
    assert!((budget..budget + 10).contains(&shipped.progress.episodes), "{}", shipped.progress.episodes);
    ablation.curriculum.start_stage = cpl.curriculum.start_stage;
    ablation.curriculum.stage3_episodes = cpl.curriculum.stage3_episodes;
    // Unused from stage 3 on; the ablation's models ran with cpl-8's earlier count.
    ablation.curriculum.stage2_episodes = cpl.curriculum.stage2_episodes;
    ablation.run.out_dir = cpl.run.out_dir.clone();
    assert_eq!(ablation, cpl);
}

/// `path` under the repository root.
fn repo_file(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

/// The stage and learner state in `model`'s sidecar (a path under the
/// repository root).
fn learner_state(model: &str) -> (u8, crate::run_dir::LearnerState) {
    let path = repo_file(model);
    let sidecar = cpl_common::checkpoint::read_sidecar(&path).unwrap();
    (sidecar.stage, crate::run_dir::LearnerState::of(&sidecar, &path).unwrap())
}

/// The config in `model`'s sidecar, with the run's folder and end-of-run
/// evaluation taken from `committed`: the chunks ran without the
/// evaluation, a run setting a resume may change as it may the folder.
/// Returns the checkpoint's stage too.
fn made_with(model: &str, committed: &TrainConfig) -> (u8, TrainConfig) {
    let (stage, state) = learner_state(model);
    let mut cfg: TrainConfig = toml::from_str(&state.config).unwrap();
    cfg.run.out_dir = committed.run.out_dir.clone();
    cfg.run.final_eval_worlds = committed.run.final_eval_worlds;
    (stage, cfg)
}

/// The shipped model was made with the committed config: the run's own
/// config in its sidecar is configs/cpl-8.toml but for the run's folder
/// and its end-of-run evaluation. Its stage-2 network is the same
/// run's, saved at the end of stage 2. The ablation's model was made
/// with configs/non-cpl-8.toml in the same way.
#[test]
fn the_shipped_models_were_trained_with_the_committed_configs() {
    let committed = TrainConfig::load(&repo_file("configs/cpl-8.toml")).unwrap();
    assert_eq!(made_with("models/cpl-8.safetensors", &committed), (3, committed.clone()));
    assert_eq!(made_with("models/cpl-8-stage2.safetensors", &committed), (2, committed));
    let ablation = TrainConfig::load(&repo_file("configs/non-cpl-8.toml")).unwrap();
    assert_eq!(made_with("models/non-cpl-8.safetensors", &ablation), (3, ablation.clone()));
    // The larger teams: stage 3 run to its budget, the stage-2 network
    // at the end of stage 2 (its counters say so; the CRC is checked on
    // reading).
    for (file, prefix) in [("configs/cpl-16.toml", "models/cpl-16"), ("configs/cpl-32.toml", "models/cpl-32")] {
        let cfg = TrainConfig::load(&repo_file(file)).unwrap();
        let (stage3, stage2) = (format!("{prefix}.safetensors"), format!("{prefix}-stage2.safetensors"));
        assert_eq!(made_with(&stage3, &cfg), (3, cfg.clone()), "{stage3}");
        assert_eq!(made_with(&stage2, &cfg), (2, cfg.clone()), "{stage2}");
        let (_, s3) = learner_state(&stage3);
        assert!(s3.curriculum.finished(), "{stage3}: the curriculum did not finish");
        assert_eq!(s3.curriculum.stage_episodes(), cfg.curriculum.stage3_episodes, "{stage3}");
        let (_, s2) = learner_state(&stage2);
        assert_eq!(s2.progress.episodes, cfg.curriculum.stage2_episodes as u64, "{stage2}");
    }
}

/// The larger teams' configs are configs/cpl-8.toml but for the team,
/// where their stage 2 starts (a shipped smaller team's network, which
/// exists and is narrower), their exploration start, update batch and
/// budgets, and their folder: the lines their comments explain.
#[test]
fn the_larger_teams_configs_are_cpl_8s_but_for_the_team() {
    let cpl8 = TrainConfig::load(&repo_file("configs/cpl-8.toml")).unwrap();
    for (file, agents) in [("configs/cpl-16.toml", 16), ("configs/cpl-32.toml", 32), ("configs/cpl-64.toml", 64)] {
        let mut cfg = TrainConfig::load(&repo_file(file)).unwrap();
        assert_eq!((cfg.env.agents, cfg.curriculum.start_stage), (agents, 2), "{file}");
        let init = cfg.curriculum.init_from.clone().unwrap_or_else(|| panic!("{file}: no init_from"));
        let sidecar = cpl_common::checkpoint::read_sidecar(&repo_file(&init.to_string_lossy())).unwrap();
        assert!(sidecar.agents < agents && sidecar.stage == 3, "{file}: starts from {init:?}, {sidecar:?}");
        cfg.env.agents = cpl8.env.agents;
        cfg.replay.team_batch = cpl8.replay.team_batch;
        (cfg.train.epsilon_start, cfg.train.epsilon_anneal_episodes) =
            (cpl8.train.epsilon_start, cpl8.train.epsilon_anneal_episodes);
        let c = &mut cfg.curriculum;
        (c.start_stage, c.init_from) = (1, None);
        (c.stage1_episodes, c.stage2_episodes, c.stage3_episodes) =
            (cpl8.curriculum.stage1_episodes, cpl8.curriculum.stage2_episodes, cpl8.curriculum.stage3_episodes);
        cfg.run.out_dir = cpl8.run.out_dir.clone();
        assert_eq!(cfg, cpl8, "{file}");
    }
}
