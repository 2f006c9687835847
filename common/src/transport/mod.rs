//! What crosses between actors and the learner, and the small role traits
//! every transport implements (DESIGN invariant 3: the training loop does
//! not know which transport delivered an episode).
//!
//! An [`Envelope`] (an [`Episode`] stamped with its [`Origin`]) goes to the
//! learner; [`Weights`] come back. Nothing else carries training data.
//!
//! # Roles
//!
//! - Actor side: an [`EpisodeSink`] takes episodes and keeps each one until
//!   the learner acknowledged it; a [`WeightsSource`] hands out the newest
//!   broadcast.
//! - Learner side: every transport's receiving end hands what arrives to
//!   the learner's [`Ingest`], which validates, deduplicates, logs durably
//!   and only then lets the acknowledgement go; the training loop reads an
//!   [`EpisodeSource`]; a [`WeightsPublisher`] broadcasts.
//!
//! # Transports
//!
//! - [`in_process`]: a direct call into [`Ingest`] and a latest-wins slot;
//!   the reference the tests use.
//! - `shm` (feature `shm`): iceoryx2 shared memory, one host.
//! - `grpc` (feature `grpc`): tonic, any host.
//!
//! Every loop waits on one [`Shutdown`].

use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::codec::{CodecError, Reader, encode_episode, encoded_len, read_episode};
use crate::episode::Episode;
use crate::nets::AgentNetConfig;
use crate::obs::ObsLayout;

#[cfg(feature = "grpc")]
pub mod grpc;
pub mod in_process;
#[cfg(feature = "shm")]
pub mod shm;
mod shutdown;
pub mod spool;
pub mod stats;

pub use shutdown::Shutdown;

/// Bumped when what actor and learner exchange changes meaning; an actor
/// of another version is refused at join.
pub const PROTOCOL_VERSION: u32 = 4;

/// The shared secret actors present: the first line of `file`, or else
/// the `CPL_TOKEN` environment variable; `None` if neither is set.
pub fn read_token(file: Option<&std::path::Path>) -> std::io::Result<Option<String>> {
    match file {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| std::io::Error::new(e.kind(), format!("reading the token file {}: {e}", p.display())))?;
            let token = text.lines().next().unwrap_or("").trim().to_string();
            if token.is_empty() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("the token file {} is empty", p.display()),
                ));
            }
            Ok(Some(token))
        }
        None => Ok(std::env::var("CPL_TOKEN").ok().map(|t| t.trim().to_string()).filter(|t| !t.is_empty())),
    }
}

/// Which transport carried something (for stats and logs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransportKind {
    InProcess,
    Shm,
    Grpc,
}

impl TransportKind {
    pub const ALL: [TransportKind; 3] = [TransportKind::InProcess, TransportKind::Shm, TransportKind::Grpc];

    pub fn name(self) -> &'static str {
        match self {
            TransportKind::InProcess => "in_process",
            TransportKind::Shm => "shm",
            TransportKind::Grpc => "grpc",
        }
    }
}

impl std::fmt::Display for TransportKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Who played an episode, and which of its episodes it is.
///
/// `incarnation` is drawn at random when an actor process starts, so it
/// names that process's life uniquely; `seq` counts its episodes from 0.
/// The learner drops an episode whose `(incarnation, seq)` it has seen
/// (a resend after a reconnect). `actor` is the id the learner assigned at
/// join: a label for stats and logs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Origin {
    pub actor: u32,
    pub incarnation: u64,
    pub seq: u64,
}

/// An episode on its way to the learner.
#[derive(Clone, Debug, PartialEq)]
pub struct Envelope {
    pub origin: Origin,
    pub episode: Episode,
}

impl Envelope {
    /// Bytes of the origin header in front of the episode.
    pub const HEADER: usize = 4 + 8 + 8;

    /// Appends the origin, then the episode in [`crate::codec`]'s format.
    pub fn encode(&self, out: &mut Vec<u8>) {
        out.reserve(Self::HEADER + encoded_len(&self.episode));
        out.extend_from_slice(&self.origin.actor.to_le_bytes());
        out.extend_from_slice(&self.origin.incarnation.to_le_bytes());
        out.extend_from_slice(&self.origin.seq.to_le_bytes());
        encode_episode(&self.episode, out);
    }

    pub fn encoded_len(&self) -> usize {
        Self::HEADER + encoded_len(&self.episode)
    }

