//! The config's schema: one `serde` struct per concern, every field
//! documented and defaulted (the paper's value where the paper gives one),
//! unknown fields refused. The emitter (`emit.rs`) reads this file's doc
//! comments, so a field's `///` is what `default-config` prints above it.

use std::path::PathBuf;

use cpl_common::nets::{AgentNetConfig, MixerConfig};
use cpl_common::transport::RunSpec;
use cpl_common::{ObsLayout, VertexRule};
use serde::{Deserialize, Serialize};

use super::MAX_ACTORS;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub env: EnvConfig,
    pub model: AgentNetConfig,
    pub mixer: MixerConfig,
    pub replay: ReplayConfig,
    pub train: LearnConfig,
    pub curriculum: CurriculumConfig,
    pub run: RunConfig,
    pub transport: TransportConfig,
}

/// The random training worlds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Side of the square training worlds (paper: 20).
    pub size: u32,
    /// Obstacle densities are drawn uniformly from [density_min, density_max].
    pub density_min: f64,
    /// Upper end of the density range (paper evaluates 0 to 0.3).
    pub density_max: f64,
    /// Agents k in stages 2 and 3 (stage 1 always uses one).
    pub agents: usize,
    /// Step cap of an episode (paper: 256).
    pub max_steps: u32,
    /// Side of the observation window, odd (paper: 11).
    pub fov: usize,
    /// Four more window channels: per move, whether it gets closer to the
    /// agent's goal by shortest path (not in the paper, after DHC; off: the
    /// paper's four channels). See cpl_common::obs.
    pub heuristic_channels: bool,
    /// Four more vector entries: the same per-move values at the agent's own
    /// cell, read by the network past its convolutions (not in the paper;
    /// off: the paper's vector). See cpl_common::obs.
    pub heuristic_vector: bool,
    /// One more vector entry: 1.0 when the agent's last move was stopped by
    /// another agent (not in the paper; off: the paper's vector). A branch
    /// (`--branch`) may turn it on over a checkpoint without it: the entry's
    /// weights start at zero, so the network acts as before until it learns
    /// to read it. Branched from the shipped run's stage 2 with the blocking
    /// penalty, four seeds: +7.75 greedy validation worlds of 400, a tie at
    /// epsilon 0.05 (docs/learning.md). See cpl_common::obs.
    pub stopped_vector: bool,
    /// How two or more agents asking for one cell are settled: "stop-all"
    /// (all stay) or "lowest-index" (the lowest-indexed may enter, as in
    /// PRIMAL's one-agent-at-a-time steps). The paper does not say. See
    /// cpl_common::env::VertexRule; the final evaluation uses it too.
    pub vertex_rule: VertexRule,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            size: 20,
            density_min: 0.0,
            density_max: 0.3,
            agents: 8,
            max_steps: 256,
            fov: 11,
            heuristic_channels: false,
            heuristic_vector: false,
            stopped_vector: false,
            vertex_rule: VertexRule::StopAll,
        }
    }
}

/// The replay buffer and how batches are cut from it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Episodes kept (paper: 5,000).
    pub capacity: usize,
    /// Sequences per batch in stage 1 (paper: 32).
    pub batch: usize,
    /// Team sequences per batch in stages 2 and 3, each holding all k agents'
    /// sequences, so a batch is `team_batch * k` agent sequences. The
    /// default 4 gives 32 with 8 agents: stage 1's update cost. (32 teams
    /// of 8 would be 256 sequences, about 8x slower per update.)
    pub team_batch: usize,
    /// Steps per sequence that carry a loss.
    pub seq_len: usize,
    /// Steps before them that only warm up the LSTM state.
    pub burn_in: usize,
    /// Transitions stored before the first update.
    pub warmup_steps: usize,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig { capacity: 5000, batch: 32, team_batch: 4, seq_len: 16, burn_in: 8, warmup_steps: 2000 }
    }
}

