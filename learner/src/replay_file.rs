//! The replay on disk, beside a checkpoint, so a resumed run continues with
//! the data it had (DESIGN: a long run spans sessions).
//!
//! A little-endian binary file: the magic `CPLRPLY1`, the episode count as
//! `u64`, then per episode its byte length (`u64`) and the episode in
//! [`cpl_common::codec`]'s format.
//!
//! Loading decodes every episode and pushes it through [`Replay::push`],
//! which validates it; an error names the file, the episode and the byte
//! offset, and the run refuses to resume rather than guess.

use std::path::{Path, PathBuf};

use cpl_common::codec::{Reader, decode_episode, encode_episode};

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

/// Decodes `bytes` (read from `path`) into a replay of `capacity` episodes.
pub fn decode(bytes: &[u8], path: &Path, capacity: usize) -> Result<Replay, ReplayFileError> {
    let path_buf = || path.to_path_buf();
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err(ReplayFileError::Magic { path: path_buf() });
    }
    let count = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes"));
    let mut reader = Reader::new(bytes);
    reader.take(16, "header").map_err(|_| ReplayFileError::Magic { path: path_buf() })?;
    let mut replay = Replay::new(capacity);
    for episode in 0..count {
        let offset = reader.position();
        let corrupt = |what: String| ReplayFileError::Corrupt { path: path_buf(), episode, offset, what };
        let len = reader.u64("episode length").map_err(|e| corrupt(e.to_string()))?;
        let len = usize::try_from(len).map_err(|_| corrupt(format!("episode length {len}")))?;
        let body = reader.take(len, "episode").map_err(|e| corrupt(e.to_string()))?;
        let e = decode_episode(body).map_err(|e| corrupt(e.to_string()))?;
        replay.push(e).map_err(|source| ReplayFileError::Refused { path: path_buf(), episode, source })?;
    }
    if reader.remaining() != 0 {
        let what = format!("{} bytes after the last of {count} episodes", reader.remaining());
        return Err(ReplayFileError::Corrupt { path: path_buf(), episode: count, offset: reader.position(), what });
    }
    Ok(replay)
}

/// Reads the replay file at `path`.
pub fn load(path: &Path, capacity: usize) -> Result<Replay, ReplayFileError> {
    let bytes = std::fs::read(path).map_err(|source| ReplayFileError::Read { path: path.to_path_buf(), source })?;
    decode(&bytes, path, capacity)
}
