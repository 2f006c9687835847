//! The replay on disk, beside a checkpoint, so a resumed run continues with
//! the data it had (DESIGN: a long run spans sessions).
//!
//! A little-endian binary file: the magic `CPLRPLY1`, the episode count as
//! `u64`, then per episode its byte length (`u64`) and its fields in
//! [`Episode`] order:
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
//! Loading decodes every episode and pushes it through [`Replay::push`],
//! which validates it; an error names the file, the episode and the byte
//! offset, and the run refuses to resume rather than guess.

use std::path::{Path, PathBuf};

use cpl_common::episode::Episode;
use cpl_common::{Action, Grid};

use crate::replay::{Replay, ReplayError};

const MAGIC: &[u8; 8] = b"CPLRPLY1";

#[derive(Debug, thiserror::Error)]
pub enum ReplayFileError {
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a replay file (expected it to start with {:?})", std::str::from_utf8(MAGIC).unwrap_or(""))]
    Magic { path: PathBuf },
    #[error("{path}: episode {episode} at byte {offset}: {what}")]
    Corrupt { path: PathBuf, episode: u64, offset: usize, what: String },
    #[error("{path}: episode {episode}: {source}")]
    Refused { path: PathBuf, episode: u64, source: ReplayError },
}

/// The replay's episodes, oldest first, in the format above.
pub fn encode(replay: &Replay) -> Vec<u8> {
    let mut out = Vec::with_capacity(16 + replay.bytes());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(replay.len() as u64).to_le_bytes());
    for e in replay.iter() {
        let start = out.len();
        out.extend_from_slice(&0u64.to_le_bytes());
        encode_episode(e, &mut out);
        let len = (out.len() - start - 8) as u64;
        out[start..start + 8].copy_from_slice(&len.to_le_bytes());
    }
    out
}

fn encode_episode(e: &Episode, out: &mut Vec<u8>) {
    let u32s = |out: &mut Vec<u8>, v: &[u32]| v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
    let f32s = |out: &mut Vec<u8>, v: &[f32]| v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
    out.extend_from_slice(&e.weights_version.to_le_bytes());
    out.extend_from_slice(&[e.stage, e.success as u8, e.lingered as u8]);
    u32s(out, &[e.grid.width(), e.grid.height()]);
    out.extend(e.grid.blocked_mask().iter().map(|&b| b as u8));
    u32s(out, &[e.goals.len() as u32]);
    u32s(out, &e.goals);
    u32s(out, &[e.len() as u32]);
    u32s(out, &e.positions);
    out.extend(e.actions.iter().map(|a| a.index() as u8));
    f32s(out, &e.rewards);
    f32s(out, &e.team_rewards);
}

/// Reads fields off a byte slice, failing with what was missing.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| format!("{what}: needs {n} bytes, {} left", self.bytes.len() - self.at))?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8, String> {
        Ok(self.take(1, what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }
    /// `n` values of `size` bytes, the count checked against what is left
    /// before anything is allocated.
    fn array<T>(&mut self, n: usize, size: usize, what: &str, f: impl Fn(&[u8]) -> T) -> Result<Vec<T>, String> {
        let bytes = n.checked_mul(size).ok_or_else(|| format!("{what}: {n} entries overflow"))?;
        Ok(self.take(bytes, what)?.chunks_exact(size).map(f).collect())
    }
}

fn decode_episode(r: &mut Reader) -> Result<Episode, String> {
    let weights_version = r.u64("weights_version")?;
    let stage = r.u8("stage")?;
    let flag = |v: u8, what: &str| match v {
        0 => Ok(false),
        1 => Ok(true),
        v => Err(format!("{what} is {v}, expected 0 or 1")),
    };
    let success = flag(r.u8("success")?, "success")?;
    let lingered = flag(r.u8("lingered")?, "lingered")?;
    let (width, height) = (r.u32("grid width")?, r.u32("grid height")?);
    let cells = (width as usize).checked_mul(height as usize).ok_or("grid size overflows")?;
    let blocked = r.array(cells, 1, "grid cells", |b| b[0] != 0)?;
    let k = r.u32("agent count")? as usize;
    let cell = |b: &[u8]| u32::from_le_bytes(b.try_into().expect("4 bytes"));
    let goals = r.array(k, 4, "goals", cell)?;
    let steps = r.u32("step count")? as usize;
    let positions = r.array((steps + 1).saturating_mul(k), 4, "positions", cell)?;
    let actions = r
        .array(steps.saturating_mul(k), 1, "actions", |b| b[0])?
        .into_iter()
        .map(|a| Action::from_index(a as usize).ok_or_else(|| format!("action index {a}, expected 0-4")))
        .collect::<Result<Vec<_>, _>>()?;
    let float = |b: &[u8]| f32::from_le_bytes(b.try_into().expect("4 bytes"));
    let rewards = r.array(steps.saturating_mul(k), 4, "rewards", float)?;
    let team_rewards = r.array(steps, 4, "team rewards", float)?;
    if width == 0 || height == 0 {
        return Err(format!("grid is {width}x{height}"));
    }
    let grid = Grid::new(width, height, blocked);
    Ok(Episode { weights_version, stage, grid, goals, positions, actions, rewards, team_rewards, success, lingered })
}

/// Decodes `bytes` (read from `path`) into a replay of `capacity` episodes.
pub fn decode(bytes: &[u8], path: &Path, capacity: usize) -> Result<Replay, ReplayFileError> {
    let path_buf = || path.to_path_buf();
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err(ReplayFileError::Magic { path: path_buf() });
    }
    let count = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
    let mut reader = Reader { bytes, at: 16 };
    let mut replay = Replay::new(capacity);
    for episode in 0..count {
        let offset = reader.at;
        let corrupt = |what: String| ReplayFileError::Corrupt { path: path_buf(), episode, offset, what };
        let len = reader.u64("episode length").map_err(corrupt)?;
        let len = usize::try_from(len).map_err(|_| corrupt(format!("episode length {len}")))?;
        let body = reader.take(len, "episode").map_err(corrupt)?;
        let mut r = Reader { bytes: body, at: 0 };
        let e = decode_episode(&mut r).map_err(corrupt)?;
        if r.at != body.len() {
            return Err(corrupt(format!("{} bytes left over after the episode", body.len() - r.at)));
        }
        replay.push(e).map_err(|source| ReplayFileError::Refused { path: path_buf(), episode, source })?;
    }
    if reader.at != bytes.len() {
        let what = format!("{} bytes after the last of {count} episodes", bytes.len() - reader.at);
        return Err(ReplayFileError::Corrupt { path: path_buf(), episode: count, offset: reader.at, what });
    }
    Ok(replay)
}

/// Reads the replay file at `path`.
pub fn load(path: &Path, capacity: usize) -> Result<Replay, ReplayFileError> {
    let bytes = std::fs::read(path).map_err(|source| ReplayFileError::Read { path: path.to_path_buf(), source })?;
    decode(&bytes, path, capacity)
}