/// The DQN / QMIX updates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnConfig {
    /// Discount (paper: 0.95).
    pub gamma: f64,
    /// Adam learning rate (paper: 5e-4).
    pub lr: f64,
    /// Double Q-learning: the online network picks the next action, the
    /// target network values it.
    pub double_q: bool,
    /// Updates between hard copies of the online weights into the target.
    pub target_update_every: u64,
    /// Global gradient-norm clip.
    pub grad_clip: f64,
    /// Stage 3: updates at its start that train the mixer alone, the agent
    /// network held fixed (0: none, as in the paper). Meant to keep a fresh
    /// mixer's large early TD errors out of the inherited agent network; not
    /// yet measured (docs/learning.md).
    pub mixer_warmup_updates: u64,
    /// Stage 3: the agent network keeps its Adam moments (and their step
    /// counts) from stage 2, and the mixer joins with fresh ones. Off (the
    /// default, as a new QMIX learner would start): one fresh Adam over
    /// both.
    pub keep_agent_moments: bool,
    /// Stage 3: the agent network's learning rate as a multiple of `lr`
    /// (the mixer's stays `lr`; 1 as in the paper).
    pub stage3_agent_lr_scale: f64,
    /// Stage 3: adds the stage-2 loss (Eq. 2, the agents' individual TD
    /// errors on their own rewards) times this weight to the QMIX loss, so
    /// the agent network keeps its individual values while the mixer
    /// learns the team's. 0: QMIX alone, as in the paper.
    pub individual_td_weight: f64,
    /// Stage 3: the team reward also pays each agent's first-arrival bonus
    /// on the step it arrives (its positive individual reward; under Table
    /// I nothing else is positive), so the team return is the sum of the
    /// individual returns plus the team bonus. Off: the paper's sparse team
    /// reward, which leaves the arrivals out.
    pub team_reward_arrivals: bool,
    /// TD loss: 0 for the paper's squared error, else the Huber loss with
    /// this threshold (quadratic within it, linear beyond).
    pub huber: f64,
    /// Steps of reward in each TD target before it bootstraps (1: the
    /// paper's one-step target). Uncorrected n-step returns inside the
    /// sampled rows, cut at the episode's end and at the row's end; they
    /// carry the arrival bonus back n steps per update instead of one.
    pub n_step: usize,
    /// Adds this much to an agent's individual reward for every step it
    /// gets closer to its goal by shortest path, and takes it for every step
    /// farther (0: Table I alone, as in the paper). Applied where replay
    /// rows are cut, so episodes keep Table I's rewards; stage 3's team
    /// reward gets it only with `progress_in_team_reward` (its individual
    /// TD term always does). Not
    /// potential-based: the pay comes at the move, so the gap between a move
    /// along the path and one away from it does not shrink with the
    /// distance, as the discounted arrival bonus's does.
    pub progress_reward: f64,
    /// Stage 3: the team reward also carries the agents' progress terms
    /// (their sum), so that with `team_reward_arrivals` the team return is
    /// the sum of the shaped individual returns the agent values were
    /// trained on. Off: the team reward is left unshaped, which collapsed
    /// stage 3 after a shaped stage 2 in one full run (docs/learning.md).
    pub progress_in_team_reward: bool,
    /// Hindsight experience replay (Andrychowicz et al. 2017; not the
    /// paper's): each one-agent episode the agent did not solve (stage 1)
    /// also goes into the replay relabelled, its goal moved to the cell it
    /// reached farthest from its start and cut where it first got there
    /// (`Episode::hindsight`), so the replay holds arrivals from wherever
    /// the agent went. The copies train, and count toward
    /// `replay.warmup_steps`, but are no collected episode or step: the
    /// curriculum and the update-to-data ratio see only the actors' own.
    /// On the stage-1 proxy it tied the baseline over six seeds each (84.2
    /// against 85.5 % alone at 30 %; docs/learning.md, "Guided
    /// exploration, and hindsight again").
    pub hindsight: bool,
    /// Exploration epsilon of the actors once annealed (paper: 0.05).
    pub epsilon: f64,
    /// Epsilon at the start of training; equal to `epsilon` for no anneal.
    pub epsilon_start: f64,
    /// Episodes over which epsilon anneals linearly to `epsilon`.
    pub epsilon_anneal_episodes: u64,
    /// Guided exploration (not the paper's): of the actors' exploratory
    /// actions (the epsilon share), this fraction takes a legal move that
    /// shortens the agent's shortest-path distance to its own goal (a
    /// uniform pick among them; staying, on the goal), the rest a uniform
    /// legal move as in the paper (0). With `epsilon_start = 1` the early
    /// episodes then reach their goals from far away, where a random walk
    /// rarely does. Acting only: the network's input and the greedy policy
    /// are unchanged, and the distances are the same ones the heuristic
    /// channels show. At 0.5 on the stage-1 proxy it lost 4 points to the
    /// baseline (fewer updates: guided episodes are shorter) and tied it
    /// with the updates matched (docs/learning.md, same section).
    pub explore_guide: f64,
    /// Arrived agents that yield, while acting (not the paper's; 0: never):
    /// an agent on its goal with an agent off its own within `yield_radius`
    /// grid steps, this many steps running, takes one random legal move,
    /// and the episode records it as the agent's action, so the learner
    /// sees what a yield buys. The same rule as `cpl-actor eval
    /// --yield-after` (docs/learning.md, "Arrived agents that yield").
    pub yield_after: u32,
    /// See `yield_after`: 1 (the four neighbours) to 5 (the window's reach).
    pub yield_radius: u32,
    /// PRIMAL's blocking penalty (Sartoretti et al. 2019; not the paper's;
    /// 0: off): each step, an agent standing on its goal loses this much of
    /// its individual reward for every agent within its window whose path
    /// to its goal it cuts or lengthens by more than `blocking_slack` steps
    /// (`cpl_common::blocking`). Charged by the learner as episodes arrive,
    /// so actors and the wire are unchanged; the team reward is not
    /// charged (a wall already costs the team its success).
    pub blocking_penalty: f64,
    /// See `blocking_penalty`: the detour that is no block (PRIMAL: 10).
    pub blocking_slack: u32,
    /// Updates per collected environment step (of the whole team); the
    /// update-to-data ratio.
    pub updates_per_step: f64,
    /// Updates between weight broadcasts to the actors.
    pub publish_every: u64,
    /// Stages 1-2: bootstrap an agent's individual target from a next
    /// state where it stands on its own goal, as Eq. 1/2 are written (the
    /// default). Off, the target uses the value Table I gives that state,
    /// exactly 0 (staying earns 0 and is never a collision, the +20 is paid
    /// once). Off helped 3 agents on 10x10 but stalled 8 agents on 20x20 at
    /// 0 % success: the goal is then the one state valued exactly, below
    /// the stage-1 estimates of the cells around it, so arrived agents
    /// stepped off their goals and wandered (docs/learning.md, "Stage 2 at
    /// 8 agents").
    pub bootstrap_on_goal: bool,
    /// Fresh agent networks give zero first-layer weight to the inputs
    /// stage 1 holds at zero (the window channels of other agents and
    /// their goals, the arrived flag, the one-hot index), so the network
    /// stage 2 inherits acts as stage 1's did. Off: those weights keep
    /// their random initial values (stage 1 cannot train them).
    pub zero_unseen_inputs: bool,
    /// Actors start every agent's LSTM state afresh every this many steps
    /// of an episode while they play, as `cpl-actor eval --lstm-reset`
    /// does (0: never, the paper's execution). Training rows start from a
    /// zero state and see at most `replay.burn_in + replay.seq_len` steps
    /// of memory; with this at that length, the actors play on no more
    /// memory than the network was trained on.
    pub acting_lstm_reset: u32,
    /// Seed of everything random in the run.
    pub seed: u64,
}