    /// Decodes an envelope that fills `bytes` exactly.
    pub fn decode(bytes: &[u8]) -> Result<Envelope, CodecError> {
        let mut r = Reader::new(bytes);
        let origin = Origin { actor: r.u32("actor")?, incarnation: r.u64("incarnation")?, seq: r.u64("seq")? };
        let episode = read_episode(&mut r)?;
        if r.remaining() != 0 {
            return Err(CodecError::LeftOver(r.remaining()));
        }
        Ok(Envelope { origin, episode })
    }
}

/// A broadcast of the learner's agent network.
#[derive(Clone, Debug, PartialEq)]
pub struct Weights {
    /// The learner's update count when they were taken; increases with
    /// every broadcast.
    pub version: u64,
    /// Curriculum stage the actors should now produce episodes for.
    pub stage: u8,
    /// Agents per episode in this stage (1 in stage 1).
    pub agents: usize,
    /// Exploration rate the actors should use.
    pub epsilon: f32,
    /// The agent network as a safetensors file, weights named `agent.*`.
    pub safetensors: Arc<Vec<u8>>,
}

/// What an actor needs to know to play for a run, besides the weights:
/// the learner sends it at join, so an actor needs only an address.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// The run's name (iceoryx2 service names include it).
    pub run: String,
    /// Side of the square training worlds.
    pub size: u32,
    pub density_min: f64,
    pub density_max: f64,
    /// Step cap of an episode.
    pub max_steps: u32,
    /// Observation shapes; `index_width` is the stage-2/3 team size.
    pub layout: ObsLayout,
    pub model: AgentNetConfig,
    /// Stage 1: steps an episode runs on after the arrival.
    pub stage1_linger: u32,
    /// Stage 1's obstacle density range (the run's own range unless its
    /// config gives stage 1 another).
    pub stage1_density_min: f64,
    pub stage1_density_max: f64,
    /// Actors start every agent's LSTM state afresh every this many steps
    /// of an episode (0: never, the paper's execution).
    pub lstm_reset: u32,
    /// The run's seed; an actor derives its worlds' seed from it, its id
    /// and its incarnation.
    pub seed: u64,
    /// Episodes older than this many weight versions are dropped.
    pub max_policy_lag: u64,
    /// How the worlds settle agents asking for one cell.
    #[serde(default)]
    pub vertex_rule: crate::env::VertexRule,
    /// Of the actors' exploratory actions, the fraction that take a move
    /// along a shortest path to the agent's own goal rather than a uniform
    /// legal one (0: the paper's uniform exploration).
    #[serde(default)]
    pub explore_guide: f64,
    /// Arrived agents that step aside (not the paper's; 0: never): an agent
    /// on its goal with an agent off its own within `yield_radius` grid
    /// steps, this many steps running, takes one random legal move.
    #[serde(default)]
    pub yield_after: u32,
    /// See `yield_after`: 1 (the four neighbours) to 5 (the window's reach).
    #[serde(default = "default_yield_radius")]
    pub yield_radius: u32,
}

/// The widest `yield_radius`: the training window's reach (11 x 11 around
/// the agent), so an agent could see every agent that makes it yield.
pub const MAX_YIELD_RADIUS: u32 = 5;

fn default_yield_radius() -> u32 {
    1
}

impl RunSpec {
    /// A valid spec named `run` of the paper's shapes: 20x20 worlds at
    /// 0-30 % obstacles (stage 1's too), 256 steps, the default window and
    /// network, every option off. For tests, benches and examples, which
    /// change what they need with `RunSpec { field, ..RunSpec::example(run) }`.
    pub fn example(run: &str) -> RunSpec {
        RunSpec {
            run: run.into(),
            size: 20,
            density_min: 0.0,
            density_max: 0.3,
            max_steps: 256,
            layout: ObsLayout::default(),
            model: Default::default(),
            stage1_linger: 0,
            stage1_density_min: 0.0,
            stage1_density_max: 0.3,
            lstm_reset: 0,
            seed: 1,
            max_policy_lag: 10,
            vertex_rule: Default::default(),
            explore_guide: 0.0,
            yield_after: 0,
            yield_radius: 1,
        }
    }

