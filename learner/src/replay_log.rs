//! The replay log: every episode the learner accepts, appended and flushed
//! to disk before its acknowledgement leaves (DESIGN invariant 5).
//!
//! A run folder holds `replay-log/NNNNNNNN.log` segments. A record is
//! `[len: u32][crc32: u32][envelope]` (little-endian; the envelope in
//! [`Envelope::encode`]'s format, origin first, so a resumed learner can
//! still tell a resent episode from a new one). Each learner session
//! appends to a segment of its own, numbered past every one on disk, so a
//! torn record at the end of a crashed session's segment is never
//! followed by good ones.
//!
//! The checkpoint says how far the training loop had consumed the log
//! ([`LogMark`]). Resuming loads the checkpoint and its replay snapshot,
//! then feeds the records after that mark through the loop again, so
//! nothing accepted after the last checkpoint is lost. Segments wholly
//! before a checkpoint's mark are deleted after that checkpoint is written.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use cpl_common::transport::{Envelope, LogMark};

/// A segment is closed and a new one started past this size.
const SEGMENT_BYTES: u64 = 64 << 20;
/// A record larger than this is corruption, not an episode.
const MAX_RECORD: u32 = 1 << 30;

#[derive(Debug, thiserror::Error)]
pub enum ReplayLogError {
    #[error("replay log {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("replay log {path}, record at byte {offset}: {what}")]
    Corrupt { path: PathBuf, offset: u64, what: String },
    #[error(
        "replay log {path}: the checkpoint says the loop had read it to segment {segment}, byte {offset}, past its \
         end ({end}): the checkpoint is not this log's"
    )]
    MarkPastEnd { path: PathBuf, segment: u64, offset: u64, end: String },
}

/// The appending end, owned by the learner's ingest.
pub struct ReplayLog {
    dir: PathBuf,
    segment: u64,
    file: File,
    len: u64,
    buf: Vec<u8>,
}

fn segment_path(dir: &Path, segment: u64) -> PathBuf {
    dir.join(format!("{segment:08}.log"))
}

/// The segments in `dir`, in order.
fn segments(dir: &Path) -> Result<Vec<u64>, ReplayLogError> {
    let io = |source| ReplayLogError::Io { path: dir.to_path_buf(), source };
    let mut out = Vec::new();
    match std::fs::read_dir(dir) {
        Ok(entries) => {
            for entry in entries {
                let name = entry.map_err(io)?.file_name();
                let name = name.to_string_lossy();
                if let Some(n) = name.strip_suffix(".log").and_then(|n| n.parse::<u64>().ok()) {
                    out.push(n);
                }
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(e)),
    }
    out.sort_unstable();
    Ok(out)
}

impl ReplayLog {
    /// Opens `dir` for appending, in a new segment past every one there.
    pub fn open(dir: &Path) -> Result<ReplayLog, ReplayLogError> {
        std::fs::create_dir_all(dir).map_err(|source| ReplayLogError::Io { path: dir.to_path_buf(), source })?;
        let segment = segments(dir)?.last().map_or(1, |s| s + 1);
        let (file, _) = Self::create(dir, segment)?;
        Ok(ReplayLog { dir: dir.to_path_buf(), segment, file, len: 0, buf: Vec::new() })
    }

    fn create(dir: &Path, segment: u64) -> Result<(File, PathBuf), ReplayLogError> {
        let path = segment_path(dir, segment);
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|source| ReplayLogError::Io { path: path.clone(), source })?;
        // The new file's directory entry must survive a crash too.
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok((file, path))
    }

    /// Appends `batch` and flushes it to disk (one `fdatasync` for the
    /// lot: a group commit); returns the end of each record.
    pub fn append(&mut self, batch: &[&Envelope]) -> Result<Vec<LogMark>, ReplayLogError> {
        if self.len >= SEGMENT_BYTES {
            self.segment += 1;
            self.file = Self::create(&self.dir, self.segment)?.0;
            self.len = 0;
        }
        self.buf.clear();
        let mut marks = Vec::with_capacity(batch.len());
        for e in batch {
            let start = self.buf.len();
            self.buf.extend_from_slice(&[0; 8]);
            e.encode(&mut self.buf);
            let body = &self.buf[start + 8..];
            let (len, crc) = (body.len() as u32, crc32fast::hash(body));
            self.buf[start..start + 4].copy_from_slice(&len.to_le_bytes());
            self.buf[start + 4..start + 8].copy_from_slice(&crc.to_le_bytes());
            marks.push(LogMark { segment: self.segment, offset: self.len + self.buf.len() as u64 });
        }
        let path = || segment_path(&self.dir, self.segment);
        self.file.write_all(&self.buf).map_err(|source| ReplayLogError::Io { path: path(), source })?;
        self.file.sync_data().map_err(|source| ReplayLogError::Io { path: path(), source })?;
        self.len += self.buf.len() as u64;
        Ok(marks)
    }

    /// The segment appended to now.
    pub fn segment(&self) -> u64 {
        self.segment
    }
}

