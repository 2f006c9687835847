//! The training configuration: one TOML file, one `serde` struct per
//! concern, every field documented and defaulted (the paper's value where
//! the paper gives one), unknown fields refused, and `validate` naming the
//! allowed values when it refuses one.

use std::path::{Path, PathBuf};

use cpl_common::VertexRule;
use cpl_common::transport::MAX_YIELD_RADIUS;
use cpl_common::nets::{AgentNetConfig, MixerConfig};
use serde::{Deserialize, Serialize};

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

/// The largest world side `validate` accepts.
pub const MAX_SIZE: u32 = 128;
/// The most local actor processes `validate` accepts.
pub const MAX_ACTORS: usize = 64;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("invalid config: {0}")]
    Invalid(String),
    #[error("--set {arg}: {message}")]
    Set { arg: String, message: String },
}

impl TrainConfig {
    pub fn load(path: &Path) -> Result<TrainConfig, ConfigError> {
        TrainConfig::load_with(Some(path), &[])
    }

    /// The config of `path` (the defaults without one), then each of `sets`
    /// (`section.key=value`, the value in TOML, or a bare string) applied
    /// in order, validated once all are in.
    pub fn load_with(path: Option<&Path>, sets: &[String]) -> Result<TrainConfig, ConfigError> {
        let mut table = match path {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
                let parse = |message: String| ConfigError::Parse { path: path.to_path_buf(), message };
                let table: toml::Table = toml::from_str(&text).map_err(|e| parse(e.to_string()))?;
                // The file's own errors (unknown keys, types) name the file.
                TrainConfig::deserialize(table.clone()).map_err(|e| parse(e.to_string()))?;
                table
            }
            None => toml::Table::new(),
        };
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

/// The config's sources, read for their doc comments so `default-config`
/// prints each setting with its documentation without a second copy of it.
const SOURCES: [&str; 3] = [
    include_str!("config.rs"),
    include_str!("../../common/src/nets/agent.rs"),
    include_str!("../../common/src/nets/mixer.rs"),
];

/// `(struct, field) -> its doc comment's first sentence`, for every
/// documented `pub` field of a `pub struct` in [`SOURCES`].
fn field_docs() -> std::collections::HashMap<(String, String), String> {
    let mut docs = std::collections::HashMap::new();
    for src in SOURCES {
        let (mut current, mut doc) = (None::<String>, Vec::<String>::new());
        for line in src.lines() {
            let t = line.trim();
            if let Some(name) = line.strip_prefix("pub struct ").and_then(|r| r.strip_suffix(" {")) {
                current = Some(name.to_string());
            } else if line == "}" {
                current = None;
            } else if let Some(d) = t.strip_prefix("///") {
                doc.push(d.trim().to_string());
                continue;
            } else if let (Some(s), Some(field)) = (&current, t.strip_prefix("pub ").and_then(|r| r.split_once(':')))
                && !doc.is_empty()
            {
                let text = doc.join(" ");
                // The first sentence: up to ". " (not inside "e.g. ").
                let first = text.match_indices(". ").map(|(i, _)| i).find(|&i| !text[..i].ends_with("e.g"));
                let first = first.map_or(text.as_str(), |i| &text[..=i]);
                docs.insert((s.clone(), field.0.trim().to_string()), first.trim_end_matches('.').to_string() + ".");
            }
            if !t.starts_with("#[") {
                doc.clear();
            }
        }
    }
    docs
}

impl TrainConfig {
    /// The config as TOML with each setting's doc comment above it (what
    /// `cpl-learner default-config` prints).
    pub fn to_documented_toml(&self) -> Result<String, toml::ser::Error> {
        let docs = field_docs();
        // Section name -> its struct, from TrainConfig's own fields.
        let section_type: std::collections::HashMap<String, String> = SOURCES[0]
            .split("pub struct TrainConfig {")
            .nth(1)
            .and_then(|rest| rest.split("\n}").next())
            .into_iter()
            .flat_map(|body| body.lines())
            .filter_map(|l| l.trim().strip_prefix("pub ")?.split_once(':'))
            .map(|(f, t)| (f.trim().to_string(), t.trim().trim_end_matches(',').to_string()))
            .collect();
        let mut out = String::new();
        let mut section: Option<&String> = None;
        let text = toml::to_string(self)?;
        for line in text.lines() {
            let t = line.trim();
            if let Some(name) = t.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
                // `[[model.layers]]` entries are not documented field by field.
                section = section_type.get(name).filter(|_| !name.starts_with('['));
            } else if let (Some(ty), Some((key, _))) = (section, t.split_once(" = "))
                && let Some(doc) = docs.get(&(ty.clone(), key.to_string()))
            {
                out.push_str("# ");
                out.push_str(doc);
                out.push('\n');
            }
            out.push_str(line);
            out.push('\n');
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert_eq!(crate::sources::run_spec(&first).vertex_rule, VertexRule::LowestIndex, "the actors are told");
        assert!(err(&["train.explore_guide=1.5"]).contains("train.explore_guide = 1.5: expected [0, 1]"));
        let guided = TrainConfig::load_with(Some(&file), &sets(&["train.explore_guide=0.5"])).unwrap();
        assert_eq!(crate::sources::run_spec(&guided).explore_guide, 0.5, "the actors are told");
        assert!(err(&["train.yield_radius=6"]).contains("train.yield_radius = 6: expected 1 to 5"));
        let yielding = TrainConfig::load_with(Some(&file), &sets(&["train.yield_after=4", "train.yield_radius=5"])).unwrap();
        let spec = crate::sources::run_spec(&yielding);
        assert_eq!((spec.yield_after, spec.yield_radius), (4, 5), "the actors are told");
        std::fs::write(&file, "[env]\nagnets = 4\n").unwrap();
        let e = err(&["train.n_step=3"]);
        assert!(e.contains("c.toml") && e.contains("agnets"), "a bad file is the file's error: {e}");
    }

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
        for (file, prefix) in [("configs/cpl-16.toml", "models/cpl-16")] {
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

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let cfg = TrainConfig::default();
        cfg.validate().unwrap();
        let text = toml::to_string(&cfg).unwrap();
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, cfg);
    }

    #[test]
    fn the_documented_default_config_has_a_comment_on_every_setting_and_parses_back() {
        let text = TrainConfig::default().to_documented_toml().unwrap();
        let mut in_table = false;
        let mut previous = "";
        for line in text.lines() {
            if line.starts_with('[') {
                in_table = !line.starts_with("[[");
            } else if in_table && !line.starts_with('#') && line.contains(" = ") {
                assert!(previous.starts_with("# "), "no doc comment above `{line}`:\n{text}");
            }
            previous = line;
        }
        assert!(text.contains("# Side of the square training worlds (paper: 20).\nsize = 20"), "{text}");
        let back: TrainConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, TrainConfig::default());
    }

    #[test]
    fn stage_one_takes_its_own_density_range_where_one_is_set() {
        let mut c = TrainConfig::default();
        assert_eq!(c.curriculum.stage1_densities(&c.env), (0.0, 0.3), "unset: the env range, as in the paper");
        c.curriculum.stage1_density_min = Some(0.15);
        assert_eq!(c.curriculum.stage1_densities(&c.env), (0.15, 0.3));
        let spec = crate::sources::run_spec(&c);
        assert_eq!((spec.density_min, spec.stage1_density_min, spec.stage1_density_max), (0.0, 0.15, 0.3));
        let text = toml::to_string(&c).unwrap();
        assert_eq!(toml::from_str::<TrainConfig>(&text).unwrap(), c, "{text}");
    }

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