    /// Whether an actor can play by this spec, checked by both transports
    /// as a spec arrives: the first field out of its range, named, with
    /// what it holds and what was expected.
    pub fn validate(&self) -> Result<(), SpecError> {
        let bad = |field: &'static str, value: String, expected: String| Err(SpecError { field, value, expected });
        let density = |lo: f64, hi: f64| 0.0 <= lo && lo <= hi && hi < 1.0;
        let range = |lo: f64, hi: f64| format!("{lo} to {hi}");
        let unit = "0 <= min <= max < 1".to_string();
        // The world's own limit: far past any training world (the learner's
        // is 128), short of a world whose allocation alone would hurt.
        let max_size = crate::world::MAX_SIDE;
        if !(2..=max_size).contains(&self.size) {
            return bad("size", self.size.to_string(), format!("2 to {max_size}"));
        }
        if !density(self.density_min, self.density_max) {
            return bad("density range", range(self.density_min, self.density_max), unit);
        }
        if !density(self.stage1_density_min, self.stage1_density_max) {
            return bad("stage-1 density range", range(self.stage1_density_min, self.stage1_density_max), unit);
        }
        if self.max_steps == 0 {
            return bad("max_steps", "0".into(), "at least 1".into());
        }
        let fov = self.layout.fov;
        if fov.is_multiple_of(2) || fov > crate::obs::MAX_TRAINING_FOV {
            return bad("fov", fov.to_string(), format!("an odd number up to {}", crate::obs::MAX_TRAINING_FOV));
        }
        if !(1..=256).contains(&self.layout.index_width) {
            return bad("index_width", self.layout.index_width.to_string(), "1 to 256".into());
        }
        if !(0.0..=1.0).contains(&self.explore_guide) {
            return bad("explore_guide", self.explore_guide.to_string(), "a fraction in [0, 1]".into());
        }
        if !(1..=MAX_YIELD_RADIUS).contains(&self.yield_radius) {
            return bad("yield_radius", self.yield_radius.to_string(), format!("1 to {MAX_YIELD_RADIUS}"));
        }
        Ok(())
    }
}

/// A [`RunSpec`] field out of its range: which, what it holds, and what
/// was expected (`size is 1: expected 2 to 1024`).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field} is {value}: expected {expected}")]
pub struct SpecError {
    pub field: &'static str,
    pub value: String,
    pub expected: String,
}

/// An actor asking to play.
#[derive(Clone, Debug, PartialEq)]
pub struct JoinRequest {
    /// Free text, for stats (a host name, a container name).
    pub name: String,
    pub incarnation: u64,
    /// The actor's [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// The actor's [`crate::obs::ENCODING_VERSION`]: how it renders windows.
    pub obs_encoding: u32,
}

impl JoinRequest {
    /// A join from this build: its protocol and observation encoding.
    pub fn new(name: impl Into<String>, incarnation: u64) -> JoinRequest {
        JoinRequest {
            name: name.into(),
            incarnation,
            protocol: PROTOCOL_VERSION,
            obs_encoding: crate::obs::ENCODING_VERSION,
        }
    }
}

/// A fresh incarnation: random, seeded from the clock and the process id,
/// so two actor processes (or two lives of one) never share one.
pub fn new_incarnation() -> u64 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    crate::Rng::new(t.as_nanos() as u64 ^ ((std::process::id() as u64) << 40)).next_u64()
}

/// The learner's answer to a join.
#[derive(Clone, Debug, PartialEq)]
pub struct JoinReply {
    pub actor: u32,
    pub spec: RunSpec,
}

/// Why the learner refused an actor.
#[derive(Debug, thiserror::Error, PartialEq, Eq, Clone)]
pub enum JoinError {
    #[error("protocol version {actor} is not the learner's {learner}")]
    Protocol { actor: u32, learner: u32 },
    #[error("observation encoding {actor} is not the learner's {learner}")]
    ObsEncoding { actor: u32, learner: u32 },
    #[error("the learner is shutting down")]
    ShuttingDown,
    #[error("the learner takes at most {max} actors at once (transport.max_actors), and that many are connected")]
    Full { max: usize },
    #[error("actor name {name:?}: {why}")]
    Name { name: String, why: &'static str },
}

/// The longest actor name a learner takes, in bytes.
pub const MAX_ACTOR_NAME: usize = 128;

/// Why `name` is no actor name, if it is not: at most [`MAX_ACTOR_NAME`]
/// bytes of printable characters.
pub fn check_actor_name(name: &str) -> Result<(), JoinError> {
    let bad = |why| Err(JoinError::Name { name: name.chars().take(40).collect(), why });
    if name.len() > MAX_ACTOR_NAME {
        return bad("longer than 128 bytes");
    }
    if name.chars().any(char::is_control) {
        return bad("holds control characters");
    }
    Ok(())
}

/// Why an episode was not taken into the replay.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RejectReason {
    /// Did not decode, fails [`Episode::validate`], has no steps, or claims
    /// positions or rewards the rules do not give ([`Episode::check_rules`]).
    Malformed,
    /// Decodes and is consistent, but not for this run: wrong agent count,
    /// grid size, stage.
    Mismatch,
    /// Played with weights more than `max_policy_lag` versions old.
    Stale,
    /// `(incarnation, seq)` seen before: a resend.
    Duplicate,
    /// From an actor id the learner never assigned.
    UnknownActor,
    /// Larger than the transport's message limit.
    Oversized,
}

