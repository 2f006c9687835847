//! The thin mapping between the generated wire types ([`super::proto`]) and
//! the domain types of [`crate::transport`], so the generated types stay at
//! the edge: the learner and the actor never see them.
//!
//! Going out (domain to wire) cannot fail. Coming in, every number that the
//! domain keeps narrower than the wire is range-checked, and episodes are
//! decoded with the one codec ([`crate::codec`]).

use super::proto as pb;
use crate::codec::{decode_episode, encode_episode};
use crate::env::VertexRule;
use crate::nets::AgentNetConfig;
use crate::obs::ObsLayout;
use crate::transport::stats::{ActorInfo, LagBucket, StatsSnapshot, TransportStats};
use crate::transport::{
    Envelope, JoinReply, JoinRequest, Origin, RejectReason, RunSpec, TransportKind, Verdict, Weights,
};
use std::sync::Arc;

/// Bytes of weights per [`pb::WeightsChunk`]: well under gRPC's default
/// 4 MiB message limit, large enough that the per-message cost is noise.
pub const WEIGHTS_CHUNK: usize = 1 << 20;

/// The largest weights file a client reassembles; a header announcing more
/// is refused before anything is reserved.
pub const MAX_WEIGHTS_BYTES: u64 = 1 << 30;

/// Something arrived that does not map onto the domain types.
#[derive(Debug, thiserror::Error, PartialEq, Eq, Clone)]
pub enum ConvertError {
    #[error("the join reply carries no run spec")]
    MissingSpec,
    #[error("the run spec's model_json is not an agent network config: {0}")]
    ModelJson(String),
    #[error("the run spec's vertex_rule: {0}")]
    VertexRule(String),
    #[error("the run spec's {0}")]
    Spec(#[from] crate::transport::SpecError),
    #[error("{field} is {value}, more than it can be")]
    OutOfRange { field: &'static str, value: u64 },
    #[error("the ack for seq {seq} has verdict {value}, which is not a verdict this side knows")]
    UnknownVerdict { seq: u64, value: i32 },
    #[error("weights chunk of version {version}: {detail}")]
    Chunk { version: u64, detail: String },
}

fn narrow<T: TryFrom<u64>>(field: &'static str, value: u64) -> Result<T, ConvertError> {
    T::try_from(value).map_err(|_| ConvertError::OutOfRange { field, value })
}

// ------------------------------------------------------------------ join

impl From<&JoinRequest> for pb::JoinRequest {
    fn from(r: &JoinRequest) -> Self {
        pb::JoinRequest {
            name: r.name.clone(),
            incarnation: r.incarnation,
            protocol: r.protocol,
            obs_encoding: r.obs_encoding,
        }
    }
}

impl From<pb::JoinRequest> for JoinRequest {
    fn from(r: pb::JoinRequest) -> Self {
        JoinRequest { name: r.name, incarnation: r.incarnation, protocol: r.protocol, obs_encoding: r.obs_encoding }
    }
}

impl From<&JoinReply> for pb::JoinReply {
    fn from(r: &JoinReply) -> Self {
        let s = &r.spec;
        // An AgentNetConfig is plain data (no maps with non-string keys, no
        // non-finite floats), so serialising it cannot fail.
        let model_json = serde_json::to_string(&s.model).unwrap_or_default();
        pb::JoinReply {
            actor_id: r.actor,
            spec: Some(pb::RunSpec {
                run: s.run.clone(),
                size: s.size,
                density_min: s.density_min,
                density_max: s.density_max,
                max_steps: s.max_steps,
                fov: s.layout.fov as u32,
                index_width: s.layout.index_width as u32,
                heuristic_channels: s.layout.heuristic_channels,
                heuristic_vector: s.layout.heuristic_vector,
                stopped_vector: s.layout.stopped_vector,
                model_json,
                stage1_linger: s.stage1_linger,
                stage1_density_min: s.stage1_density_min,
                stage1_density_max: s.stage1_density_max,
                lstm_reset: s.lstm_reset,
                seed: s.seed,
                max_policy_lag: s.max_policy_lag,
                vertex_rule: s.vertex_rule.name().to_string(),
                explore_guide: s.explore_guide,
                yield_after: s.yield_after,
                yield_radius: s.yield_radius,
            }),
            // The server's limit, not the run's: the service fills it in.
            max_episode_bytes: 0,
        }
    }
}

impl TryFrom<pb::JoinReply> for JoinReply {
    type Error = ConvertError;

    fn try_from(r: pb::JoinReply) -> Result<Self, ConvertError> {
        let s = r.spec.ok_or(ConvertError::MissingSpec)?;
        let model: AgentNetConfig =
            serde_json::from_str(&s.model_json).map_err(|e| ConvertError::ModelJson(e.to_string()))?;
        let vertex_rule = match s.vertex_rule.as_str() {
            "" => VertexRule::default(),
            name => name.parse().map_err(ConvertError::VertexRule)?,
        };
        let reply = JoinReply {
            actor: r.actor_id,
            spec: RunSpec {
                run: s.run,
                size: s.size,
                density_min: s.density_min,
                density_max: s.density_max,
                max_steps: s.max_steps,
                layout: ObsLayout {
                    fov: narrow("fov", s.fov.into())?,
                    index_width: narrow("index_width", s.index_width.into())?,
                    heuristic_channels: s.heuristic_channels,
                    heuristic_vector: s.heuristic_vector,
                    stopped_vector: s.stopped_vector,
                },
                model,
                stage1_linger: s.stage1_linger,
                stage1_density_min: s.stage1_density_min,
                stage1_density_max: s.stage1_density_max,
                lstm_reset: s.lstm_reset,
                seed: s.seed,
                max_policy_lag: s.max_policy_lag,
                vertex_rule,
                explore_guide: s.explore_guide,
                yield_after: s.yield_after,
                // proto3's default: a peer that does not know the field.
                yield_radius: if s.yield_radius == 0 { 1 } else { s.yield_radius },
            },
        };
        reply.spec.validate().map_err(ConvertError::Spec)?;
        Ok(reply)
    }
}

// -------------------------------------------------------------- episodes

/// The wire form of a stamped episode.
pub fn episode_to_pb(e: &Envelope) -> pb::Episode {
    let mut body = Vec::new();
    encode_episode(&e.episode, &mut body);
    pb::Episode {
        actor_id: e.origin.actor,
        incarnation: e.origin.incarnation,
        seq: e.origin.seq,
        weights_version: e.episode.weights_version,
        stage: e.episode.stage.into(),
        body,
    }
}

/// Decodes an episode's body; the header fields must agree with it (a
/// disagreement is as malformed as a body that does not decode).
pub fn envelope_from_pb(e: &pb::Episode) -> Result<Envelope, String> {
    let episode = decode_episode(&e.body).map_err(|e| e.to_string())?;
    if episode.weights_version != e.weights_version || u32::from(episode.stage) != e.stage {
        return Err(format!(
            "header says weights version {} stage {}, the body {} and {}",
            e.weights_version, e.stage, episode.weights_version, episode.stage
        ));
    }
    Ok(Envelope { origin: Origin { actor: e.actor_id, incarnation: e.incarnation, seq: e.seq }, episode })
}

pub fn reason_to_pb(r: RejectReason) -> pb::Verdict {
    match r {
        RejectReason::Malformed => pb::Verdict::Malformed,
        RejectReason::Mismatch => pb::Verdict::Mismatch,
        RejectReason::Stale => pb::Verdict::Stale,
        RejectReason::Duplicate => pb::Verdict::Duplicate,
        RejectReason::UnknownActor => pb::Verdict::UnknownActor,
        RejectReason::Oversized => pb::Verdict::Oversized,
    }
}

pub fn ack(seq: u64, v: &Verdict) -> pb::Ack {
    match v {
        Verdict::Accepted => pb::Ack { seq, verdict: pb::Verdict::Accepted.into(), detail: String::new() },
        Verdict::Rejected { reason, detail } => {
            pb::Ack { seq, verdict: reason_to_pb(*reason).into(), detail: detail.clone() }
        }
        Verdict::Retry(why) => pb::Ack { seq, verdict: pb::Verdict::Retry.into(), detail: why.clone() },
    }
}

pub fn verdict_from_ack(a: &pb::Ack) -> Result<Verdict, ConvertError> {
    let unknown = ConvertError::UnknownVerdict { seq: a.seq, value: a.verdict };
    let reason = match pb::Verdict::try_from(a.verdict).map_err(|_| unknown.clone())? {
        pb::Verdict::Accepted => return Ok(Verdict::Accepted),
        pb::Verdict::Retry => return Ok(Verdict::Retry(a.detail.clone())),
        pb::Verdict::Unspecified => return Err(unknown),
        pb::Verdict::Stale => RejectReason::Stale,
        pb::Verdict::Duplicate => RejectReason::Duplicate,
        pb::Verdict::Malformed => RejectReason::Malformed,
        pb::Verdict::Mismatch => RejectReason::Mismatch,
        pb::Verdict::UnknownActor => RejectReason::UnknownActor,
        pb::Verdict::Oversized => RejectReason::Oversized,
    };
    Ok(Verdict::Rejected { reason, detail: a.detail.clone() })
}

pub fn reason_from_name(name: &str) -> Option<RejectReason> {
    RejectReason::ALL.into_iter().find(|r| r.name() == name)
}

// --------------------------------------------------------------- weights

/// A broadcast cut into chunks of at most `chunk` bytes (at least one
/// chunk, empty for an empty file), made as they are taken so only one
/// chunk's copy exists at a time.
pub fn weights_chunks(w: &Weights, chunk: usize) -> impl Iterator<Item = pb::WeightsChunk> + '_ {
    let total = w.safetensors.len();
    let chunk = chunk.max(1);
    let count = total.div_ceil(chunk).max(1);
    (0..count).map(move |i| {
        let (offset, end) = (i * chunk, ((i + 1) * chunk).min(total));
        pb::WeightsChunk {
            version: w.version,
            stage: w.stage.into(),
            agents: w.agents as u32,
            epsilon: w.epsilon,
            total_bytes: total as u64,
            offset: offset as u64,
            data: w.safetensors[offset..end].to_vec(),
            last: i + 1 == count,
        }
    })
}

/// Puts a broadcast back together from its chunks. A chunk that does not
/// continue the broadcast under way starts over (a new version, or the
/// first chunk after a reconnect); inconsistent sizes are errors.
#[derive(Default)]
pub struct WeightsAssembler {
    partial: Option<(pb::WeightsChunk, Vec<u8>)>,
}

impl WeightsAssembler {
    /// Takes the next chunk; `Some` once a broadcast is complete.
    pub fn push(&mut self, mut c: pb::WeightsChunk) -> Result<Option<Weights>, ConvertError> {
        // What is kept of `c` is its header.
        let mut piece = std::mem::take(&mut c.data);
        let fail = |detail: String| ConvertError::Chunk { version: c.version, detail };
        if c.total_bytes > MAX_WEIGHTS_BYTES {
            return Err(fail(format!("announces {} bytes, more than the {MAX_WEIGHTS_BYTES} accepted", c.total_bytes)));
        }
        if c.offset == 0 {
            let data = Vec::with_capacity(c.total_bytes as usize);
            self.partial = Some((c.clone(), data));
        }
        let Some((head, data)) = self.partial.as_mut() else {
            return Err(fail(format!("starts at offset {} with no broadcast under way", c.offset)));
        };
        if head.version != c.version || head.total_bytes != c.total_bytes || data.len() as u64 != c.offset {
            let detail = format!(
                "offset {} of {} bytes does not continue version {} at {} of {}",
                c.offset,
                c.total_bytes,
                head.version,
                data.len(),
                head.total_bytes
            );
            self.partial = None;
            return Err(fail(detail));
        }
        if (data.len() + piece.len()) as u64 > c.total_bytes {
            self.partial = None;
            return Err(fail(format!("data runs past the announced {} bytes", c.total_bytes)));
        }
        data.append(&mut piece);
        if !c.last {
            return Ok(None);
        }
        let Some((head, data)) = self.partial.take() else { return Ok(None) };
        if data.len() as u64 != head.total_bytes {
            return Err(fail(format!("last chunk ends at {} of {} bytes", data.len(), head.total_bytes)));
        }
        Ok(Some(Weights {
            version: head.version,
            stage: narrow("stage", head.stage.into())?,
            agents: narrow("agents", head.agents.into())?,
            epsilon: head.epsilon,
            safetensors: Arc::new(data),
        }))
    }
}

// ----------------------------------------------------------------- stats

pub fn transport_to_pb(k: Option<TransportKind>) -> pb::Transport {
    match k {
        None => pb::Transport::Unspecified,
        Some(TransportKind::InProcess) => pb::Transport::InProcess,
        Some(TransportKind::Shm) => pb::Transport::Shm,
        Some(TransportKind::Grpc) => pb::Transport::Grpc,
    }
}

/// Unknown values (a newer learner) read as "not set".
pub fn transport_from_pb(v: i32) -> Option<TransportKind> {
    match pb::Transport::try_from(v).ok()? {
        pb::Transport::Unspecified => None,
        pb::Transport::InProcess => Some(TransportKind::InProcess),
        pb::Transport::Shm => Some(TransportKind::Shm),
        pb::Transport::Grpc => Some(TransportKind::Grpc),
    }
}

/// Builds `$ty` from `$src`: the listed fields, which have the same name
/// and type on both sides (and are `Copy` when `$src` is a borrow), moved
/// or copied over; then the fields that need a mapping. Both directions of
/// a message list their fields once each, so a field left out fails to
/// compile rather than travelling as zero.
macro_rules! mirror {
    ($($ty:ident)::+ { $src:ident.[$($f:ident),*] $(; $($rest:tt)*)? }) => {
        $($ty)::+ { $($f: $src.$f,)* $($($rest)*)? }
    };
}

impl From<&StatsSnapshot> for pb::StatsReply {
    fn from(s: &StatsSnapshot) -> Self {
        mirror!(pb::StatsReply { s.[finished, episodes, env_steps, updates, updates_per_sec, run_seconds, success_rate,
            success_window, loss, q_mean, replay_episodes, replay_bytes, weights_version, acknowledged];
            run: s.run.clone(),
            stage: s.stage.into(),
            transports: s.transports.iter().map(|t| mirror!(pb::TransportStats {
                t.[episodes, bytes, episodes_per_sec, mb_per_sec]; kind: transport_to_pb(t.kind).into() })).collect(),
            policy_lag: s.policy_lag.iter().map(|b| mirror!(pb::LagBucket { b.[max_lag, count] })).collect(),
            rejected: s.rejected.iter().map(|(r, n)| pb::RejectedCount { reason: r.name().to_string(), count: *n }).collect(),
            actors: s.actors.iter().map(|a| mirror!(pb::ActorInfo {
                a.[id, alive, last_seen_secs_ago, episodes, episodes_per_sec, playing_version];
                name: a.name.clone(),
                transport: transport_to_pb(a.transport).into() })).collect(),
        })
    }
}

impl TryFrom<pb::StatsReply> for StatsSnapshot {
    type Error = ConvertError;

