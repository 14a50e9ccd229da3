//! The correction recording: every step an operator's correction steered, with
//! its frame, so the motion query can later be fine-tuned on corrections
//! (RT-H-Intervene). The server appends and fsyncs; training reads with
//! [`read_corrections`].
//!
//! File format: the 8-byte magic `RTHCOR01`, then records. A record is
//! `len: u32 LE`, `crc32: u32 LE` (of the payload), and `len` payload bytes:
//! `meta_len: u32 LE`, `meta_len` bytes of UTF-8 JSON ([`CorrectionMeta`]), then
//! the frame bytes as the client sent them (JPEG, PNG, or raw RGB8). A crash
//! can leave the last record incomplete; readers skip such a torn tail and
//! writers cut it off before appending.
//!
//! Two kinds of record share the file: a corrected step ([`CorrectionMeta`]
//! and its frame), and an episode's outcome ([`EpisodeOutcome`], no frame),
//! which the robot reports when an episode ends. Training keeps only the steps
//! of episodes reported successful ([`CorrectionLog::successful_steps`]).

use std::collections::HashMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

pub const MAGIC: &[u8; 8] = b"RTHCOR01";
/// Records larger than this are treated as corruption, not allocated.
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// How the operator steered a step.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CorrectionKind {
    /// A language-motion correction: the action query ran on the operator's
    /// motion (RT-H), and `action` is what it produced.
    #[default]
    Language,
    /// Teleoperation: the operator's own `action` drove the robot (what IWR
    /// learns from); `correction` is that action's labeled motion.
    Teleop,
}

/// What is known about a corrected step besides its frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CorrectionMeta {
    pub session_id: String,
    pub episode_id: String,
    pub step_index: u64,
    pub task: String,
    /// The operator's motion, used by the action query at this step.
    pub correction: String,
    /// What the policy would have used or predicted at this step.
    pub predicted_motion: String,
    pub timestamp_unix_us: u64,
    /// `jpeg`, `png` or `rgb8`.
    pub frame_format: String,
    /// Width and height for `rgb8` frames (0 otherwise).
    pub frame_width: u32,
    pub frame_height: u32,
    /// The robot state the step sent (empty if it sent none).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub state: Vec<f32>,
    #[serde(default)]
    pub kind: CorrectionKind,
    /// The action the robot executed at this step (empty in recordings made
    /// before it was kept).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action: Vec<f32>,
    /// The checkpoint that served the step, and its action dimensions, so
    /// training can refuse a recording made with another policy.
    #[serde(default)]
    pub checkpoint: String,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub action_names: Vec<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionRecord {
    pub meta: CorrectionMeta,
    pub frame: Vec<u8>,
}

/// How an episode ended, as its robot reported it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeOutcome {
    pub session_id: String,
    pub episode_id: String,
    pub success: bool,
    /// Steps the session had taken in the episode when it was reported.
    pub steps: u64,
    pub timestamp_unix_us: u64,
    pub checkpoint: String,
}

/// One entry of a recording.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    Step(CorrectionRecord),
    Outcome(EpisodeOutcome),
}

/// How a record's metadata is told apart: an outcome has exactly its own
/// fields, a step has fields an outcome lacks.
#[derive(Deserialize)]
#[serde(untagged)]
enum AnyMeta {
    Outcome(EpisodeOutcome),
    Step(Box<CorrectionMeta>),
}

impl From<CorrectionRecord> for Record {
    fn from(r: CorrectionRecord) -> Self {
        Record::Step(r)
    }
}

impl From<EpisodeOutcome> for Record {
    fn from(o: EpisodeOutcome) -> Self {
        Record::Outcome(o)
    }
}

