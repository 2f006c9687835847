//! The small byte formats of the shm services (little-endian). Every
//! decoder takes bytes a peer wrote and returns `Err` on anything short or
//! unknown; none panics.
//!
//! - join request: `protocol u32, obs_encoding u32, incarnation u64, name utf-8`
//! - join response: `0, actor u32, max_episode_bytes u64, RunSpec JSON` or `1, JoinError text`
//! - episode request: [`Envelope::encode`](crate::transport::Envelope::encode)'s bytes
//! - episode response: `0` (accepted) or `1, reason u8, detail utf-8`
//! - heartbeat request: `actor u32, incarnation u64, version u64`
//! - heartbeat response: `0` (known) or `1` (unknown: rejoin)
//! - weights sample: `version u64, stage u8, agents u32, epsilon f32, safetensors`

use std::sync::Arc;

use crate::transport::{JoinReply, JoinRequest, RejectReason, RunSpec, SpecError, Verdict, Weights};

/// Why bytes a peer wrote are not the message they should be.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum WireError {
    #[error("{len} bytes end before the {what}")]
    Short { len: usize, what: &'static str },
    /// The run spec's JSON does not parse (serde's message).
    #[error("run spec: {0}")]
    SpecJson(String),
    #[error("run spec: {0}")]
    Spec(#[from] SpecError),
    #[error("join reply of unknown kind {0}")]
    JoinKind(u8),
    #[error("empty join reply")]
    EmptyJoinReply,
    #[error("unknown reject reason {0}")]
    RejectReason(u8),
    #[error("verdict of {len} bytes starting {first:?}")]
    Verdict { len: usize, first: Option<u8> },
    #[error("heartbeat of {0} bytes, not {HEARTBEAT_LEN}")]
    HeartbeatLen(usize),
}

/// Verdict details are cut to this many bytes: the response slots are small.
pub const MAX_DETAIL: usize = 200;
/// The largest verdict response.
pub const MAX_VERDICT: usize = 2 + MAX_DETAIL;
/// The largest join response (the run spec's JSON is well under it).
pub const MAX_JOIN_REPLY: usize = 16 << 10;
pub const HEARTBEAT_LEN: usize = 4 + 8 + 8;
pub const WEIGHTS_HEADER: usize = 8 + 1 + 4 + 4;

fn take<const N: usize>(b: &[u8], at: usize, what: &'static str) -> Result<[u8; N], WireError> {
    b.get(at..at + N).and_then(|s| s.try_into().ok()).ok_or(WireError::Short { len: b.len(), what })
}

fn u32_at(b: &[u8], at: usize, what: &'static str) -> Result<u32, WireError> {
    take::<4>(b, at, what).map(u32::from_le_bytes)
}

fn u64_at(b: &[u8], at: usize, what: &'static str) -> Result<u64, WireError> {
    take::<8>(b, at, what).map(u64::from_le_bytes)
}

pub fn encode_join_request(r: &JoinRequest, out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&r.protocol.to_le_bytes());
    out.extend_from_slice(&r.obs_encoding.to_le_bytes());
    out.extend_from_slice(&r.incarnation.to_le_bytes());
    out.extend_from_slice(r.name.as_bytes());
}

pub fn decode_join_request(b: &[u8]) -> Result<JoinRequest, WireError> {
    Ok(JoinRequest {
        protocol: u32_at(b, 0, "protocol")?,
        obs_encoding: u32_at(b, 4, "observation encoding")?,
        incarnation: u64_at(b, 8, "incarnation")?,
        name: String::from_utf8_lossy(&b[16..]).into_owned(),
    })
}

/// What an actor learns at join besides the [`JoinReply`].
#[derive(Clone, Debug, PartialEq)]
pub struct Joined {
    pub reply: JoinReply,
    pub max_episode_bytes: usize,
}

pub fn encode_join_reply(reply: &Result<Joined, String>, out: &mut Vec<u8>) {
    out.clear();
    match reply {
        Ok(j) => match serde_json::to_vec(&j.reply.spec) {
            Ok(json) => {
                out.push(0);
                out.extend_from_slice(&j.reply.actor.to_le_bytes());
                out.extend_from_slice(&(j.max_episode_bytes as u64).to_le_bytes());
                out.extend_from_slice(&json);
            }
            Err(e) => {
                out.push(1);
                out.extend_from_slice(format!("the learner could not encode its run spec: {e}").as_bytes());
            }
        },
        Err(text) => {
            out.push(1);
            out.extend_from_slice(text.as_bytes());
        }
    }
    if out.len() > MAX_JOIN_REPLY {
        let n = out.len();
        out.clear();
        out.push(1);
        out.extend_from_slice(
            format!("the join reply of {n} bytes is over the shm limit of {MAX_JOIN_REPLY}").as_bytes(),
        );
    }
}