impl Default for LearnConfig {
    fn default() -> Self {
        LearnConfig {
            gamma: 0.95,
            lr: 5e-4,
            double_q: true,
            target_update_every: 500,
            grad_clip: 10.0,
            huber: 0.0,
            n_step: 1,
            progress_reward: 0.0,
            progress_in_team_reward: false,
            hindsight: false,
            mixer_warmup_updates: 0,
            keep_agent_moments: false,
            stage3_agent_lr_scale: 1.0,
            individual_td_weight: 0.0,
            team_reward_arrivals: false,
            epsilon: 0.05,
            epsilon_start: 0.05,
            epsilon_anneal_episodes: 0,
            explore_guide: 0.0,
            yield_after: 0,
            yield_radius: 1,
            blocking_penalty: 0.0,
            blocking_slack: 10,
            updates_per_step: 0.05,
            publish_every: 10,
            bootstrap_on_goal: true,
            zero_unseen_inputs: true,
            acting_lstm_reset: 0,
            seed: 0,
        }
    }
}

/// The three stages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CurriculumConfig {
    /// Stage to start in: 1 for CPL, 3 for the non-CPL ablation (QMIX from
    /// scratch), or 2 with `init_from` (a larger team's stages 2 and 3
    /// after a smaller team's curriculum).
    pub start_stage: u8,
    /// A trained checkpoint (safetensors with its sidecar) whose agent
    /// network this run starts from instead of random weights: the
    /// agent-count curriculum, not the paper's. Its one-hot index may be
    /// narrower than `env.agents`; the new inputs' weights start at zero
    /// (agents past the old width then see no index, as in stage 1). Its
    /// window, vector entries and model must be this config's. The mixer and
    /// Adam start fresh. Needs `start_stage` 2 or 3; a relative path is read
    /// from the working directory, as `run.out_dir` is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_from: Option<PathBuf>,
    /// Stage after which the run ends (3 runs the whole curriculum; 1 or 2
    /// stop early, for pre-training or tests).
    pub last_stage: u8,
    /// Episodes of stage 1, one agent (paper: 5,000).
    pub stage1_episodes: u64,
    /// Episodes of stage 2, k agents, individual rewards (paper: 5,000).
    pub stage2_episodes: u64,
    /// Episodes of stage 3, QMIX on the team reward (paper: until
    /// convergence).
    pub stage3_episodes: u64,
    /// Leave stages 1 and 2 early once the success rate over the last
    /// `success_window` episodes reaches this (0 disables).
    pub success_threshold: f64,
    /// Episodes the success rate is measured over.
    pub success_window: usize,
    /// Steps a solved stage-1 episode runs on after the arrival (0, the
    /// default: it ends there, as in the paper). Lingering teaches stage 1
    /// the arrived flag and to stay on the goal: it helped 3 agents on
    /// 10x10, and stage 2 with 8 agents on 20x20 then stayed at 0 % success
    /// (docs/learning.md, "Stage 2 at 8 agents").
    pub stage1_linger_steps: u32,
    /// Stage 1's obstacle densities are drawn uniformly from
    /// [stage1_density_min, stage1_density_max]; unset, from the `env`
    /// range, as in the paper, which gives stage 1 no range of its own.
    /// Stages 2 and 3 always use the `env` range.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage1_density_min: Option<f64>,
    /// Upper end of stage 1's density range; unset, `env.density_max`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stage1_density_max: Option<f64>,
}

