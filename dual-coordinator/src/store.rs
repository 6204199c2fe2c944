//! The coordinator's files: a snapshot of the whole state plus an append-only log of what
//! each batch changed since (issue #18, item 7: rewriting the whole state per batch made
//! the per-report cost grow with the state).
//!
//! - `coordinator-state.json`: the snapshot ([`crate::state::encode`]), replaced atomically
//!   (temp file, fsync, rename, directory fsync). Written at start, at stop, and once the log
//!   outgrows both [`SNAPSHOT_MIN_LOG`] and twice the snapshot, so the amortised cost of a
//!   batch does not depend on the size of the state.
//! - `coordinator-log.bin`: records `[u32 LE length][u64 LE FNV-1a of the body][JSON body]`,
//!   each a [`Delta`] with a sequence number; appended and `fdatasync`ed before the batches
//!   in it are answered (group commit: one write and one sync for every batch waiting).
//!
//! Recovery: the snapshot, then every record with a sequence number past it (a crash
//! between a snapshot's rename and the log's truncation leaves records it already holds;
//! they are skipped). Whatever follows the last whole record — a write the crash cut
//! short, so never acknowledged, or the zeros or garbage a filesystem can leave — is a torn
//! tail and is cut off, however long; a bad record with a whole record anywhere after it is
//! corruption of acknowledged data, an error naming the file and the bytes.

use std::fs::{File, OpenOptions};
use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};

use crate::invariants;
use crate::state::{Delta, Persisted, decode};
use fairgne_core::hash::fnv1a64;

pub const STATE_FILE: &str = "coordinator-state.json";
pub const LOG_FILE: &str = "coordinator-log.bin";
/// The log is compacted into a snapshot once it is past this and twice the snapshot.
pub const SNAPSHOT_MIN_LOG: u64 = 4 << 20;
const RECORD_HEADER: usize = 12;

#[derive(Debug)]
pub struct Store {
    dir: PathBuf,
    log: File,
    /// Bytes of the log known to be whole records on disk.
    log_len: u64,
    snapshot_len: u64,
}

/// One log record's frame around an encoded [`Delta`].
pub fn frame(delta: &Delta, out: &mut Vec<u8>) -> anyhow::Result<()> {
    let body = serde_json::to_vec(delta).context("serialising a state change")?;
    let len = u32::try_from(body.len()).context("a state change over 4 GiB")?;
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(&fnv1a64(&body).to_le_bytes());
    out.extend_from_slice(&body);
    Ok(())
}

/// The whole records of `bytes` and the length they span. What follows the last whole
/// record is a torn tail — a write the crash cut short, or the zeros or garbage a
/// filesystem can leave after it — and is left out, whatever its length; a bad record with
/// a whole record anywhere after it is corruption of acknowledged data, an error naming the
/// file and the byte.
/// Each record comes with the byte it starts at.
fn parse_log(bytes: &[u8], path: &Path) -> anyhow::Result<(Vec<(Delta, usize)>, usize)> {
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        if let Some((d, end)) = record_at(bytes, at, path)? {
            out.push((d, at));
            at = end;
            continue;
        }
        if let Some(next) = (at + 1..bytes.len()).find(|&k| frame_at(bytes, k).is_some()) {
            bail!(
                "corrupt state log {}: bad record at byte {at}, with a whole record after it at byte {next}",
                path.display()
            );
        }
        break;
    }
    Ok((out, at))
}

/// The body of a whole record (its length inside `bytes`, its checksum right) at `at`, and
/// where the record ends.
fn frame_at(bytes: &[u8], at: usize) -> Option<(&[u8], usize)> {
    let head = bytes.get(at..at.checked_add(RECORD_HEADER)?)?;
    let len = u32::from_le_bytes(head[..4].try_into().ok()?) as usize;
    let sum = u64::from_le_bytes(head[4..].try_into().ok()?);
    let end = (at + RECORD_HEADER).checked_add(len)?;
    let body = bytes.get(at + RECORD_HEADER..end)?;
    (fnv1a64(body) == sum).then_some((body, end))
}