/// Encodes one record (length, checksum, payload) for appending.
pub fn encode_record(record: &Record) -> Vec<u8> {
    let (meta, frame): (Vec<u8>, &[u8]) = match record {
        Record::Step(r) => (
            serde_json::to_vec(&r.meta).expect("metadata serializes"),
            &r.frame,
        ),
        Record::Outcome(o) => (serde_json::to_vec(o).expect("outcome serializes"), &[]),
    };
    let mut payload = Vec::with_capacity(4 + meta.len() + frame.len());
    payload.extend_from_slice(&(meta.len() as u32).to_le_bytes());
    payload.extend_from_slice(&meta);
    payload.extend_from_slice(frame);
    let mut out = Vec::with_capacity(8 + payload.len());
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// The records of a recording, with what could not be read.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionLog {
    pub records: Vec<Record>,
    /// Byte length of the prefix up to the end of the last whole record.
    pub valid_len: u64,
    pub torn_tail_bytes: u64,
    /// Byte ranges `(start, len)` before the last record that held no
    /// readable record (a write cut short, bit rot); the records around them
    /// are kept.
    pub damaged: Vec<(u64, u64)>,
}

/// The record starting at `bytes[0]` and its encoded length, if one does.
fn record_at(bytes: &[u8]) -> Option<(Record, usize)> {
    let header = bytes.get(..8)?;
    let len = u32::from_le_bytes(header[..4].try_into().expect("4 bytes")) as usize;
    let crc = u32::from_le_bytes(header[4..8].try_into().expect("4 bytes"));
    if len > MAX_RECORD_BYTES {
        return None;
    }
    let payload = bytes.get(8..8 + len)?;
    // The cheap test first: resynchronizing tries every byte offset.
    if payload.len() < 5 || payload[4] != b'{' || crc32fast::hash(payload) != crc {
        return None;
    }
    decode_payload(payload).ok().map(|r| (r, 8 + len))
}

/// Parses a whole recording. Bytes after the last whole record that hold no
/// record are a torn tail (a crash mid-append): skipped and reported. Damage
/// followed by more records is skipped by finding the next record that
/// checks out, and reported in `damaged`; no readable record is lost to it.
pub fn parse_corrections(bytes: &[u8]) -> Result<CorrectionLog> {
    let bad = |m: String| ModelError::Checkpoint(format!("correction recording: {m}"));
    let mut log = CorrectionLog {
        records: vec![],
        valid_len: 0,
        torn_tail_bytes: 0,
        damaged: vec![],
    };
    if bytes.is_empty() {
        return Ok(log);
    }
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        if MAGIC.starts_with(bytes) {
            log.torn_tail_bytes = bytes.len() as u64;
            return Ok(log);
        }
        return Err(bad("file does not start with RTHCOR01".into()));
    }
    let mut at = MAGIC.len();
    log.valid_len = at as u64;
    while at < bytes.len() {
        if let Some((record, len)) = record_at(&bytes[at..]) {
            log.records.push(record);
            at += len;
            log.valid_len = at as u64;
            continue;
        }
        match (at + 1..bytes.len()).find(|&i| record_at(&bytes[i..]).is_some()) {
            Some(next) => {
                log.damaged.push((at as u64, (next - at) as u64));
                at = next;
            }
            None => {
                log.torn_tail_bytes = (bytes.len() - at) as u64;
                break;
            }
        }
    }
    Ok(log)
}

/// A recording of exactly these records, as [`parse_corrections`] reads it.
pub fn encode_recording(records: &[Record]) -> Vec<u8> {
    let mut out = MAGIC.to_vec();
    for r in records {
        out.extend(encode_record(r));
    }
    out
}

fn decode_payload(payload: &[u8]) -> std::result::Result<Record, String> {
    if payload.len() < 4 {
        return Err("payload shorter than its header".into());
    }
    let meta_len = u32::from_le_bytes(payload[..4].try_into().expect("4 bytes")) as usize;
    if payload.len() < 4 + meta_len {
        return Err("metadata runs past the record".into());
    }
    let meta: AnyMeta = serde_json::from_slice(&payload[4..4 + meta_len])
        .map_err(|e| format!("metadata is not valid JSON: {e}"))?;
    let frame = &payload[4 + meta_len..];
    Ok(match meta {
        AnyMeta::Step(meta) => Record::Step(CorrectionRecord {
            meta: *meta,
            frame: frame.to_vec(),
        }),
        AnyMeta::Outcome(o) if frame.is_empty() => Record::Outcome(o),
        AnyMeta::Outcome(_) => return Err("an episode outcome carries no frame".into()),
    })
}