impl CurriculumConfig {
    /// Stage 1's density range: its own where set, else `env`'s.
    pub fn stage1_densities(&self, env: &EnvConfig) -> (f64, f64) {
        (self.stage1_density_min.unwrap_or(env.density_min), self.stage1_density_max.unwrap_or(env.density_max))
    }

    /// The episode budget of `stage`.
    pub fn budget(&self, stage: u8) -> u64 {
        match stage {
            1 => self.stage1_episodes,
            2 => self.stage2_episodes,
            _ => self.stage3_episodes,
        }
    }
}

impl Default for CurriculumConfig {
    fn default() -> Self {
        CurriculumConfig {
            start_stage: 1,
            init_from: None,
            last_stage: 3,
            stage1_episodes: 5000,
            stage2_episodes: 5000,
            stage3_episodes: 5000,
            success_threshold: 0.0,
            success_window: 200,
            stage1_linger_steps: 0,
            stage1_density_min: None,
            stage1_density_max: None,
        }
    }
}

/// Where and how the run executes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Acting threads beside the learner.
    pub actors: usize,
    /// Act in the learner's thread instead, one episode at a time with the
    /// newest weights (the actors take turns): slower, but a fixed seed then
    /// gives the same run, update for update. For tests and experiments.
    pub lockstep: bool,
    /// Directory for checkpoints and the learning curve.
    pub out_dir: PathBuf,
    /// Updates between checkpoints.
    pub checkpoint_every: u64,
    /// Stop once the run has used this many seconds of wall clock in all,
    /// over every session it was resumed in (0: no limit); a checkpoint is
    /// written on the way out, so the run can resume. The default, 14
    /// minutes, makes the default config a quarter-hour job; the paper-scale
    /// configs set their own.
    pub time_limit_secs: u64,
    /// Validation worlds per density (0 / 10 / 20 / 30 %) that `train`
    /// evaluates its final network on, greedily, when it stops (0: none).
    pub final_eval_worlds: u64,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            actors: 1,
            lockstep: false,
            out_dir: PathBuf::from("runs/default"),
            checkpoint_every: 500,
            time_limit_secs: 840,
            final_eval_worlds: 25,
        }
    }
}