/// The record at `at`: `None` when there is no whole frame there; an error when the frame is
/// whole (checksum right) but its body is not a state change.
fn record_at(bytes: &[u8], at: usize, path: &Path) -> anyhow::Result<Option<(Delta, usize)>> {
    let Some((body, end)) = frame_at(bytes, at) else {
        return Ok(None);
    };
    let d: Delta = serde_json::from_slice(body)
        .with_context(|| format!("corrupt state log {}: record at byte {at}", path.display()))?;
    Ok(Some((d, end)))
}

fn io<T>(r: std::io::Result<T>, what: &str, path: &Path) -> anyhow::Result<T> {
    r.with_context(|| format!("{what} {}", path.display()))
}

impl Store {
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        io(
            std::fs::create_dir_all(dir),
            "creating state directory",
            dir,
        )?;
        let path = dir.join(LOG_FILE);
        let log = io(
            OpenOptions::new().create(true).append(true).open(&path),
            "opening state log",
            &path,
        )?;
        // The log's directory entry must survive a power cut before anything is in it.
        io(File::open(dir).and_then(|d| d.sync_all()), "syncing", dir)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            log,
            log_len: 0,
            snapshot_len: 0,
        })
    }

    pub fn path(&self) -> PathBuf {
        self.dir.join(STATE_FILE)
    }

    pub fn log_path(&self) -> PathBuf {
        self.dir.join(LOG_FILE)
    }

    /// The snapshot plus the changes logged after it (see the module docs).
    pub fn load(&mut self) -> anyhow::Result<Option<Persisted>> {
        let (path, log_path) = (self.path(), self.log_path());
        let snapshot = match std::fs::read(&path) {
            Ok(bytes) => {
                self.snapshot_len = bytes.len() as u64;
                Some(decode(&bytes, &path)?)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => {
                return Err(e).with_context(|| format!("reading state file {}", path.display()));
            }
        };
        let bytes = io(std::fs::read(&log_path), "reading state log", &log_path)?;
        let (records, whole) = parse_log(&bytes, &log_path)?;
        if let Some(p) = &snapshot {
            invariants::check_state(p)
                .map_err(|e| anyhow::anyhow!("state file {}: {e}", path.display()))?;
        }
        let Some(mut p) = snapshot else {
            if !records.is_empty() {
                bail!(
                    "state log {} has records but the snapshot {} is missing",
                    log_path.display(),
                    path.display()
                );
            }
            return Ok(None);
        };
        let mut prev_seq = None;
        for (d, at) in records {
            let bad = |what: String| {
                anyhow::anyhow!(
                    "corrupt state log {}: record at byte {at} (seq {}): {what}",
                    log_path.display(),
                    d.seq
                )
            };
            // Records are numbered one by one; those the snapshot already holds come first.
            if prev_seq.is_some_and(|s| d.seq <= s) {
                return Err(bad(format!(
                    "it repeats or goes back from seq {}",
                    prev_seq.unwrap_or_default()
                )));
            }
            prev_seq = Some(d.seq);
            if d.seq <= p.seq {
                continue;
            }
            if d.seq != p.seq + 1 {
                return Err(bad(format!("it follows state {}", p.seq)));
            }
            invariants::check_step(&p, &d).map_err(bad)?;
            p.replay(d);
        }
        invariants::check_state(&p).map_err(|e| {
            anyhow::anyhow!("the state that {} replays to: {e}", log_path.display())
        })?;
        if whole < bytes.len() {
            tracing::warn!(path = %log_path.display(), bytes = bytes.len() - whole, "cut off a torn last record");
            io(
                self.log.set_len(whole as u64),
                "truncating state log",
                &log_path,
            )?;
            io(self.log.sync_all(), "syncing state log", &log_path)?;
        }
        self.log_len = whole as u64;
        Ok(Some(p))
    }

    /// Appends whole records and makes them durable. On failure the log is cut back to
    /// what was whole before, so a later append never follows a partial record.
    pub fn append(&mut self, records: &[u8]) -> anyhow::Result<()> {
        let path = self.log_path();
        let r = self
            .log
            .write_all(records)
            .and_then(|()| self.log.sync_data());
        if let Err(e) = r {
            let _ = self.log.set_len(self.log_len);
            return Err(e).with_context(|| format!("appending to state log {}", path.display()));
        }
        self.log_len += records.len() as u64;
        Ok(())
    }

    pub fn wants_snapshot(&self) -> bool {
        self.log_len > SNAPSHOT_MIN_LOG.max(2 * self.snapshot_len)
    }

    /// Replaces the snapshot atomically, then empties the log it covers.
    pub fn snapshot(&mut self, bytes: &[u8]) -> anyhow::Result<()> {
        let path = self.path();
        fairgne_core::durable::write_atomic(&path, bytes)
            .with_context(|| format!("writing state file {}", path.display()))?;
        self.snapshot_len = bytes.len() as u64;
        // A crash before this leaves records the snapshot holds: recovery skips them.
        let log_path = self.log_path();
        io(
            self.log.set_len(0).and_then(|()| self.log.sync_all()),
            "truncating state log",
            &log_path,
        )?;
        self.log_len = 0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn delta(seq: u64) -> Delta {
        let limits = crate::state::Limits {
            max_batch: 1,
            episode_limit: 1,
            max_actors: 1,
            stats_window: 1,
            kkt_epsilon: 0.1,
            dedup: crate::dedup::DedupLimits {
                window: 64,
                max_incarnations: 1,
            },
        };
        let mut c = crate::state::Coordinator::new(Default::default(), limits).unwrap();
        let mut d = c.take_delta();
        d.seq = seq;
        d
    }

    #[test]
    fn torn_last_record_is_cut_off_and_corruption_before_the_end_is_an_error() {
        let mut bytes = Vec::new();
        for seq in 1..=3 {
            frame(&delta(seq), &mut bytes).unwrap();
        }
        let p = Path::new("/x/log");
        let (all, n) = parse_log(&bytes, p).unwrap();
        assert_eq!((all.len(), n), (3, bytes.len()));
        // Torn: any prefix of the last record.
        let (first_two, n2) = parse_log(&bytes[..bytes.len() - 1], p).unwrap();
        assert_eq!(first_two.len(), 2);
        assert_eq!(parse_log(&bytes[..n2 + 5], p).unwrap().0.len(), 2);
        // A flipped byte in the middle record.
        let mut bad = bytes.clone();
        bad[n2 - 3] ^= 1;
        let e = parse_log(&bad, p).unwrap_err();
        assert!(
            format!("{e:#}").contains("corrupt state log /x/log"),
            "{e:#}"
        );
    }

    /// Issue #25: 13 or more zero bytes after the last record made the coordinator refuse
    /// to start, and a bad length in a middle record cut the whole records after it.
    #[test]
    fn any_tail_after_the_last_record_is_torn_and_a_bad_middle_record_is_refused() {
        let mut bytes = Vec::new();
        let mut starts = Vec::new();
        for seq in 1..=4 {
            starts.push(bytes.len());
            frame(&delta(seq), &mut bytes).unwrap();
        }
        let p = Path::new("/x/log");
        for tail in [
            vec![0u8; 1],
            vec![0; 12],
            vec![0; 13],
            vec![0; 4096],
            vec![0xa5; 77],
        ] {
            let mut b = bytes.clone();
            b.extend_from_slice(&tail);
            let (all, n) = parse_log(&b, p).unwrap();
            assert_eq!(
                (all.len(), n),
                (4, bytes.len()),
                "tail of {} bytes",
                tail.len()
            );
        }
        // A torn last record followed by zeros is a tail too.
        let mut b = bytes[..bytes.len() - 5].to_vec();
        b.extend_from_slice(&[0; 64]);
        assert_eq!(
            parse_log(&b, p).unwrap(),
            (parse_log(&bytes[..starts[3]], p).unwrap())
        );
        // A bad length in the second record: the two whole records after it are not a tail.
        let mut b = bytes.clone();
        b[starts[1]..starts[1] + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = format!("{:#}", parse_log(&b, p).unwrap_err());
        assert!(
            e.contains("/x/log")
                && e.contains(&format!("byte {}", starts[1]))
                && e.contains(&format!("byte {}", starts[2])),
            "{e}"
        );
    }
}