/// A recording at a glance (`rth-models corrections`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordingSummary {
    pub language_steps: usize,
    pub teleop_steps: usize,
    /// Episodes with at least one steered step.
    pub episodes: usize,
    pub successful_episodes: usize,
    pub failed_episodes: usize,
    /// Steered steps of episodes reported successful: what training uses.
    pub successful_steps: usize,
    pub checkpoints: Vec<String>,
    pub torn_tail_bytes: u64,
    pub damaged_bytes: u64,
}

impl CorrectionLog {
    pub fn summary(&self) -> RecordingSummary {
        let outcomes = self.outcomes();
        let kind_count = |k| self.steps().filter(|s| s.meta.kind == k).count();
        let episodes: std::collections::BTreeSet<_> = self
            .steps()
            .map(|s| (s.meta.session_id.as_str(), s.meta.episode_id.as_str()))
            .collect();
        let mut checkpoints: Vec<String> =
            self.steps().map(|s| s.meta.checkpoint.clone()).collect();
        checkpoints.sort();
        checkpoints.dedup();
        RecordingSummary {
            language_steps: kind_count(CorrectionKind::Language),
            teleop_steps: kind_count(CorrectionKind::Teleop),
            episodes: episodes.len(),
            successful_episodes: outcomes.values().filter(|o| o.success).count(),
            failed_episodes: outcomes.values().filter(|o| !o.success).count(),
            successful_steps: self.successful_steps().0.len(),
            checkpoints,
            torn_tail_bytes: self.torn_tail_bytes,
            damaged_bytes: self.damaged.iter().map(|(_, n)| n).sum(),
        }
    }

    /// The corrected steps, in recording order.
    pub fn steps(&self) -> impl Iterator<Item = &CorrectionRecord> {
        self.records.iter().filter_map(|r| match r {
            Record::Step(s) => Some(s),
            Record::Outcome(_) => None,
        })
    }

    /// The last outcome reported for each `(session_id, episode_id)`.
    pub fn outcomes(&self) -> HashMap<(&str, &str), &EpisodeOutcome> {
        let mut out = HashMap::new();
        for r in &self.records {
            if let Record::Outcome(o) = r {
                out.insert((o.session_id.as_str(), o.episode_id.as_str()), o);
            }
        }
        out
    }

    /// The corrected steps of episodes reported successful (the paper trains
    /// only on those), and how many steps were left out for lacking one.
    pub fn successful_steps(&self) -> (Vec<&CorrectionRecord>, usize) {
        let outcomes = self.outcomes();
        let (kept, dropped): (Vec<_>, Vec<_>) = self.steps().partition(|s| {
            outcomes
                .get(&(s.meta.session_id.as_str(), s.meta.episode_id.as_str()))
                .is_some_and(|o| o.success)
        });
        (kept, dropped.len())
    }
}

