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

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

pub const MAGIC: &[u8; 8] = b"RTHCOR01";
/// Records larger than this are treated as corruption, not allocated.
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// What is known about a corrected step besides its frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
}

#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionRecord {
    pub meta: CorrectionMeta,
    pub frame: Vec<u8>,
}

/// Encodes one record (length, checksum, payload) for appending.
pub fn encode_record(record: &CorrectionRecord) -> Vec<u8> {
    let meta = serde_json::to_vec(&record.meta).expect("metadata serializes");
    let mut payload = Vec::with_capacity(4 + meta.len() + record.frame.len());
    payload.extend_from_slice(&(meta.len() as u32).to_le_bytes());
    payload.extend_from_slice(&meta);
    payload.extend_from_slice(&record.frame);
    let mut out = Vec::with_capacity(8 + payload.len());
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// The records of a recording and how many trailing bytes were a torn record.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionLog {
    pub records: Vec<CorrectionRecord>,
    /// Byte length of the valid prefix (magic plus whole records).
    pub valid_len: u64,
    pub torn_tail_bytes: u64,
}

/// Parses a whole recording. A last record that is cut short or fails its
/// checksum is a torn tail: skipped and reported. A bad record followed by
/// more data is corruption and an error.
pub fn parse_corrections(bytes: &[u8]) -> Result<CorrectionLog> {
    let bad = |m: String| ModelError::Checkpoint(format!("correction recording: {m}"));
    if bytes.is_empty() {
        return Ok(CorrectionLog {
            records: vec![],
            valid_len: 0,
            torn_tail_bytes: 0,
        });
    }
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        if MAGIC.starts_with(bytes) {
            return Ok(CorrectionLog {
                records: vec![],
                valid_len: 0,
                torn_tail_bytes: bytes.len() as u64,
            });
        }
        return Err(bad("file does not start with RTHCOR01".into()));
    }
    let mut records = Vec::new();
    let mut at = MAGIC.len();
    while at < bytes.len() {
        let rest = &bytes[at..];
        let torn = || CorrectionLog {
            records: Vec::new(),
            valid_len: at as u64,
            torn_tail_bytes: rest.len() as u64,
        };
        if rest.len() < 8 {
            return Ok(CorrectionLog { records, ..torn() });
        }
        let len = u32::from_le_bytes(rest[..4].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(rest[4..8].try_into().expect("4 bytes"));
        if len > MAX_RECORD_BYTES {
            return Err(bad(format!("record at byte {at} claims {len} bytes")));
        }
        if rest.len() < 8 + len {
            return Ok(CorrectionLog { records, ..torn() });
        }
        let payload = &rest[8..8 + len];
        let last = rest.len() == 8 + len;
        if crc32fast::hash(payload) != crc {
            if last {
                return Ok(CorrectionLog { records, ..torn() });
            }
            return Err(bad(format!("record at byte {at} fails its checksum")));
        }
        records
            .push(decode_payload(payload).map_err(|m| bad(format!("record at byte {at}: {m}")))?);
        at += 8 + len;
    }
    Ok(CorrectionLog {
        records,
        valid_len: at as u64,
        torn_tail_bytes: 0,
    })
}

fn decode_payload(payload: &[u8]) -> std::result::Result<CorrectionRecord, String> {
    if payload.len() < 4 {
        return Err("payload shorter than its header".into());
    }
    let meta_len = u32::from_le_bytes(payload[..4].try_into().expect("4 bytes")) as usize;
    if payload.len() < 4 + meta_len {
        return Err("metadata runs past the record".into());
    }
    let meta: CorrectionMeta = serde_json::from_slice(&payload[4..4 + meta_len])
        .map_err(|e| format!("metadata is not valid JSON: {e}"))?;
    Ok(CorrectionRecord {
        meta,
        frame: payload[4 + meta_len..].to_vec(),
    })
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

    fn record(i: u64) -> CorrectionRecord {
        CorrectionRecord {
            meta: CorrectionMeta {
                session_id: "s".into(),
                episode_id: "e".into(),
                step_index: i,
                task: "pick the red cube".into(),
                correction: "move arm left".into(),
                predicted_motion: "move arm forward".into(),
                timestamp_unix_us: 1,
                frame_format: "png".into(),
                frame_width: 0,
                frame_height: 0,
            },
            frame: vec![i as u8; 100],
        }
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
    fn corruption_before_the_end_is_an_error() {
        let mut bytes = file(3);
        bytes[MAGIC.len() + 20] ^= 0xff;
        let err = parse_corrections(&bytes).unwrap_err().to_string();
        assert!(err.contains("checksum"), "{err}");
        assert!(parse_corrections(b"NOTMAGIC....").is_err());
    }
}