/// Where a log's retired segments are tallied: `{"NNNNNNNN": {"records": r, "bytes": b}, ...}`.
const RETIRED: &str = "retired.json";

/// What one segment holds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SegmentCount {
    pub records: u64,
    pub bytes: u64,
}

fn read_retired(dir: &Path) -> Result<std::collections::BTreeMap<String, SegmentCount>, ReplayLogError> {
    let path = dir.join(RETIRED);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| ReplayLogError::Corrupt {
            path,
            offset: e.column() as u64,
            what: format!("not a retired-segments tally: {e}"),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Default::default()),
        Err(source) => Err(ReplayLogError::Io { path, source }),
    }
}

/// Deletes the segments in `dir` before `mark`'s: everything in them is in
/// a checkpoint's replay snapshot. What each held is added to the tally in
/// `retired.json` first (keyed by segment, so a crash between the tally and
/// the deletion counts nothing twice), so the log can still say how many
/// records it ever took. (A free function, so a checkpoint need not wait
/// for an append blocked on a full queue.)
pub fn retire_before(dir: &Path, mark: LogMark) -> Result<(), ReplayLogError> {
    let all = segments(dir)?;
    // The newest segment is the one being appended to: never retired,
    // whatever the mark says.
    let newest = all.last().copied();
    let old: Vec<u64> = all.into_iter().filter(|&s| s < mark.segment && Some(s) != newest).collect();
    if old.is_empty() {
        return Ok(());
    }
    let mut tally = read_retired(dir)?;
    for &s in &old {
        let mut count = SegmentCount::default();
        scan_segment(dir, s, |_, body| {
            count.records += 1;
            count.bytes += body.len() as u64;
            Ok(())
        })?;
        tally.insert(format!("{s:08}"), count);
    }
    let path = dir.join(RETIRED);
    let json = serde_json::to_vec_pretty(&tally).expect("a tally serializes");
    cpl_common::checkpoint::write_atomic(&path, &json)
        .map_err(|e| ReplayLogError::Io { path: path.clone(), source: std::io::Error::other(e.to_string()) })?;
    for s in old {
        let path = segment_path(dir, s);
        std::fs::remove_file(&path).map_err(|source| ReplayLogError::Io { path, source })?;
    }
    Ok(())
}

/// Calls `each(end, body)` for every whole record of `segment`, in order. A
/// torn record at the very end (a crash mid-append, so never acknowledged)
/// ends the segment; damage anywhere else is an error. Returns the bytes of
/// a torn tail.
fn scan_segment(
    dir: &Path,
    segment: u64,
    mut each: impl FnMut(LogMark, &[u8]) -> Result<(), ReplayLogError>,
) -> Result<u64, ReplayLogError> {
    let path = segment_path(dir, segment);
    let bytes = std::fs::read(&path).map_err(|source| ReplayLogError::Io { path: path.clone(), source })?;
    let torn = |at: usize| {
        tracing::warn!(path = %path.display(), offset = at, "a torn record ends the replay log segment");
        Ok((bytes.len() - at) as u64)
    };
    let mut at = 0usize;
    while at < bytes.len() {
        let corrupt = |what: String| ReplayLogError::Corrupt { path: path.clone(), offset: at as u64, what };
        if bytes.len() - at < 8 {
            return torn(at);
        }
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
        let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4 bytes"));
        if len > MAX_RECORD {
            return Err(corrupt(format!("record length {len}")));
        }
        let end = at + 8 + len as usize;
        if end > bytes.len() {
            return torn(at);
        }
        let body = &bytes[at + 8..end];
        if crc32fast::hash(body) != crc {
            if end == bytes.len() {
                return torn(at);
            }
            return Err(corrupt("checksum mismatch".into()));
        }
        each(LogMark { segment, offset: end as u64 }, body)?;
        at = end;
    }
    Ok(0)
}