/// Reads a recording from disk; a missing file is an empty recording.
pub fn read_corrections(path: &Path) -> Result<CorrectionLog> {
    match std::fs::read(path) {
        Ok(bytes) => parse_corrections(&bytes),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => parse_corrections(&[]),
        Err(source) => Err(ModelError::Io {
            path: path.to_path_buf(),
            source,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(i: u64) -> Record {
        Record::Step(step(i, "e"))
    }

    fn step(i: u64, episode: &str) -> CorrectionRecord {
        CorrectionRecord {
            meta: CorrectionMeta {
                session_id: "s".into(),
                episode_id: episode.into(),
                step_index: i,
                task: "pick the red cube".into(),
                correction: "move arm left".into(),
                predicted_motion: "move arm forward".into(),
                frame_format: "png".into(),
                action: vec![0.1; 8],
                checkpoint: "rth-test".into(),
                action_names: vec!["x".into()],
                ..Default::default()
            },
            frame: vec![i as u8; 100],
        }
    }

    fn outcome(episode: &str, success: bool) -> Record {
        Record::Outcome(EpisodeOutcome {
            session_id: "s".into(),
            episode_id: episode.into(),
            success,
            steps: 9,
            timestamp_unix_us: 2,
            checkpoint: "rth-test".into(),
        })
    }

    fn step_indices(log: &CorrectionLog) -> Vec<u64> {
        log.steps().map(|r| r.meta.step_index).collect()
    }

    fn file(n: u64) -> Vec<u8> {
        let mut bytes = MAGIC.to_vec();
        for i in 0..n {
            bytes.extend(encode_record(&record(i)));
        }
        bytes
    }

    #[test]
    fn records_roundtrip() {
        let log = parse_corrections(&file(3)).unwrap();
        assert_eq!(log.records, vec![record(0), record(1), record(2)]);
        assert_eq!(log.torn_tail_bytes, 0);
    }

    #[test]
    fn every_torn_tail_is_skipped() {
        let whole = file(3);
        let two = file(2).len();
        for cut in two + 1..whole.len() {
            let log = parse_corrections(&whole[..cut]).unwrap();
            assert_eq!(log.records.len(), 2, "cut at {cut}");
            assert_eq!(log.valid_len as usize, two);
            assert_eq!(log.torn_tail_bytes as usize, cut - two);
        }
        let mut flipped = whole.clone();
        *flipped.last_mut().unwrap() ^= 1;
        assert_eq!(parse_corrections(&flipped).unwrap().records.len(), 2);
        assert_eq!(parse_corrections(&whole[..5]).unwrap().records.len(), 0);
    }

    #[test]
    fn damage_before_the_end_loses_no_other_record() {
        // A flipped byte inside record 1 of 4.
        let mut bytes = file(4);
        let one = file(1).len();
        bytes[one + 20] ^= 0xff;
        let log = parse_corrections(&bytes).unwrap();
        assert_eq!(step_indices(&log), vec![0, 2, 3]);
        assert_eq!(
            log.damaged,
            vec![(one as u64, (file(2).len() - one) as u64)]
        );
        assert_eq!(
            (log.valid_len as usize, log.torn_tail_bytes),
            (bytes.len(), 0)
        );
        // A partial record (a full disk cut the write) with whole ones after it.
        let mut bytes = file(2);
        bytes.extend_from_slice(&encode_record(&record(7))[..50]);
        bytes.extend(encode_record(&record(8)));
        let log = parse_corrections(&bytes).unwrap();
        assert_eq!(step_indices(&log), vec![0, 1, 8]);
        assert_eq!(log.damaged, vec![(file(2).len() as u64, 50)]);
        assert_eq!(encode_recording(&log.records), {
            let mut clean = file(2);
            clean.extend(encode_record(&record(8)));
            clean
        });
        assert!(parse_corrections(b"NOTMAGIC....").is_err());
    }

    #[test]
    fn only_steps_of_episodes_reported_successful_are_kept() {
        let records = vec![
            Record::Step(step(0, "won")),
            Record::Step(step(1, "lost")),
            outcome("lost", false),
            Record::Step(step(2, "unreported")),
            Record::Step(step(3, "won")),
            outcome("won", true),
        ];
        let log = parse_corrections(&encode_recording(&records)).unwrap();
        assert_eq!(log.records, records);
        let (kept, dropped) = log.successful_steps();
        let kept: Vec<u64> = kept.iter().map(|r| r.meta.step_index).collect();
        assert_eq!((kept, dropped), (vec![0, 3], 2));
        let summary = log.summary();
        assert_eq!(
            (
                summary.language_steps,
                summary.episodes,
                summary.successful_steps
            ),
            (4, 3, 2)
        );
        assert_eq!(
            (summary.successful_episodes, summary.failed_episodes),
            (1, 1)
        );
    }

    #[test]
    fn a_step_written_before_kinds_and_actions_were_recorded_still_reads() {
        let meta = br#"{"session_id":"s","episode_id":"e","step_index":4,"task":"t","correction":"stop","predicted_motion":"stop","timestamp_unix_us":1,"frame_format":"png","frame_width":0,"frame_height":0}"#;
        let mut payload = (meta.len() as u32).to_le_bytes().to_vec();
        payload.extend_from_slice(meta);
        payload.extend_from_slice(b"frame");
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        bytes.extend_from_slice(&payload);
        let log = parse_corrections(&bytes).unwrap();
        let step = log.steps().next().unwrap();
        assert_eq!(step.meta.kind, CorrectionKind::Language);
        assert!(step.meta.action.is_empty() && step.meta.checkpoint.is_empty());
        assert_eq!(step.frame, b"frame");
    }
}