impl RejectReason {
    pub const ALL: [RejectReason; 6] = [
        RejectReason::Malformed,
        RejectReason::Mismatch,
        RejectReason::Stale,
        RejectReason::Duplicate,
        RejectReason::UnknownActor,
        RejectReason::Oversized,
    ];

    pub fn name(self) -> &'static str {
        match self {
            RejectReason::Malformed => "malformed",
            RejectReason::Mismatch => "mismatch",
            RejectReason::Stale => "stale",
            RejectReason::Duplicate => "duplicate",
            RejectReason::UnknownActor => "unknown_actor",
            RejectReason::Oversized => "oversized",
        }
    }

    /// Whether the actor sent something broken (its fault, worth an error
    /// status), rather than something merely late or repeated.
    pub fn is_fault(self) -> bool {
        matches!(self, RejectReason::Malformed | RejectReason::Mismatch | RejectReason::UnknownActor | RejectReason::Oversized)
    }
}

/// The learner's answer to one episode. `Accepted` and `Rejected` are
/// final: the actor forgets the episode either way.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// On disk in the replay log, and queued for training.
    Accepted,
    Rejected { reason: RejectReason, detail: String },
    /// Not taken, through no fault of the episode (the learner is stopping
    /// or cannot write its log): keep it and send it again after a
    /// reconnect.
    Retry(String),
}

impl Verdict {
    pub fn rejected(reason: RejectReason, detail: impl Into<String>) -> Verdict {
        Verdict::Rejected { reason, detail: detail.into() }
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Clone)]
pub enum LinkError {
    #[error("shutting down")]
    Shutdown,
    #[error("refused by the learner: {0}")]
    Refused(String),
    #[error("the learner is gone: {0}")]
    Closed(String),
}

/// The actor's way out: takes episodes, stamps each with its [`Origin`],
/// and keeps it (in a bounded [`spool::Spool`]) until the learner answered.
pub trait EpisodeSink: Send {
    /// Hands `episode` over. Returns once it is queued for sending; waits
    /// while the spool is full, which is how a learner that is behind (or
    /// away) slows its actors down. `Err` only on shutdown or a refusal.
    fn send(&mut self, episode: Episode) -> Result<(), LinkError>;

    /// Waits until every episode sent so far has its verdict, up to
    /// `timeout`; returns how many are still waiting.
    fn flush(&mut self, timeout: Duration) -> usize;

    /// Tells the learner which weights version the actor now plays (stats).
    fn playing(&mut self, _version: u64) {}
}

/// The actor's way in: the newest weights.
pub trait WeightsSource: Send {
    /// The newest weights if their version is above `have`, waiting for the
    /// first broadcast when `have` is `None`. `Ok(None)`: nothing newer.
    fn latest(&mut self, have: Option<u64>) -> Result<Option<Arc<Weights>>, LinkError>;
}

/// Both of an actor's ends, as one connection to a learner provides them.
pub trait ActorLink: EpisodeSink + WeightsSource {}

impl<T: EpisodeSink + WeightsSource> ActorLink for T {}

/// The learner's intake, shared by every transport's receiving end.
/// Implemented by the learner; blocking calls (a transport running on an
/// async runtime calls them from a blocking task).
pub trait Ingest: Send + Sync {
    /// Admits an actor: checks its versions, assigns (or, for a known
    /// incarnation, returns) its id, and answers with the run's spec.
    fn join(&self, request: &JoinRequest, via: TransportKind) -> Result<JoinReply, JoinError>;