/// `Ok(Err(text))`: the learner refused.
pub fn decode_join_reply(b: &[u8]) -> Result<Result<Joined, String>, WireError> {
    match b.first() {
        Some(0) => {
            let actor = u32_at(b, 1, "actor id")?;
            let max = u64_at(b, 5, "episode limit")?;
            let spec: RunSpec = serde_json::from_slice(&b[13..]).map_err(|e| WireError::SpecJson(e.to_string()))?;
            spec.validate()?;
            Ok(Ok(Joined { reply: JoinReply { actor, spec }, max_episode_bytes: max as usize }))
        }
        Some(1) => Ok(Err(String::from_utf8_lossy(&b[1..]).into_owned())),
        Some(&t) => Err(WireError::JoinKind(t)),
        None => Err(WireError::EmptyJoinReply),
    }
}

fn reason_code(r: RejectReason) -> u8 {
    RejectReason::ALL.iter().position(|&x| x == r).unwrap_or(0) as u8
}

pub fn encode_verdict(v: &Verdict, out: &mut Vec<u8>) {
    out.clear();
    let detail = match v {
        Verdict::Accepted => {
            out.push(0);
            return;
        }
        Verdict::Rejected { reason, detail } => {
            out.extend_from_slice(&[1, reason_code(*reason)]);
            detail
        }
        Verdict::Retry(why) => {
            out.push(2);
            why
        }
    };
    let mut cut = detail.len().min(MAX_DETAIL);
    while !detail.is_char_boundary(cut) {
        cut -= 1;
    }
    out.extend_from_slice(&detail.as_bytes()[..cut]);
}

pub fn decode_verdict(b: &[u8]) -> Result<Verdict, WireError> {
    match b {
        [0] => Ok(Verdict::Accepted),
        [1, code, detail @ ..] => {
            let reason =
                *RejectReason::ALL.get(*code as usize).ok_or(WireError::RejectReason(*code))?;
            Ok(Verdict::rejected(reason, String::from_utf8_lossy(detail)))
        }
        [2, why @ ..] => Ok(Verdict::Retry(String::from_utf8_lossy(why).into_owned())),
        _ => Err(WireError::Verdict { len: b.len(), first: b.first().copied() }),
    }
}

/// A heartbeat: who, which life, which weights version it plays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    pub actor: u32,
    pub incarnation: u64,
    pub version: u64,
}

impl Heartbeat {
    pub fn encode(&self) -> [u8; HEARTBEAT_LEN] {
        let mut b = [0; HEARTBEAT_LEN];
        b[..4].copy_from_slice(&self.actor.to_le_bytes());
        b[4..12].copy_from_slice(&self.incarnation.to_le_bytes());
        b[12..].copy_from_slice(&self.version.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8]) -> Result<Heartbeat, WireError> {
        if b.len() != HEARTBEAT_LEN {
            return Err(WireError::HeartbeatLen(b.len()));
        }
        Ok(Heartbeat {
            actor: u32_at(b, 0, "actor")?,
            incarnation: u64_at(b, 4, "incarnation")?,
            version: u64_at(b, 12, "version")?,
        })
    }
}

/// The header in front of the safetensors bytes of a weights sample.
pub fn weights_header(w: &Weights) -> [u8; WEIGHTS_HEADER] {
    let mut b = [0; WEIGHTS_HEADER];
    b[..8].copy_from_slice(&w.version.to_le_bytes());
    b[8] = w.stage;
    b[9..13].copy_from_slice(&(w.agents as u32).to_le_bytes());
    b[13..17].copy_from_slice(&w.epsilon.to_le_bytes());
    b
}

pub fn weights_version(b: &[u8]) -> Result<u64, WireError> {
    u64_at(b, 0, "weights version")
}

pub fn decode_weights(b: &[u8]) -> Result<Weights, WireError> {
    Ok(Weights {
        version: weights_version(b)?,
        stage: take::<1>(b, 8, "stage")?[0],
        agents: u32_at(b, 9, "agent count")? as usize,
        epsilon: f32::from_le_bytes(take::<4>(b, 13, "epsilon")?),
        safetensors: Arc::new(b[WEIGHTS_HEADER..].to_vec()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_join_reply_round_trips_and_a_spec_out_of_range_is_refused_by_field() {
        let joined = |spec| Ok(Joined { reply: JoinReply { actor: 3, spec }, max_episode_bytes: 1 << 20 });
        let mut out = Vec::new();
        let good = joined(crate::transport::tests::spec());
        encode_join_reply(&good, &mut out);
        assert_eq!(decode_join_reply(&out), Ok(good));
        // JSON carries what the proto's types would narrow, so the same check
        // as gRPC's stands between it and the actor.
        encode_join_reply(&joined(RunSpec { explore_guide: 2.0, ..crate::transport::tests::spec() }), &mut out);
        let refused = decode_join_reply(&out).unwrap_err().to_string();
        assert_eq!(refused, "run spec: explore_guide is 2: expected a fraction in [0, 1]");
        assert!(decode_join_reply(&out[..9]).unwrap_err().to_string().contains("before the episode limit"));
    }
}