/// How actors reach the learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransportChoice {
    /// iceoryx2 shared memory: actor processes on this host.
    Shm,
    /// gRPC on `transport.grpc_addr`: actor processes on any host.
    Grpc,
    /// Actor threads inside the learner process.
    InProcess,
}

/// What crosses between actors and learner, and the controls on it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportConfig {
    /// How `train` starts its `run.actors` actors: `"shm"` (actor
    /// processes over iceoryx2), `"grpc"` (actor processes over gRPC on
    /// loopback) or `"in_process"` (threads). `serve` listens on whatever
    /// its flags say instead.
    pub kind: TransportChoice,
    /// The run's name in iceoryx2 service names (`cpl/<name>/...`), so two
    /// runs on one host do not meet; empty: the run folder's name.
    pub name: String,
    /// Where `train` serves gRPC: the `Stats` service always, and the
    /// actors too with `kind = "grpc"`. If the port is taken, `train`
    /// takes a free one; either way the URL is written to
    /// `<out_dir>/learner.url`. (`serve` listens where `--grpc` says.)
    pub grpc_addr: String,
    /// Episodes played with weights more than this many versions (updates)
    /// older than the newest are dropped and counted as stale, since
    /// off-policy data that old no longer says much about the current
    /// policy. The embedded default rarely sees more than a few dozen.
    pub max_policy_lag: u64,
    /// Accepted episodes waiting for the training loop; when it is full
    /// (the loop owes updates, per `train.updates_per_step`), the ingest
    /// holds its acknowledgements back and actors wait: no queue grows.
    /// Every episode waiting here or in a spool is played with older
    /// weights: with 8 and 8, the default 8-agent run's episodes arrived
    /// up to 256 versions old (about a minute of updates); 2 and 2 keep
    /// it near the old in-process channel's, which held 2 per actor.
    pub queue: usize,
    /// Episodes an actor `train` starts keeps unanswered before it waits
    /// (its spool). `cpl-actor run` takes `--spool`.
    pub spool: usize,
    /// The largest encoded episode accepted, in bytes; a 64-agent,
    /// 256-step, 20x20 episode is about 170 kB.
    pub max_episode_bytes: usize,
    /// An actor not heard from for this long is shown as gone.
    pub actor_timeout_secs: f64,
    /// Actors connected at once, over both transports (at most 64): a
    /// Join beyond it is refused with the reason, and the iceoryx2
    /// services are sized for it.
    pub max_actors: usize,
    /// An actor gone for this long leaves the actor table (and the stats),
    /// so the table stays as small as the fleet.
    pub actor_forget_secs: f64,
}

