//! `validate`: every bound a run needs, each refusal naming the field, its
//! value and what was expected. Checking that the densest world holds the
//! team generates one, the exact test.

use cpl_common::transport::MAX_YIELD_RADIUS;

use super::{ConfigError, TrainConfig};

/// The largest world side `validate` accepts.
pub const MAX_SIZE: u32 = 128;
/// The most local actor processes `validate` accepts.
pub const MAX_ACTORS: usize = 64;

impl TrainConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        let e = &self.env;
        if !(2..=MAX_SIZE).contains(&e.size) {
            return bad(format!(
                "env.size = {}: expected 2 to {MAX_SIZE}, since the mixer's hypernetworks convolve the whole grid \
                 for every sampled step (memory grows with size squared: at 1000 a batch takes gigabytes)",
                e.size
            ));
        }
        let density_range = |lo: f64, hi: f64| 0.0 <= lo && lo <= hi && hi < 1.0;
        if !density_range(e.density_min, e.density_max) {
            return bad(format!(
                "env.density_min = {}, env.density_max = {}: expected 0 <= min <= max < 1",
                e.density_min, e.density_max
            ));
        }
        if !(1..=256).contains(&e.agents) {
            return bad(format!("env.agents = {}: expected 1 to 256", e.agents));
        }
        // The densest world the curriculum draws must hold the agents:
        // drawing one is the exact test (stage 2 would otherwise fail later).
        let densest = cpl_common::WorldSpec {
            width: e.size,
            height: e.size,
            density: e.density_max,
            agents: e.agents,
        };
        if let Err(err) = densest.generate(&mut cpl_common::Rng::new(self.train.seed)) {
            return bad(format!("env.agents = {} on {}x{} at density_max {}: {err}", e.agents, e.size, e.size, e.density_max));
        }
        let (s1_min, s1_max) = self.curriculum.stage1_densities(e);
        if !density_range(s1_min, s1_max) {
            return bad(format!(
                "curriculum.stage1_density_min = {s1_min}, curriculum.stage1_density_max = {s1_max} (each the env \
                 range's end where unset): expected 0 <= min <= max < 1"
            ));
        }
        let densest_alone = cpl_common::WorldSpec { width: e.size, height: e.size, density: s1_max, agents: 1 };
        if let Err(err) = densest_alone.generate(&mut cpl_common::Rng::new(self.train.seed)) {
            return bad(format!("curriculum.stage1_density_max = {s1_max} on {}x{}: {err}", e.size, e.size));
        }
        if e.max_steps == 0 {
            return bad("env.max_steps = 0: expected at least 1".into());
        }
        let max_fov = cpl_common::obs::MAX_TRAINING_FOV;
        if e.fov.is_multiple_of(2) || e.fov > max_fov {
            return bad(format!("env.fov = {}: expected an odd number up to {max_fov}", e.fov));
        }
        let r = &self.replay;
        for (name, v) in [
            ("replay.capacity", r.capacity),
            ("replay.batch", r.batch),
            ("replay.team_batch", r.team_batch),
            ("replay.seq_len", r.seq_len),
        ] {
            if v == 0 {
                return bad(format!("{name} = 0: expected at least 1"));
            }
        }
        if r.burn_in >= r.seq_len {
            return bad(format!(
                "replay.burn_in = {} with replay.seq_len = {}: expected burn_in < seq_len, since the burn-in steps \
                 only warm the LSTM and the rest of the sequence is what the loss is taken on",
                r.burn_in, r.seq_len
            ));
        }
        let t = &self.train;
        if !(0.0..1.0).contains(&t.gamma) {
            return bad(format!("train.gamma = {}: expected [0, 1)", t.gamma));
        }
        if !(t.lr > 0.0 && t.lr < 1.0) {
            return bad(format!("train.lr = {}: expected (0, 1)", t.lr));
        }
        for (name, v) in
            [("train.epsilon", t.epsilon), ("train.epsilon_start", t.epsilon_start), ("train.explore_guide", t.explore_guide)]
        {
            if !(0.0..=1.0).contains(&v) {
                return bad(format!("{name} = {v}: expected [0, 1]"));
            }
        }
        for (name, v) in [
            ("train.grad_clip", t.grad_clip),
            ("train.updates_per_step", t.updates_per_step),
            ("train.stage3_agent_lr_scale", t.stage3_agent_lr_scale),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(format!("{name} = {v}: expected a positive number"));
            }
        }
        for (name, v) in [("train.target_update_every", t.target_update_every), ("train.publish_every", t.publish_every)] {
            if v == 0 {
                return bad(format!("{name} = 0: expected at least 1"));
            }
        }
        if !(1..=MAX_YIELD_RADIUS).contains(&t.yield_radius) {
            return bad(format!("train.yield_radius = {}: expected 1 to {MAX_YIELD_RADIUS}", t.yield_radius));
        }
        for (name, v) in [
            ("train.individual_td_weight", t.individual_td_weight),
            ("train.blocking_penalty", t.blocking_penalty),
            ("train.progress_reward", t.progress_reward),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(format!("{name} = {v}: expected 0 or more"));
            }
        }
        let counted = r.seq_len - r.burn_in;
        if !(1..=counted).contains(&t.n_step) {
            return bad(format!(
                "train.n_step = {}: expected 1 to {counted} (replay.seq_len - replay.burn_in), since a target only \
                 sums rewards inside the steps a row counts",
                t.n_step
            ));
        }
        let c = &self.curriculum;
        match (c.start_stage, &c.init_from) {
            (1, None) | (2, Some(_)) | (3, _) => {}
            (1, Some(path)) => {
                return bad(format!(
                    "curriculum.init_from = {:?} with start_stage = 1: a run that starts from a trained network \
                     starts in stage 2 or 3",
                    path.display().to_string()
                ));
            }
            (2, None) => {
                return bad("curriculum.start_stage = 2 needs curriculum.init_from (the network stage 2 inherits)".into());
            }
            _ => {
                return bad(format!(
                    "curriculum.start_stage = {}: expected 1 (CPL), 3 (the non-CPL ablation) or 2 with init_from",
                    c.start_stage
                ));
            }
        }
        if !(c.start_stage..=3).contains(&c.last_stage) {
            return bad(format!(
                "curriculum.last_stage = {}: expected a stage from start_stage ({}) to 3",
                c.last_stage, c.start_stage
            ));
        }
        if !(0.0..=1.0).contains(&c.success_threshold) {
            return bad(format!("curriculum.success_threshold = {}: expected [0, 1]", c.success_threshold));
        }
        if c.success_window == 0 {
            return bad("curriculum.success_window = 0: expected at least 1".into());
        }
        if !(1..=MAX_ACTORS).contains(&self.run.actors) {
            return bad(format!(
                "run.actors = {}: expected 1 to {MAX_ACTORS}; each is a process with its own threads on this host, \
                 and more only contend for its cores (run actors on more hosts over gRPC instead)",
                self.run.actors
            ));
        }
        if self.run.checkpoint_every == 0 {
            return bad("run.checkpoint_every = 0: expected at least 1 (updates between checkpoints)".into());
        }
        let tr = &self.transport;
        let longest = (self.env.max_steps + self.curriculum.stage1_linger_steps) as usize;
        let size = self.env.size as usize;
        let needed = cpl_common::codec::encoded_len_of(size * size, self.env.agents, longest);
        if tr.max_episode_bytes < needed {
            return bad(format!(
                "transport.max_episode_bytes = {}: expected at least {needed}, the encoded size of this run's longest \
                 episode ({} agents, {longest} steps on {size}x{size}), or every such episode would be refused",
                tr.max_episode_bytes, self.env.agents
            ));
        }
        for (name, v) in [("transport.queue", tr.queue), ("transport.spool", tr.spool)] {
            if v == 0 {
                return bad(format!("{name} = 0: expected at least 1"));
            }
        }
        if !(1..=MAX_ACTORS).contains(&tr.max_actors) || tr.max_actors < self.run.actors {
            return bad(format!(
                "transport.max_actors = {}: expected {} to {MAX_ACTORS} (at least run.actors, at most what the \
                 iceoryx2 services are built for)",
                tr.max_actors, self.run.actors
            ));
        }
        if !(tr.actor_forget_secs >= tr.actor_timeout_secs && tr.actor_forget_secs.is_finite()) {
            return bad(format!(
                "transport.actor_forget_secs = {}: expected a number of seconds at least transport.actor_timeout_secs ({})",
                tr.actor_forget_secs, tr.actor_timeout_secs
            ));
        }
        if tr.actor_timeout_secs.is_nan() || tr.actor_timeout_secs <= 0.0 {
            return bad(format!(
                "transport.actor_timeout_secs = {}: expected a positive number",
                tr.actor_timeout_secs
            ));
        }
        let name = self.run_name();
        if !name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)) || name.len() > 64 {
            return bad(format!(
                "transport.name = {name:?} (or the run folder's name): expected up to 64 letters, digits, '-', '_' or '.', \
                 since it becomes part of iceoryx2 service names"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refusals_name_the_field() {
        let err = |f: fn(&mut TrainConfig)| {
            let mut c = TrainConfig::default();
            f(&mut c);
            c.validate().unwrap_err().to_string()
        };
        assert!(err(|c| c.env.fov = 10).contains("env.fov = 10"));
        assert!(err(|c| c.train.gamma = 1.0).contains("train.gamma = 1"));
        assert!(err(|c| c.curriculum.start_stage = 2).contains("needs curriculum.init_from"));
        assert!(err(|c| c.transport.max_episode_bytes = 0).contains("expected at least 19947"));
        assert!(err(|c| c.curriculum.start_stage = 4).contains("expected 1 (CPL), 3"));
        assert!(err(|c| c.curriculum.init_from = Some("m.safetensors".into())).contains("starts in stage 2 or 3"));
        assert!(err(|c| c.env.density_max = 1.0).contains("env.density_max = 1"));
        // Stage 1's own range is checked with the env range filling in.
        let s1 = err(|c| c.curriculum.stage1_density_min = Some(0.35));
        assert!(s1.contains("curriculum.stage1_density_min = 0.35, curriculum.stage1_density_max = 0.3"), "{s1}");
        let walled = err(|c| {
            c.env.size = 2;
            c.env.agents = 1;
            c.curriculum.stage1_density_max = Some(0.999);
        });
        assert!(walled.contains("curriculum.stage1_density_max = 0.999 on 2x2"), "{walled}");
        // Bounds by what the machine and the world hold, each naming its field.
        assert!(err(|c| c.run.actors = 100_000).contains("run.actors = 100000"));
        assert!(err(|c| c.env.size = 1000).contains("env.size = 1000"));
        let crowded = err(|c| {
            c.env.size = 10;
            c.env.agents = 256;
        });
        assert!(crowded.contains("env.agents = 256 on 10x10"), "{crowded}");
        assert!(err(|c| c.replay.burn_in = c.replay.seq_len).contains("replay.burn_in"));
        assert!(err(|c| c.run.checkpoint_every = 0).contains("run.checkpoint_every = 0"));
        let clip = err(|c| c.train.grad_clip = 0.0);
        assert!(clip.contains("train.grad_clip = 0") && !clip.contains("updates_per_step"), "{clip}");
        assert!(err(|c| c.train.updates_per_step = -1.0).contains("train.updates_per_step = -1"));
        let unknown = toml::from_str::<TrainConfig>("[train]\nlearning_rate = 0.1\n").unwrap_err().to_string();
        assert!(unknown.contains("unknown field `learning_rate`"), "{unknown}");
    }
}
