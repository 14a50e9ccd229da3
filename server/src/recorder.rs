//! Appends corrected steps to the recording (format in
//! `rth_models::corrections`) and fsyncs before the step is acknowledged.
//! An append that fails (a full disk) is cut back off, so the file always ends
//! with a whole record. On open, a torn last record left by a crash is cut
//! off, and damage before the end is moved aside: the damaged file is kept as
//! `<name>.damaged-<unix time>` and the recording is rewritten with every
//! record that could be read.

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::Context;
use rth_models::corrections::{encode_record, encode_recording, parse_corrections, Record, MAGIC};

/// What the recording is written to: a file, or in tests one whose disk fills up.
pub trait RecordingFile: Write + Seek + Send {
    fn set_len(&mut self, len: u64) -> std::io::Result<()>;
    fn sync_data(&mut self) -> std::io::Result<()>;
}

impl RecordingFile for File {
    fn set_len(&mut self, len: u64) -> std::io::Result<()> {
        File::set_len(self, len)
    }

    fn sync_data(&mut self) -> std::io::Result<()> {
        File::sync_data(self)
    }
}

struct Appender {
    file: Box<dyn RecordingFile>,
    /// Where the last whole record ends.
    len: u64,
}

pub struct CorrectionRecorder {
    path: PathBuf,
    appender: Mutex<Appender>,
}

