//! The one binary encoding of an [`Episode`], used by the replay file, the
//! replay log and both cross-process transports (DESIGN invariant 2: one
//! record, one codec).
//!
//! Little-endian, fields in [`Episode`] order:
//!
//! | field | encoding |
//! |---|---|
//! | `weights_version` | `u64` |
//! | `stage`, `success`, `lingered` | `u8` each |
//! | grid | width, height (`u32`), then one `u8` per cell (1 blocked) |
//! | goals | `k` (`u32`), then `k` cells (`u32`) |
//! | steps | `T` (`u32`) |
//! | positions | `(T + 1) k` cells (`u32`) |
//! | actions | `T k` action indices (`u8`) |
//! | rewards | `T k` `f32` |
//! | team rewards | `T` `f32` |
//!
//! Decoding checks every count against the bytes that are left before it
//! allocates, so a hostile length cannot make it reserve memory; it does
//! not check the episode's consistency, which is [`Episode::validate`]'s
//! job at each boundary.

use crate::episode::Episode;
use crate::grid::{Action, Grid};

/// Why bytes are not an encoded episode: what was read, what it held or
/// lacked.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    #[error("{what}: needs {needed} bytes, {left} left")]
    Short { what: String, needed: usize, left: usize },
    #[error("{what}: {count} entries overflow")]
    Overflow { what: String, count: usize },
    #[error("{what} is {value}, expected 0 or 1")]
    Flag { what: &'static str, value: u8 },
    #[error("grid size overflows")]
    GridOverflow,
    #[error("grid is {width}x{height}")]
    EmptyGrid { width: u32, height: u32 },
    #[error("action index {0}, expected 0-4")]
    Action(u8),
    #[error("{0} bytes left over after the episode")]
    LeftOver(usize),
}

/// Appends `e` to `out` in the format above.
pub fn encode_episode(e: &Episode, out: &mut Vec<u8>) {
    out.reserve(encoded_len(e));
    out.extend_from_slice(&e.weights_version.to_le_bytes());
    out.extend_from_slice(&[e.stage, e.success as u8, e.lingered as u8]);
    put_u32s(out, &[e.grid.width(), e.grid.height()]);
    out.extend(e.grid.blocked_mask().iter().map(|&b| b as u8));
    put_u32s(out, &[e.goals.len() as u32]);
    put_u32s(out, &e.goals);
    put_u32s(out, &[e.len() as u32]);
    put_u32s(out, &e.positions);
    out.extend(e.actions.iter().map(|a| a.index() as u8));
    for x in e.rewards.iter().chain(&e.team_rewards) {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// The exact size [`encode_episode`] writes.
pub fn encoded_len(e: &Episode) -> usize {
    encoded_len_of(e.grid.blocked_mask().len(), e.num_agents(), e.len())
}

/// The size [`encode_episode`] writes for an episode of `cells` grid cells,
/// `k` agents and `t` steps: what a limit on encoded episodes must allow.
pub fn encoded_len_of(cells: usize, k: usize, t: usize) -> usize {
    8 + 3 + 8 + cells + 4 + 4 * k + 4 + 4 * (t + 1) * k + t * k + 4 * t * k + 4 * t
}

fn put_u32s(out: &mut Vec<u8>, v: &[u32]) {
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Decodes one episode that fills `bytes` exactly.
pub fn decode_episode(bytes: &[u8]) -> Result<Episode, CodecError> {
    let mut r = Reader::new(bytes);
    let e = read_episode(&mut r)?;
    if r.remaining() != 0 {
        return Err(CodecError::LeftOver(r.remaining()));
    }
    Ok(e)
}

/// Reads one episode off `r`.
pub fn read_episode(r: &mut Reader) -> Result<Episode, CodecError> {
    let weights_version = r.u64("weights_version")?;
    let stage = r.u8("stage")?;
    let flag = |value: u8, what: &'static str| match value {
        0 => Ok(false),
        1 => Ok(true),
        value => Err(CodecError::Flag { what, value }),
    };
    let success = flag(r.u8("success")?, "success")?;
    let lingered = flag(r.u8("lingered")?, "lingered")?;
    let (width, height) = (r.u32("grid width")?, r.u32("grid height")?);
    let cells = (width as usize).checked_mul(height as usize).ok_or(CodecError::GridOverflow)?;
    let blocked = r.array(cells, 1, "grid cells", |b| b[0] != 0)?;
    let k = r.u32("agent count")? as usize;
    let cell = |b: &[u8]| u32::from_le_bytes(b.try_into().expect("4 bytes"));
    let goals = r.array(k, 4, "goals", cell)?;
    let steps = r.u32("step count")? as usize;
    let positions = r.array(steps.saturating_add(1).saturating_mul(k), 4, "positions", cell)?;
    let actions = r
        .array(steps.saturating_mul(k), 1, "actions", |b| b[0])?
        .into_iter()
        .map(|a| Action::from_index(a as usize).ok_or(CodecError::Action(a)))
        .collect::<Result<Vec<_>, _>>()?;
    let float = |b: &[u8]| f32::from_le_bytes(b.try_into().expect("4 bytes"));
    let rewards = r.array(steps.saturating_mul(k), 4, "rewards", float)?;
    let team_rewards = r.array(steps, 4, "team rewards", float)?;
    if width == 0 || height == 0 {
        return Err(CodecError::EmptyGrid { width, height });
    }
    let grid = Grid::new(width, height, blocked);
    Ok(Episode { weights_version, stage, grid, goals, positions, actions, rewards, team_rewards, success, lingered })
}

/// Reads little-endian fields off a byte slice, failing with what was
/// missing.
pub struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Reader<'a> {
        Reader { bytes, at: 0 }
    }

    /// Bytes read so far.
    pub fn position(&self) -> usize {
        self.at
    }

    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.at
    }

    pub fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], CodecError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let short = || CodecError::Short { what: what.to_string(), needed: n, left: self.remaining() };
        let end = end.ok_or_else(short)?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    pub fn u8(&mut self, what: &str) -> Result<u8, CodecError> {
        Ok(self.take(1, what)?[0])
    }

    pub fn u32(&mut self, what: &str) -> Result<u32, CodecError> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }

    pub fn u64(&mut self, what: &str) -> Result<u64, CodecError> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }

    /// `n` values of `size` bytes, the count checked against what is left
    /// before anything is allocated.
    pub fn array<T>(&mut self, n: usize, size: usize, what: &str, f: impl Fn(&[u8]) -> T) -> Result<Vec<T>, CodecError> {
        let bytes = n.checked_mul(size).ok_or_else(|| CodecError::Overflow { what: what.to_string(), count: n })?;
        Ok(self.take(bytes, what)?.chunks_exact(size).map(f).collect())
    }
}
