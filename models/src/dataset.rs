//! Reader for `rth-dataset/1` demonstration datasets, the layout written by the
//! Python collector (`rth-collect`, `client/python/rth_client/dataset.py`):
//!
//! ```text
//! <root>/meta/info.json        format, fps, image size, action/state names, tasks, counts, chunks
//! <root>/meta/episodes.jsonl   one JSON object per episode
//! <root>/data/chunk-NNN.parquet one row per step: episode_index, frame_index, task,
//!                              image (PNG), state, action, motion, done, and
//!                              where info.json has object_position_names,
//!                              objects (the objects' positions, for training only)
//! ```
//!
//! Every check names the file, row and column that failed it.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{ListAccessor, Row, RowAccessor};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::motion::LanguageMotion;

pub const FORMAT: &str = "rth-dataset/1";
const COLUMNS: [&str; 8] = [
    "episode_index",
    "frame_index",
    "task",
    "image",
    "state",
    "action",
    "motion",
    "done",
];
const OBJECTS_COLUMN: &str = "objects";

#[derive(Debug, Clone, Deserialize, Serialize)]
pub struct DatasetInfo {
    pub format: String,
    pub fps: u32,
    pub image_size: u32,
    pub image_encoding: String,
    pub action_names: Vec<String>,
    pub state_names: Vec<String>,
    pub tasks: Vec<String>,
    pub total_episodes: u64,
    pub total_frames: u64,
    pub chunks: Vec<String>,
    pub labeler: String,
    #[serde(default)]
    pub source: String,
    /// Every recorded action is the expert's at the state shown, though a
    /// policy drove (a DAgger collection): a failed episode's steps teach as
    /// well as a successful one's, so training keeps them. A failed
    /// demonstration teaches failure, so other datasets leave this false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub keep_failed_episodes: bool,
    /// What each step's `objects` column holds, where the simulator knew where
    /// the objects were (empty: the dataset has no such column). Training may
    /// supervise with it; a policy never reads it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub object_position_names: Vec<String>,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
pub struct EpisodeMeta {
    pub episode_index: u64,
    pub task: String,
    pub seed: i64,
    pub length: u64,
    pub success: bool,
    pub chunk: usize,
}

/// One step: what the robot saw before `action`, and the motion the labeler gave it.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStep {
    pub episode_index: u64,
    pub frame_index: u64,
    pub task: String,
    pub image_png: Vec<u8>,
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub motion: String,
    pub done: bool,
    /// The objects' positions at the frame (`object_position_names`; empty
    /// where the dataset has none).
    pub objects: Vec<f32>,
}

impl DatasetStep {
    pub fn decode_image(&self) -> Result<image::RgbImage> {
        let img = image::load_from_memory_with_format(&self.image_png, image::ImageFormat::Png)
            .map_err(|e| {
                ModelError::InvalidFrame(format!(
                    "episode {} frame {}: column image: {e}",
                    self.episode_index, self.frame_index
                ))
            })?;
        Ok(img.to_rgb8())
    }
}

#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct TaskCount {
    pub episodes: u64,
    pub frames: u64,
}

/// Counts from a full pass over a dataset, after every check passed.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DatasetSummary {
    pub episodes: u64,
    pub frames: u64,
    pub successful_episodes: u64,
    pub tasks: BTreeMap<String, TaskCount>,
    /// Each distinct motion and how many steps carry it.
    pub motions: BTreeMap<String, u64>,
}

#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    pub episodes: Vec<EpisodeMeta>,
}