/// The envelope of the record `body` of `segment` that ends at `end`; an
/// error names the segment and the record's offset.
fn decode(dir: &Path, end: LogMark, body: &[u8]) -> Result<Envelope, ReplayLogError> {
    Envelope::decode(body).map_err(|e| ReplayLogError::Corrupt {
        path: segment_path(dir, end.segment),
        offset: end.offset - body.len() as u64 - 8,
        what: e.to_string(),
    })
}

/// The end of the log (its newest segment's length), or `None` if it has
/// no segment.
pub fn end(dir: &Path) -> Result<Option<LogMark>, ReplayLogError> {
    let Some(&last) = segments(dir)?.last() else { return Ok(None) };
    let path = segment_path(dir, last);
    let len = std::fs::metadata(&path).map_err(|source| ReplayLogError::Io { path, source })?.len();
    Ok(Some(LogMark { segment: last, offset: len }))
}

/// Every record after `from`, in order, with the end of each. A mark past
/// the log's end is an error: a checkpoint never reads further than its log.
pub fn read_after(dir: &Path, from: LogMark) -> Result<Vec<(Envelope, LogMark)>, ReplayLogError> {
    if let Some(end) = end(dir)?
        && from > end
    {
        let end = format!("segment {}, byte {}", end.segment, end.offset);
        return Err(ReplayLogError::MarkPastEnd { path: dir.to_path_buf(), segment: from.segment, offset: from.offset, end });
    }
    let mut out = Vec::new();
    for segment in segments(dir)?.into_iter().filter(|&s| s >= from.segment) {
        scan_segment(dir, segment, |mark, body| {
            if mark > from {
                out.push((decode(dir, mark, body)?, mark));
            }
            Ok(())
        })?;
    }
    Ok(out)
}

/// What a log holds over the whole run: the segments on disk, read whole,
/// and the tally of those retired.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct LogSummary {
    pub segments: usize,
    /// Whole records in the segments on disk.
    pub records: u64,
    pub bytes: u64,
    /// Bytes of torn records at segment ends (never acknowledged).
    pub torn_bytes: u64,
    /// Records of the same (incarnation, seq) seen more than once on disk.
    pub duplicates: u64,
    pub retired_segments: usize,
    pub retired_records: u64,
    /// Every record the log ever took: on disk plus retired.
    pub total_records: u64,
}

