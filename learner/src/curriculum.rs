//! The three stages of CPL and when to move between them.
//!
//! Stage 1: one agent, individual rewards (Eq. 1). Stage 2: k agents, the
//! same network, individual rewards (Eq. 2). Stage 3: k agents, QMIX on the
//! team reward (Eq. 5). A stage ends after its episode budget, or (as an
//! option) once the success rate over a window of its episodes reaches a
//! threshold. Only episodes produced *in* the current stage count.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::config::CurriculumConfig;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    cfg: CurriculumConfig,
    stage: u8,
    /// Episodes of the current stage so far.
    stage_episodes: u64,
    /// Outcomes of the current stage's latest episodes.
    recent: VecDeque<bool>,
    finished: bool,
}

impl Curriculum {
    pub fn new(cfg: CurriculumConfig) -> Curriculum {
        let stage = cfg.start_stage;
        Curriculum { cfg, stage, stage_episodes: 0, recent: VecDeque::new(), finished: false }
    }

    pub fn stage(&self) -> u8 {
        self.stage
    }

    pub fn stage_episodes(&self) -> u64 {
        self.stage_episodes
    }

    /// All stages are done.
    pub fn finished(&self) -> bool {
        self.finished
    }

    /// Success rate over the current stage's window (0 before any episode).
    pub fn success_rate(&self) -> f64 {
        if self.recent.is_empty() {
            0.0
        } else {
            self.recent.iter().filter(|&&s| s).count() as f64 / self.recent.len() as f64
        }
    }

    fn budget(&self) -> u64 {
        self.cfg.budget(self.stage)
    }

    /// Takes the stage budgets and the last stage from `cfg` (a resumed run
    /// whose budget was changed); a finished curriculum with budget left
    /// goes on.
    pub fn rebudget(&mut self, cfg: &CurriculumConfig) {
        self.cfg.stage1_episodes = cfg.stage1_episodes;
        self.cfg.stage2_episodes = cfg.stage2_episodes;
        self.cfg.stage3_episodes = cfg.stage3_episodes;
        self.cfg.last_stage = cfg.last_stage.max(self.stage);
        if self.finished && (self.stage_episodes < self.budget() || self.stage < self.cfg.last_stage) {
            self.finished = false;
        }
    }

    /// Counts an episode produced in `stage`; returns the new stage when this
    /// episode ends the current one (`None` also once everything is done).
    pub fn on_episode(&mut self, stage: u8, success: bool) -> Option<u8> {
        if stage != self.stage || self.finished {
            return None;
        }
        self.stage_episodes += 1;
        self.recent.push_back(success);
        if self.recent.len() > self.cfg.success_window {
            self.recent.pop_front();
        }
        let by_budget = self.stage_episodes >= self.budget();
        let by_success = self.stage < 3
            && self.cfg.success_threshold > 0.0
            && self.recent.len() == self.cfg.success_window
            && self.success_rate() >= self.cfg.success_threshold;
        if !(by_budget || by_success) {
            return None;
        }
        if self.stage >= self.cfg.last_stage {
            self.finished = true;
            return None;
        }
        self.stage += 1;
        self.stage_episodes = 0;
        self.recent.clear();
        Some(self.stage)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> CurriculumConfig {
        CurriculumConfig { stage1_episodes: 3, stage2_episodes: 2, stage3_episodes: 2, ..Default::default() }
    }

    #[test]
    fn stages_follow_their_budgets() {
        let mut c = Curriculum::new(cfg());
        assert_eq!((c.on_episode(1, false), c.on_episode(1, false)), (None, None));
        assert_eq!(c.on_episode(2, true), None, "an episode of another stage does not count");
        assert_eq!(c.on_episode(1, true), Some(2));
        assert_eq!(c.on_episode(1, true), None, "late stage-1 episodes are ignored");
        assert_eq!((c.on_episode(2, true), c.on_episode(2, true)), (None, Some(3)));
        assert_eq!((c.on_episode(3, true), c.on_episode(3, true)), (None, None));
        assert!(c.finished());
    }

    #[test]
    fn success_threshold_ends_a_stage_early() {
        let mut c = Curriculum::new(CurriculumConfig {
            stage1_episodes: 100,
            success_threshold: 0.75,
            success_window: 4,
            ..Default::default()
        });
        for s in [true, false, true] {
            assert_eq!(c.on_episode(1, s), None);
        }
        assert_eq!(c.on_episode(1, true), Some(2), "3 of the last 4 is 75 %");
    }

    #[test]
    fn last_stage_ends_the_run_early() {
        let mut c = Curriculum::new(CurriculumConfig { last_stage: 1, ..cfg() });
        for _ in 0..3 {
            assert_eq!(c.on_episode(1, true), None);
        }
        assert!(c.finished());
        assert_eq!(c.stage(), 1);
    }

    #[test]
    fn non_cpl_starts_in_stage_three() {
        let c = Curriculum::new(CurriculumConfig { start_stage: 3, ..Default::default() });
        assert_eq!(c.stage(), 3);
    }
}