fn bad(path: &Path, reason: impl std::fmt::Display) -> ModelError {
    ModelError::Dataset {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Row `n`'s list column at `column` (named `name`): exactly `expected` finite floats.
fn float_list(
    path: &Path,
    n: usize,
    row: &Row,
    column: usize,
    name: &str,
    expected: usize,
) -> Result<Vec<f32>> {
    let field =
        |e: parquet::errors::ParquetError| bad(path, format!("row {n}: column {name}: {e}"));
    let list = row.get_list(column).map_err(field)?;
    let values = (0..list.len())
        .map(|i| list.get_float(i))
        .collect::<std::result::Result<Vec<f32>, _>>()
        .map_err(field)?;
    if values.len() != expected || values.iter().any(|v| !v.is_finite()) {
        return Err(bad(
            path,
            format!("row {n}: column {name}: expected {expected} finite values, got {values:?}"),
        ));
    }
    Ok(values)
}

impl Dataset {
    /// Reads and checks the metadata; steps are read lazily by [`Dataset::steps`].
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join("meta/info.json");
        if !root.is_dir() {
            return Err(bad(&root, "no such directory"));
        }
        if !info_path.is_file() {
            return Err(bad(
                &info_path,
                "missing: not a dataset, or its collection was interrupted",
            ));
        }
        let info: DatasetInfo =
            serde_json::from_str(&read_text(&info_path)?).map_err(|e| bad(&info_path, e))?;
        if info.format != FORMAT {
            return Err(bad(
                &info_path,
                format!("format is {:?}, expected {FORMAT:?}", info.format),
            ));
        }
        if info.image_encoding != "png" {
            return Err(bad(
                &info_path,
                format!(
                    "image_encoding is {:?}, expected \"png\"",
                    info.image_encoding
                ),
            ));
        }
        for chunk in &info.chunks {
            if chunk.contains("..") || Path::new(chunk).is_absolute() {
                return Err(bad(
                    &info_path,
                    format!("chunks: {chunk:?} is outside the dataset"),
                ));
            }
        }
        let episodes_path = root.join("meta/episodes.jsonl");
        let mut episodes = Vec::new();
        for (n, line) in read_text(&episodes_path)?.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let episode: EpisodeMeta = serde_json::from_str(line)
                .map_err(|e| bad(&episodes_path, format!("line {}: {e}", n + 1)))?;
            if episode.episode_index != episodes.len() as u64 {
                return Err(bad(
                    &episodes_path,
                    format!(
                        "line {}: episode_index {} out of order",
                        n + 1,
                        episode.episode_index
                    ),
                ));
            }
            if episode.chunk >= info.chunks.len() {
                return Err(bad(
                    &episodes_path,
                    format!("line {}: chunk {} does not exist", n + 1, episode.chunk),
                ));
            }
            episodes.push(episode);
        }
        if episodes.len() as u64 != info.total_episodes {
            return Err(bad(
                &episodes_path,
                format!(
                    "{} episodes, but info.json says total_episodes = {}",
                    episodes.len(),
                    info.total_episodes
                ),
            ));
        }
        Ok(Self {
            root,
            info,
            episodes,
        })
    }

    /// The steps of one chunk file, in file order, each checked for shape.
    pub fn chunk_steps(&self, chunk: usize) -> Result<Vec<DatasetStep>> {
        let name = self.info.chunks.get(chunk).ok_or_else(|| {
            bad(
                &self.root,
                format!("chunk {chunk} of {}", self.info.chunks.len()),
            )
        })?;
        let path = self.root.join(name);
        let file = File::open(&path).map_err(|source| ModelError::Io {
            path: path.clone(),
            source,
        })?;
        let reader = SerializedFileReader::new(file).map_err(|e| bad(&path, e))?;
        let fields = reader
            .metadata()
            .file_metadata()
            .schema_descr()
            .root_schema()
            .get_fields()
            .iter()
            .map(|f| f.name().to_string())
            .collect::<Vec<_>>();
        let mut index = [0usize; COLUMNS.len()];
        for (slot, column) in index.iter_mut().zip(COLUMNS) {
            *slot = fields
                .iter()
                .position(|f| f == column)
                .ok_or_else(|| bad(&path, format!("missing column {column}")))?;
        }
        let objects = if self.info.object_position_names.is_empty() {
            None
        } else {
            Some(
                fields
                    .iter()
                    .position(|f| f == OBJECTS_COLUMN)
                    .ok_or_else(|| {
                        bad(
                            &path,
                            format!(
                                "missing column {OBJECTS_COLUMN} (info.json has object_position_names)"
                            ),
                        )
                    })?,
            )
        };
        let rows = reader.get_row_iter(None).map_err(|e| bad(&path, e))?;
        let mut steps = Vec::new();
        for (n, row) in rows.enumerate() {
            let row = row.map_err(|e| bad(&path, format!("row {n}: {e}")))?;
            let mut step = self.step_from_row(&path, n, &row, &index)?;
            if let Some(column) = objects {
                step.objects = float_list(
                    &path,
                    n,
                    &row,
                    column,
                    OBJECTS_COLUMN,
                    self.info.object_position_names.len(),
                )?;
            }
            steps.push(step);
        }
        Ok(steps)
    }

    fn step_from_row(
        &self,
        path: &Path,
        n: usize,
        row: &Row,
        index: &[usize; COLUMNS.len()],
    ) -> Result<DatasetStep> {
        let field = |col: usize, e: parquet::errors::ParquetError| {
            bad(path, format!("row {n}: column {}: {e}", COLUMNS[col]))
        };
        let floats = |col: usize, expected: usize| {
            float_list(path, n, row, index[col], COLUMNS[col], expected)
        };
        let index_of = |col: usize| -> Result<u64> {
            let v = row.get_long(index[col]).map_err(|e| field(col, e))?;
            u64::try_from(v)
                .map_err(|_| bad(path, format!("row {n}: column {}: {v} < 0", COLUMNS[col])))
        };
        Ok(DatasetStep {
            episode_index: index_of(0)?,
            frame_index: index_of(1)?,
            task: row.get_string(index[2]).map_err(|e| field(2, e))?.clone(),
            image_png: row
                .get_bytes(index[3])
                .map_err(|e| field(3, e))?
                .data()
                .to_vec(),
            state: floats(4, self.info.state_names.len())?,
            action: floats(5, self.info.action_names.len())?,
            motion: row.get_string(index[6]).map_err(|e| field(6, e))?.clone(),
            done: row.get_bool(index[7]).map_err(|e| field(7, e))?,
            objects: vec![],
        })
    }

    /// All steps, chunk by chunk (one chunk in memory at a time).
    pub fn steps(&self) -> impl Iterator<Item = Result<DatasetStep>> + '_ {
        (0..self.info.chunks.len()).flat_map(move |c| match self.chunk_steps(c) {
            Ok(steps) => steps.into_iter().map(Ok).collect::<Vec<_>>(),
            Err(e) => vec![Err(e)],
        })
    }

    /// A full pass: steps agree with the episode list, frames decode to the
    /// declared size, and every motion parses as a language motion.
    pub fn validate(&self) -> Result<DatasetSummary> {
        let mut summary = DatasetSummary {
            episodes: self.episodes.len() as u64,
            frames: 0,
            successful_episodes: self.episodes.iter().filter(|e| e.success).count() as u64,
            tasks: BTreeMap::new(),
            motions: BTreeMap::new(),
        };
        let mut seen = vec![0u64; self.episodes.len()];
        for step in self.steps() {
            let step = step?;
            let at = format!("episode {} frame {}", step.episode_index, step.frame_index);
            let wrong = |reason: String| bad(&self.root, format!("{at}: {reason}"));
            let meta = self
                .episodes
                .get(step.episode_index as usize)
                .ok_or_else(|| wrong("episode_index not in meta/episodes.jsonl".into()))?;
            let expected_frame = &mut seen[step.episode_index as usize];
            if step.frame_index != *expected_frame {
                return Err(wrong(format!("frame_index, expected {expected_frame}")));
            }
            *expected_frame += 1;
            if step.task != meta.task {
                return Err(wrong(format!(
                    "task {:?}, episode says {:?}",
                    step.task, meta.task
                )));
            }
            if step.done != (step.frame_index + 1 == meta.length) {
                return Err(wrong(format!(
                    "done = {} with length {}",
                    step.done, meta.length
                )));
            }
            let img = step.decode_image()?;
            if img.width() != self.info.image_size || img.height() != self.info.image_size {
                return Err(wrong(format!(
                    "image is {}x{}, info.json says {}",
                    img.width(),
                    img.height(),
                    self.info.image_size
                )));
            }
            LanguageMotion::parse(&step.motion).map_err(|e| wrong(format!("motion: {e}")))?;
            summary.frames += 1;
            let task = summary.tasks.entry(step.task.clone()).or_default();
            task.frames += 1;
            if step.frame_index == 0 {
                task.episodes += 1;
            }
            *summary.motions.entry(step.motion).or_default() += 1;
        }
        for (meta, count) in self.episodes.iter().zip(&seen) {
            if *count != meta.length {
                return Err(bad(
                    &self.root,
                    format!(
                        "episode {}: {count} steps in data/, length {} in meta/episodes.jsonl",
                        meta.episode_index, meta.length
                    ),
                ));
            }
        }
        if summary.frames != self.info.total_frames {
            return Err(bad(
                &self.root,
                format!(
                    "{} steps in data/, info.json says total_frames = {}",
                    summary.frames, self.info.total_frames
                ),
            ));
        }
        Ok(summary)
    }
}