    /// Judges each episode and returns one verdict each, in order. An
    /// accepted episode is in the replay log, flushed to disk, before this
    /// returns. Blocks while the learner is behind (samples per insert).
    fn submit(&self, via: TransportKind, batch: Vec<Envelope>) -> Vec<Verdict>;

    /// Counts something a transport refused before it could decode it into
    /// an envelope (an oversized or undecodable message).
    fn refuse(&self, via: TransportKind, actor: Option<u32>, reason: RejectReason, detail: &str);

    /// The actor is alive and plays `version` (sent between episodes).
    fn heartbeat(&self, actor: u32, version: u64);

    /// The actor's connection ended (it may rejoin).
    fn left(&self, actor: u32);
}

/// Where the learner's replay log holds a record: the end of it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct LogMark {
    pub segment: u64,
    pub offset: u64,
}

/// An accepted episode on its way into the training loop.
#[derive(Clone, Debug, PartialEq)]
pub struct Arrival {
    pub envelope: Envelope,
    pub via: TransportKind,
    /// The end of its record in the replay log; `None` for an episode that
    /// was never logged (played in the learner's own thread).
    pub logged: Option<LogMark>,
}

/// The training loop's intake: what [`Ingest`] accepted, in log order.
pub trait EpisodeSource: Send {
    /// The next accepted episode, waiting up to `timeout`.
    fn recv(&mut self, timeout: Duration) -> Option<Arrival>;
}

/// The learner's way out.
pub trait WeightsPublisher: Send {
    /// Makes `weights` the newest for every actor of this transport,
    /// including those that join later.
    fn publish(&mut self, weights: Arc<Weights>) -> Result<(), LinkError>;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::EpisodeRecorder;
    use crate::{Env, Rng, WorldSpec};

    pub(crate) fn spec() -> RunSpec {
        RunSpec::example("r")
    }

    #[test]
    fn a_spec_out_of_range_is_refused_by_field() {
        assert_eq!(spec().validate(), Ok(()));
        let cases: [(RunSpec, &str); 10] = [
            (RunSpec { size: 1, ..spec() }, "size is 1: expected 2 to 1024"),
            (RunSpec { size: 1 << 20, ..spec() }, "size is 1048576"),
            (RunSpec { density_min: 0.4, ..spec() }, "density range is 0.4 to 0.3"),
            (RunSpec { density_max: f64::NAN, ..spec() }, "density range is 0 to NaN"),
            (RunSpec { stage1_density_max: 1.0, ..spec() }, "stage-1 density range is 0 to 1"),
            (RunSpec { max_steps: 0, ..spec() }, "max_steps is 0"),
            (RunSpec { layout: ObsLayout::new(10, 8), ..spec() }, "fov is 10: expected an odd number up to 63"),
            (RunSpec { layout: ObsLayout::new(11, 0), ..spec() }, "index_width is 0"),
            (RunSpec { explore_guide: 1.5, ..spec() }, "explore_guide is 1.5: expected a fraction in [0, 1]"),
            (RunSpec { yield_radius: 0, ..spec() }, "yield_radius is 0: expected 1 to 5"),
        ];
        for (bad, says) in cases {
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.starts_with(says), "{e}");
        }
    }

    #[test]
    fn an_envelope_round_trips_and_refuses_trailing_bytes() {
        let inst = WorldSpec { width: 6, height: 5, density: 0.2, agents: 2 }.generate(&mut Rng::new(3)).unwrap();
        let mut env = Env::new(&inst, 4);
        let mut rec = EpisodeRecorder::new(&env, 7, 2);
        while !env.is_done() {
            let step = env.step(&[crate::Action::Stay, crate::Action::Stay]);
            rec.record(&[crate::Action::Stay, crate::Action::Stay], &env, step.team_reward);
        }
        let e = Envelope { origin: Origin { actor: 3, incarnation: 99, seq: 12 }, episode: rec.finish(&env) };
        let mut bytes = Vec::new();
        e.encode(&mut bytes);
        assert_eq!(bytes.len(), e.encoded_len());
        assert_eq!(Envelope::decode(&bytes).unwrap(), e);
        bytes.push(0);
        assert!(Envelope::decode(&bytes).unwrap_err().to_string().contains("1 bytes left over"));
        assert!(Envelope::decode(&bytes[..10]).unwrap_err().to_string().contains("incarnation"));
    }
}