/// Reads every segment in `dir` and the retired tally.
pub fn summarize(dir: &Path) -> Result<LogSummary, ReplayLogError> {
    let mut s = LogSummary::default();
    let mut origins = std::collections::HashSet::new();
    for segment in segments(dir)? {
        s.segments += 1;
        s.torn_bytes += scan_segment(dir, segment, |mark, body| {
            let origin = decode(dir, mark, body)?.origin;
            if !origins.insert((origin.incarnation, origin.seq)) {
                s.duplicates += 1;
            }
            s.records += 1;
            s.bytes += body.len() as u64;
            Ok(())
        })?;
    }
    let retired = read_retired(dir)?;
    s.retired_segments = retired.len();
    s.retired_records = retired.values().map(|c| c.records).sum();
    s.total_records = s.records + s.retired_records;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use cpl_common::episode::EpisodeRecorder;
    use cpl_common::transport::Origin;
    use cpl_common::{Action, Env, Rng, WorldSpec};

    fn envelope(seq: u64) -> Envelope {
        let inst = WorldSpec { width: 5, height: 5, density: 0.1, agents: 2 }.generate(&mut Rng::new(seq)).unwrap();
        let mut env = Env::new(&inst, 3);
        let mut rec = EpisodeRecorder::new(&env, seq, 2);
        while !env.is_done() {
            let step = env.step(&[Action::Stay, Action::Stay]);
            rec.record(&[Action::Stay, Action::Stay], &env, step.team_reward);
        }
        Envelope { origin: Origin { actor: 1, incarnation: 7, seq }, episode: rec.finish(&env) }
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("cpl-replay-log-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn records_come_back_after_a_mark_across_sessions_and_a_torn_tail_is_dropped() {
        let d = dir("sessions");
        let (a, b, c) = (envelope(0), envelope(1), envelope(2));
        let first = ReplayLog::open(&d).unwrap().append(&[&a, &b]).unwrap();
        // A second opening (the next learner process) appends to a segment of its own.
        let second = ReplayLog::open(&d).unwrap().append(&[&c]).unwrap();
        assert!(second[0].segment > first[1].segment);
        let all = read_after(&d, LogMark::default()).unwrap();
        assert_eq!(all.iter().map(|r| r.0.clone()).collect::<Vec<_>>(), vec![a.clone(), b.clone(), c.clone()]);
        let after_a = read_after(&d, first[0]).unwrap();
        assert_eq!(after_a.iter().map(|r| r.0.origin.seq).collect::<Vec<_>>(), vec![1, 2]);
        // A crash mid-append leaves half a record: it was never
        // acknowledged, and it does not hide the records before it.
        let last = segment_path(&d, second[0].segment);
        let mut f = OpenOptions::new().append(true).open(&last).unwrap();
        f.write_all(&[200, 0, 0, 0, 1, 2]).unwrap();
        assert_eq!(read_after(&d, LogMark::default()).unwrap().len(), 3);
        // Damage in the middle is an error that names the file and offset.
        let path = segment_path(&d, first[0].segment);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[12] ^= 0xff;
        std::fs::write(&path, bytes).unwrap();
        let err = read_after(&d, LogMark::default()).unwrap_err().to_string();
        assert!(err.contains("00000001.log") && err.contains("byte 0") && err.contains("checksum"), "{err}");
    }

    #[test]
    fn retiring_keeps_the_segment_of_the_mark_and_the_open_one() {
        let d = dir("retire");
        let m1 = ReplayLog::open(&d).unwrap().append(&[&envelope(0)]).unwrap();
        let m2 = ReplayLog::open(&d).unwrap().append(&[&envelope(1)]).unwrap();
        let log = ReplayLog::open(&d).unwrap();
        retire_before(&d, m2[0]).unwrap();
        assert!(!segment_path(&d, m1[0].segment).exists());
        assert!(segment_path(&d, m2[0].segment).exists());
        assert!(segment_path(&d, log.segment()).exists());
        // The retired record is still counted, once, however often the
        // retirement runs.
        retire_before(&d, m2[0]).unwrap();
        let s = summarize(&d).unwrap();
        assert_eq!((s.records, s.retired_records, s.total_records, s.retired_segments), (1, 1, 2, 1), "{s:?}");
    }

    #[test]
    fn a_summary_counts_every_record_and_finds_duplicates_and_torn_tails() {
        let d = dir("summary");
        let (a, b) = (envelope(0), envelope(1));
        ReplayLog::open(&d).unwrap().append(&[&a, &b]).unwrap();
        let m = ReplayLog::open(&d).unwrap().append(&[&a]).unwrap();
        let mut f = OpenOptions::new().append(true).open(segment_path(&d, m[0].segment)).unwrap();
        f.write_all(&[9, 9, 9]).unwrap();
        let s = summarize(&d).unwrap();
        assert_eq!((s.segments, s.records, s.duplicates, s.torn_bytes, s.total_records), (2, 3, 1, 3, 3), "{s:?}");
        // A tally that is not one is an error naming the file.
        std::fs::write(d.join(RETIRED), b"{ not json").unwrap();
        let err = summarize(&d).unwrap_err().to_string();
        assert!(err.contains("retired.json"), "{err}");
    }
}