impl Default for TransportConfig {
    fn default() -> Self {
        TransportConfig {
            kind: TransportChoice::Shm,
            name: String::new(),
            grpc_addr: "127.0.0.1:50051".into(),
            max_policy_lag: 1000,
            queue: 2,
            spool: 2,
            max_episode_bytes: 16 << 20,
            actor_timeout_secs: 3.0,
            max_actors: MAX_ACTORS,
            actor_forget_secs: 600.0,
        }
    }
}

impl TrainConfig {
    /// What the networks see of a world, per this config.
    pub fn obs_layout(&self) -> ObsLayout {
        let env = &self.env;
        ObsLayout {
            fov: env.fov,
            index_width: env.agents,
            heuristic_channels: env.heuristic_channels,
            heuristic_vector: env.heuristic_vector,
            stopped_vector: env.stopped_vector,
        }
    }

    /// The run's spec, as the learner sends it to every actor at join.
    pub fn run_spec(&self) -> RunSpec {
        let (stage1_density_min, stage1_density_max) = self.curriculum.stage1_densities(&self.env);
        RunSpec {
            run: self.run_name(),
            size: self.env.size,
            density_min: self.env.density_min,
            density_max: self.env.density_max,
            max_steps: self.env.max_steps,
            layout: self.obs_layout(),
            model: self.model.clone(),
            stage1_linger: self.curriculum.stage1_linger_steps,
            stage1_density_min,
            stage1_density_max,
            lstm_reset: self.train.acting_lstm_reset,
            seed: self.train.seed,
            max_policy_lag: self.transport.max_policy_lag,
            vertex_rule: self.env.vertex_rule,
            explore_guide: self.train.explore_guide,
            yield_after: self.train.yield_after,
            yield_radius: self.train.yield_radius,
        }
    }

    /// The run's name for iceoryx2 services and stats: `transport.name`,
    /// or else the run folder's name and a hash of its absolute path, so
    /// two runs in folders of the same name do not meet, and a resumed run
    /// (same folder) keeps its name and its actors.
    pub fn run_name(&self) -> String {
        if !self.transport.name.is_empty() {
            return self.transport.name.clone();
        }
        let dir = &self.run.out_dir;
        let absolute = std::path::absolute(dir).unwrap_or_else(|_| dir.clone());
        let mut h = 0xcbf2_9ce4_8422_2325u64;
        for b in absolute.as_os_str().as_encoded_bytes() {
            h = (h ^ *b as u64).wrapping_mul(0x0000_0100_0000_01B3);
        }
        let base: String = dir
            .file_name()
            .map(|n| {
                n.to_string_lossy()
                    .chars()
                    .filter(|c| c.is_ascii_alphanumeric() || "-_.".contains(*c))
                    .take(40)
                    .collect()
            })
            .unwrap_or_default();
        let base = if base.is_empty() { "run".to_string() } else { base };
        format!("{base}-{:08x}", h as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let cfg = TrainConfig::default();
        cfg.validate().unwrap();
        let text = toml::to_string(&cfg).unwrap();
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }

    #[test]
    fn stage_one_takes_its_own_density_range_where_one_is_set() {
        let mut c = TrainConfig::default();
        assert_eq!(c.curriculum.stage1_densities(&c.env), (0.0, 0.3), "unset: the env range, as in the paper");
        c.curriculum.stage1_density_min = Some(0.15);
        assert_eq!(c.curriculum.stage1_densities(&c.env), (0.15, 0.3));
        let spec = c.run_spec();
        assert_eq!((spec.density_min, spec.stage1_density_min, spec.stage1_density_max), (0.0, 0.15, 0.3));
        let text = toml::to_string(&c).unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&text).unwrap(), c, "{text}");
    }
}
