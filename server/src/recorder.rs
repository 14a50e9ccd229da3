//! Appends corrected steps to the recording (format in
//! `rth_models::corrections`) and fsyncs before the step is acknowledged.
//! On open, a torn last record left by a crash is cut off.

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::Context;
use rth_models::corrections::{encode_record, parse_corrections, CorrectionRecord, MAGIC};

pub struct CorrectionRecorder {
    path: PathBuf,
    file: Mutex<File>,
}

impl CorrectionRecorder {
    pub fn open(path: &Path) -> anyhow::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let existing = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => vec![],
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let log = parse_corrections(&existing)
            .with_context(|| format!("{} is not a usable correction recording", path.display()))?;
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        if log.torn_tail_bytes > 0 {
            tracing::warn!(
                "{}: cutting off a torn last record ({} bytes)",
                path.display(),
                log.torn_tail_bytes
            );
        }
        file.set_len(log.valid_len)?;
        file.seek(SeekFrom::End(0))?;
        if log.valid_len == 0 {
            file.write_all(MAGIC)?;
        }
        file.sync_all()?;
        let shown = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        tracing::info!(
            "recording corrections to {} ({} so far)",
            shown.display(),
            log.records.len()
        );
        Ok(Self {
            path: path.to_path_buf(),
            file: Mutex::new(file),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record and waits until it is on disk.
    pub fn append(&self, record: &CorrectionRecord) -> std::io::Result<()> {
        let bytes = encode_record(record);
        let mut file = self.file.lock().expect("not poisoned");
        file.write_all(&bytes)?;
        file.sync_data()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rth_models::corrections::{read_corrections, CorrectionMeta};

    fn record(step: u64) -> CorrectionRecord {
        CorrectionRecord {
            meta: CorrectionMeta {
                session_id: "s".into(),
                episode_id: "e".into(),
                step_index: step,
                task: "t".into(),
                correction: "move arm left".into(),
                predicted_motion: "stop".into(),
                timestamp_unix_us: 0,
                frame_format: "png".into(),
                frame_width: 0,
                frame_height: 0,
            },
            frame: vec![1, 2, 3],
        }
    }

    #[test]
    fn reopening_after_a_torn_write_keeps_every_whole_record() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("corrections.rthc");
        let rec = CorrectionRecorder::open(&path).unwrap();
        rec.append(&record(0)).unwrap();
        rec.append(&record(1)).unwrap();
        drop(rec);
        // A crash in the middle of a third append.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&encode_record(&record(2))[..7]).unwrap();
        drop(f);
        assert_eq!(read_corrections(&path).unwrap().records.len(), 2);
        let rec = CorrectionRecorder::open(&path).unwrap();
        rec.append(&record(3)).unwrap();
        let log = read_corrections(&path).unwrap();
        let steps: Vec<u64> = log.records.iter().map(|r| r.meta.step_index).collect();
        assert_eq!(steps, vec![0, 1, 3]);
        assert_eq!(log.torn_tail_bytes, 0);
    }
}
