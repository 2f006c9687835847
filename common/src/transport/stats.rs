//! What the learner reports about a run: the domain side of the `Stats`
//! gRPC service (the wire side is generated from `proto/cpl.proto`).

use super::{RejectReason, TransportKind};

/// A point-in-time view of a training run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StatsSnapshot {
    pub run: String,
    /// Curriculum stage (1..=3).
    pub stage: u8,
    /// The curriculum has ended.
    pub finished: bool,
    /// Episodes accepted into training, all stages.
    pub episodes: u64,
    pub env_steps: u64,
    pub updates: u64,
    /// Over the last few seconds.
    pub updates_per_sec: f64,
    /// Wall-clock seconds of the run over all its sessions.
    pub run_seconds: f64,
    /// Training success rate over the last `success_window` episodes.
    pub success_rate: f64,
    pub success_window: u64,
    pub loss: f64,
    pub q_mean: f64,
    pub replay_episodes: u64,
    pub replay_bytes: u64,
    /// The newest weights version broadcast.
    pub weights_version: u64,
    /// Episodes acknowledged to actors over the run, all learner sessions
    /// (a crashed session's count since its last checkpoint is lost; its
    /// episodes are not).
    pub acknowledged: u64,
    /// One row per transport that carried anything.
    pub transports: Vec<TransportStats>,
    /// Policy lag (weights version now minus the episode's) of the episodes
    /// that arrived, in buckets of upper bounds `0, 1, 2, 4, 8, ...`.
    pub policy_lag: Vec<LagBucket>,
    /// Episodes refused, by reason (every reason listed, zeros included).
    pub rejected: Vec<(RejectReason, u64)>,
    pub actors: Vec<ActorInfo>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct TransportStats {
    pub kind: Option<TransportKind>,
    /// Episodes accepted through it.
    pub episodes: u64,
    /// Encoded bytes of those episodes.
    pub bytes: u64,
    /// Over the last few seconds.
    pub episodes_per_sec: f64,
    pub mb_per_sec: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LagBucket {
    /// Lags up to and including this; `u64::MAX` for the last bucket.
    pub max_lag: u64,
    pub count: u64,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ActorInfo {
    pub id: u32,
    pub name: String,
    pub transport: Option<TransportKind>,
    /// Heard from recently (a heartbeat or an episode within the timeout)
    /// and not disconnected.
    pub alive: bool,
    pub last_seen_secs_ago: f64,
    pub episodes: u64,
    pub episodes_per_sec: f64,
    /// The weights version its latest episode was played with.
    pub playing_version: u64,
}

/// Something that can say how the run is going (the learner).
pub trait StatsSource: Send + Sync {
    fn snapshot(&self) -> StatsSnapshot;
}