    /// Reasons this side does not know (a newer learner) are left out.
    fn try_from(s: pb::StatsReply) -> Result<Self, ConvertError> {
        Ok(mirror!(StatsSnapshot { s.[run, finished, episodes, env_steps, updates, updates_per_sec, run_seconds,
            success_rate, success_window, loss, q_mean, replay_episodes, replay_bytes, weights_version, acknowledged];
            stage: narrow("stage", s.stage.into())?,
            transports: s.transports.into_iter().map(|t| mirror!(TransportStats {
                t.[episodes, bytes, episodes_per_sec, mb_per_sec]; kind: transport_from_pb(t.kind) })).collect(),
            policy_lag: s.policy_lag.into_iter().map(|b| mirror!(LagBucket { b.[max_lag, count] })).collect(),
            rejected: s.rejected.into_iter().filter_map(|r| Some((reason_from_name(&r.reason)?, r.count))).collect(),
            actors: s.actors.into_iter().map(|a| mirror!(ActorInfo {
                a.[id, name, alive, last_seen_secs_ago, episodes, episodes_per_sec, playing_version];
                transport: transport_from_pb(a.transport) })).collect(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(bytes: usize) -> Weights {
        let data = (0..bytes).map(|i| i as u8).collect();
        Weights { version: 3, stage: 2, agents: 4, epsilon: 0.5, safetensors: Arc::new(data) }
    }

    fn reassemble(chunks: impl IntoIterator<Item = pb::WeightsChunk>) -> Result<Option<Weights>, ConvertError> {
        let mut a = WeightsAssembler::default();
        let mut out = None;
        for c in chunks {
            out = a.push(c)?;
        }
        Ok(out)
    }

    #[test]
    fn weights_survive_chunking_at_every_boundary() {
        for bytes in [0, 1, 9, 10, 11, 30] {
            let w = weights(bytes);
            let chunks: Vec<_> = weights_chunks(&w, 10).collect();
            assert_eq!(chunks.len(), bytes.div_ceil(10).max(1), "{bytes} bytes");
            assert!(chunks.iter().all(|c| c.data.len() <= 10));
            assert_eq!(chunks.iter().filter(|c| c.last).count(), 1);
            assert_eq!(reassemble(chunks).unwrap(), Some(w));
        }
    }

    #[test]
    fn a_gap_a_lie_about_the_size_or_a_huge_announcement_is_refused() {
        let w = weights(30);
        let mut gap: Vec<_> = weights_chunks(&w, 10).collect();
        gap.remove(1);
        assert!(matches!(reassemble(gap), Err(ConvertError::Chunk { version: 3, .. })));
        let mut long: Vec<_> = weights_chunks(&w, 10).collect();
        long[2].data.push(0);
        assert!(reassemble(long).unwrap_err().to_string().contains("past the announced 30 bytes"));
        let mut huge: Vec<_> = weights_chunks(&w, 10).collect();
        huge[0].total_bytes = MAX_WEIGHTS_BYTES + 1;
        assert!(reassemble(huge).is_err());
        // A new broadcast after a broken one starts over.
        let mut a = WeightsAssembler::default();
        let chunks: Vec<_> = weights_chunks(&w, 10).collect();
        a.push(chunks[0].clone()).unwrap();
        assert_eq!(reassemble(chunks).unwrap(), Some(w));
    }

    #[test]
    fn a_join_reply_round_trips_and_a_bad_model_is_named() {
        let reply = JoinReply {
            actor: 7,
            spec: RunSpec {
                run: "r".into(),
                size: 10,
                density_min: 0.1,
                density_max: 0.3,
                max_steps: 64,
                layout: ObsLayout {
                    heuristic_channels: true,
                    heuristic_vector: true,
                    stopped_vector: true,
                    ..ObsLayout::new(9, 4)
                },
                model: AgentNetConfig::default(),
                stage1_linger: 2,
                stage1_density_min: 0.05,
                stage1_density_max: 0.25,
                lstm_reset: 24,
                seed: 5,
                max_policy_lag: 3,
                vertex_rule: VertexRule::LowestIndex,
                explore_guide: 0.25,
                yield_after: 4,
                yield_radius: 5,
            },
        };
        let wire = pb::JoinReply::from(&reply);
        assert_eq!(JoinReply::try_from(wire.clone()).unwrap(), reply);
        let mut bad = wire.clone();
        bad.spec.as_mut().unwrap().model_json = "{\"layers\": 3}".into();
        assert!(matches!(JoinReply::try_from(bad), Err(ConvertError::ModelJson(_))));
        // A learner that predates the field sends no rule: the default.
        let mut old = wire.clone();
        old.spec.as_mut().unwrap().vertex_rule.clear();
        assert_eq!(JoinReply::try_from(old).unwrap().spec.vertex_rule, VertexRule::StopAll);
        let mut bad = wire.clone();
        bad.spec.as_mut().unwrap().vertex_rule = "first".into();
        let e = JoinReply::try_from(bad).unwrap_err().to_string();
        assert_eq!(e, "the run spec's vertex_rule: unknown vertex rule 'first': expected stop-all or lowest-index");
        // A learner that predates the yield rule sends neither field: off, radius 1.
        let mut old = wire.clone();
        (old.spec.as_mut().unwrap().yield_after, old.spec.as_mut().unwrap().yield_radius) = (0, 0);
        let spec = JoinReply::try_from(old).unwrap().spec;
        assert_eq!((spec.yield_after, spec.yield_radius), (0, 1));
        let mut bad = wire.clone();
        bad.spec.as_mut().unwrap().yield_radius = 6;
        let e = JoinReply::try_from(bad).unwrap_err().to_string();
        assert_eq!(e, "the run spec's yield_radius is 6: expected 1 to 5");
        for guide in [1.5, -0.1, f64::NAN] {
            let mut bad = wire.clone();
            bad.spec.as_mut().unwrap().explore_guide = guide;
            let e = JoinReply::try_from(bad).unwrap_err().to_string();
            assert_eq!(e, format!("the run spec's explore_guide is {guide}: expected a fraction in [0, 1]"));
        }
    }

    #[test]
    fn every_rejection_survives_an_ack() {
        for reason in RejectReason::ALL {
            let v = Verdict::rejected(reason, "why");
            assert_eq!(verdict_from_ack(&ack(4, &v)).unwrap(), v);
            assert_eq!(reason_from_name(reason.name()), Some(reason));
        }
        assert_eq!(verdict_from_ack(&ack(4, &Verdict::Accepted)).unwrap(), Verdict::Accepted);
        let unknown = pb::Ack { seq: 4, verdict: 99, detail: String::new() };
        assert!(verdict_from_ack(&unknown).is_err());
    }
}