/// Rewrites the recording with only its readable records, keeping the damaged
/// file beside it; returns where the damaged copy went.
fn quarantine(path: &Path, records: &[Record]) -> anyhow::Result<PathBuf> {
    let stamp = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let mut aside = path.as_os_str().to_owned();
    aside.push(format!(".damaged-{stamp}"));
    let aside = PathBuf::from(aside);
    let mut fresh = path.as_os_str().to_owned();
    fresh.push(".rewrite");
    let fresh = PathBuf::from(fresh);
    let mut f = File::create(&fresh).with_context(|| format!("creating {}", fresh.display()))?;
    f.write_all(&encode_recording(records))?;
    f.sync_all()?;
    std::fs::hard_link(path, &aside)
        .or_else(|_| std::fs::copy(path, &aside).map(|_| ()))
        .with_context(|| format!("keeping the damaged recording as {}", aside.display()))?;
    std::fs::rename(&fresh, path).with_context(|| format!("replacing {}", path.display()))?;
    Ok(aside)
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
        let mut log = parse_corrections(&existing)
            .with_context(|| format!("{} is not a usable correction recording", path.display()))?;
        if !log.damaged.is_empty() {
            let lost: u64 = log.damaged.iter().map(|(_, n)| n).sum();
            let aside = quarantine(path, &log.records)?;
            tracing::warn!(
                "{}: {} damaged byte ranges ({lost} bytes) held no readable record; kept the \
                 damaged file as {} and rewrote the recording with its {} readable records",
                path.display(),
                log.damaged.len(),
                aside.display(),
                log.records.len()
            );
            log = parse_corrections(&std::fs::read(path)?)?;
        }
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
        let mut len = log.valid_len;
        if len == 0 {
            file.write_all(MAGIC)?;
            len = MAGIC.len() as u64;
        }
        file.sync_all()?;
        let shown = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
        tracing::info!(
            "recording corrections to {} ({} so far)",
            shown.display(),
            log.records.len()
        );
        Ok(Self::with_file(path, Box::new(file), len))
    }

    /// A recorder appending to `file`, whose first `len` bytes are a whole recording.
    pub fn with_file(path: &Path, file: Box<dyn RecordingFile>, len: u64) -> Self {
        Self {
            path: path.to_path_buf(),
            appender: Mutex::new(Appender { file, len }),
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record and waits until it is on disk. On failure the file
    /// is cut back to its last whole record and the error returned.
    pub fn append(&self, record: &Record) -> std::io::Result<()> {
        let bytes = encode_record(record);
        let mut a = self.appender.lock().expect("not poisoned");
        let len = a.len;
        let written = a
            .file
            .seek(SeekFrom::Start(len))
            .and_then(|_| a.file.write_all(&bytes))
            .and_then(|_| a.file.sync_data());
        match written {
            Ok(()) => {
                a.len = len + bytes.len() as u64;
                Ok(())
            }
            Err(e) => {
                // Whatever part of the record reached the file goes again; if
                // even that fails, the next append still starts at `len`.
                let _ = a.file.set_len(len).and_then(|_| a.file.sync_data());
                Err(e)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rth_models::corrections::{read_corrections, CorrectionMeta, CorrectionRecord};

    fn record(step: u64) -> Record {
        Record::Step(CorrectionRecord {
            meta: CorrectionMeta {
                session_id: "s".into(),
                episode_id: "e".into(),
                step_index: step,
                task: "t".into(),
                correction: "move arm left".into(),
                predicted_motion: "stop".into(),
                frame_format: "png".into(),
                ..Default::default()
            },
            frame: vec![1, 2, 3],
        })
    }

    fn steps(path: &Path) -> Vec<u64> {
        let log = read_corrections(path).unwrap();
        log.steps().map(|r| r.meta.step_index).collect()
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
        assert_eq!(steps(&path), vec![0, 1, 3]);
        assert_eq!(read_corrections(&path).unwrap().torn_tail_bytes, 0);
    }

    /// A file on a disk with `room` bytes left: a write beyond it stores what
    /// fits and fails with ENOSPC, as a full disk does.
    struct FillingFile {
        file: File,
        room: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    }

    impl Write for FillingFile {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            use std::sync::atomic::Ordering;
            let room = self.room.load(Ordering::SeqCst);
            if room == 0 {
                return Err(std::io::Error::from_raw_os_error(28)); // ENOSPC
            }
            let n = self.file.write(&buf[..buf.len().min(room)])?;
            self.room.fetch_sub(n, Ordering::SeqCst);
            Ok(n)
        }
        fn flush(&mut self) -> std::io::Result<()> {
            self.file.flush()
        }
    }

    impl Seek for FillingFile {
        fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
            self.file.seek(pos)
        }
    }

    impl RecordingFile for FillingFile {
        fn set_len(&mut self, len: u64) -> std::io::Result<()> {
            self.file.set_len(len)
        }
        fn sync_data(&mut self) -> std::io::Result<()> {
            self.file.sync_data()
        }
    }

    #[test]
    fn a_full_disk_fails_the_append_and_leaves_the_file_whole() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("corrections.rthc");
        drop(CorrectionRecorder::open(&path).unwrap());
        let room = std::sync::Arc::new(AtomicUsize::new(usize::MAX));
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
            .unwrap();
        let rec = CorrectionRecorder::with_file(
            &path,
            Box::new(FillingFile {
                file,
                room: room.clone(),
            }),
            MAGIC.len() as u64,
        );
        rec.append(&record(0)).unwrap();
        let whole = std::fs::metadata(&path).unwrap().len();
        room.store(30, Ordering::SeqCst); // the disk fills in the middle of the next record
        let err = rec.append(&record(1)).unwrap_err();
        assert_eq!(err.raw_os_error(), Some(28));
        assert_eq!(std::fs::metadata(&path).unwrap().len(), whole);
        room.store(usize::MAX, Ordering::SeqCst); // space freed
        rec.append(&record(2)).unwrap();
        assert_eq!(steps(&path), vec![0, 2]);
        let log = read_corrections(&path).unwrap();
        assert!(log.damaged.is_empty() && log.torn_tail_bytes == 0);
    }

    #[test]
    fn a_server_starts_on_a_damaged_recording_and_keeps_every_readable_record() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("corrections.rthc");
        // What the old writer left after a full disk: a partial record, then more.
        let mut bytes = MAGIC.to_vec();
        bytes.extend(encode_record(&record(0)));
        bytes.extend_from_slice(&encode_record(&record(1))[..40]);
        bytes.extend(encode_record(&record(2)));
        std::fs::write(&path, &bytes).unwrap();
        let rec = CorrectionRecorder::open(&path).unwrap();
        rec.append(&record(3)).unwrap();
        assert_eq!(steps(&path), vec![0, 2, 3]);
        assert!(read_corrections(&path).unwrap().damaged.is_empty());
        let aside: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.starts_with("corrections.rthc.damaged-"))
            .collect();
        assert_eq!(aside.len(), 1, "{aside:?}");
        assert_eq!(std::fs::read(dir.path().join(&aside[0])).unwrap(), bytes);
    }
}
