//! Training examples from `rth-dataset/1` directories, held in memory: one
//! [`Example`] per step with its frame as RGB8, its tokenized prompts and
//! targets for both RT-H queries, split into train and validation by episode.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::imageops::FilterType;
use rand::{rngs::StdRng, seq::SliceRandom, Rng, SeedableRng};

use crate::config::{ImageNormalization, MotionTarget, TrainingData};
use crate::dataset::Dataset;
use crate::error::{ModelError, Result};
use crate::policy::Policy;

/// One step of a demonstration, ready to train both queries on.
#[derive(Debug, Clone)]
pub struct Example {
    /// Index into [`Examples::episodes`].
    pub episode: usize,
    pub frame_index: usize,
    pub task: String,
    /// `image_size`² RGB8 pixels, row-major.
    pub pixels: Vec<u8>,
    /// The robot state the frame was seen in (the dataset's `state_names`).
    pub state: Vec<f32>,
    /// Where the objects were at the frame (the dataset's
    /// `object_position_names`; empty where it has none): a training target only.
    pub objects: Vec<f32>,
    /// The action to learn: this step's, or a later step's with an action delay.
    pub action: Vec<f32>,
    /// The labeled motion of `action` (the action query's condition).
    pub motion: String,
    /// The motion query's target. By default the labeled motion of the step
    /// after `motion`'s (RT-H's motion query predicts one step ahead, which
    /// asynchronous querying uses; the last step of an episode keeps its
    /// own); `motion` itself with [`MotionTarget::Current`].
    pub motion_query_target: String,
    /// Action-bin tokens of `action`, one per dimension.
    pub action_tokens: Vec<u32>,
    /// Word tokens of `motion_query_target`, then `<eos>`.
    pub motion_query_tokens: Vec<u32>,
    /// The action prompt with the previous step's labeled motion (the first
    /// step's own): what a motion query that lags one step would give.
    pub lagged_action_prompt: Vec<u32>,
    pub motion_prompt: Vec<u32>,
    pub action_prompt: Vec<u32>,
    pub flat_prompt: Vec<u32>,
}

#[derive(Debug, Clone)]
pub struct EpisodeInfo {
    pub dataset: usize,
    pub task: String,
    pub seed: i64,
    /// Indices of its steps in [`Examples::all`], in frame order.
    pub steps: Vec<usize>,
}

/// Every step of the successful episodes of some datasets.
pub struct Examples {
    pub all: Vec<Example>,
    pub episodes: Vec<EpisodeInfo>,
    pub sources: Vec<TrainingData>,
    pub image_size: usize,
}

impl Examples {
    /// Reads the datasets' successful episodes (failed demonstrations teach
    /// failure), and every episode of a dataset that says
    /// `keep_failed_episodes` (expert labels on a policy's rollouts), and tokenizes them with `policy`'s tokenizer, prompts and
    /// action tokenizer. Labels come from the datasets (the Rust labeler).
    /// `include_failed` keeps failed episodes too (for tiny test datasets).
    /// `action_delay` pairs each frame with the targets of the step that many
    /// steps later (see [`Examples::delay_targets`]); `motion_target` picks
    /// the motion query's target (see [`MotionTarget`]).
    pub fn load(
        dirs: &[PathBuf],
        policy: &Policy,
        include_failed: bool,
        action_delay: usize,
        motion_target: MotionTarget,
        mut progress: impl FnMut(usize),
    ) -> Result<Self> {
        let size = policy.config.image_size;
        let mut out = Examples {
            all: vec![],
            episodes: vec![],
            sources: vec![],
            image_size: size,
        };
        let mut prompt_cache: HashMap<(String, String), Vec<u32>> = HashMap::new();
        for (d, dir) in dirs.iter().enumerate() {
            let dataset = Dataset::open(dir)?;
            if policy.reads_state() && dataset.info.state_names != policy.config.state_names {
                return Err(dataset_error(
                    dir,
                    format!(
                        "state_names {:?} are not the ones the checkpoint reads {:?}",
                        dataset.info.state_names, policy.config.state_names
                    ),
                ));
            }
            if dataset.info.action_names != policy.actions.space().names() {
                return Err(dataset_error(
                    dir,
                    format!(
                        "action_names {:?} are not the checkpoint's action space {:?}",
                        dataset.info.action_names,
                        policy.actions.space().names()
                    ),
                ));
            }
            let good: HashMap<u64, &crate::dataset::EpisodeMeta> = dataset
                .episodes
                .iter()
                .filter(|e| e.success || include_failed || dataset.info.keep_failed_episodes)
                .map(|e| (e.episode_index, e))
                .collect();
            let mut by_episode: HashMap<u64, usize> = HashMap::new();
            let mut seeds: Vec<i64> = vec![];
            let first = out.all.len();
            for chunk in 0..dataset.info.chunks.len() {
                for step in dataset.chunk_steps(chunk)? {
                    let Some(meta) = good.get(&step.episode_index) else {
                        continue;
                    };
                    let episode = *by_episode.entry(step.episode_index).or_insert_with(|| {
                        seeds.push(meta.seed);
                        out.episodes.push(EpisodeInfo {
                            dataset: d,
                            task: meta.task.clone(),
                            seed: meta.seed,
                            steps: vec![],
                        });
                        out.episodes.len() - 1
                    });
                    let img = step.decode_image()?;
                    let img = if img.width() as usize == size && img.height() as usize == size {
                        img
                    } else {
                        image::imageops::resize(
                            &img,
                            size as u32,
                            size as u32,
                            FilterType::Triangle,
                        )
                    };
                    let bins = policy.actions.tokenize(&step.action)?;
                    let key = (step.task.clone(), step.motion.clone());
                    let action_prompt = match prompt_cache.get(&key) {
                        Some(p) => p.clone(),
                        None => {
                            let p = policy.action_prompt(&step.task, &step.motion)?;
                            prompt_cache.insert(key, p.clone());
                            p
                        }
                    };
                    out.episodes[episode].steps.push(out.all.len());
                    out.all.push(Example {
                        episode,
                        frame_index: step.frame_index as usize,
                        motion_prompt: policy.motion_prompt(&step.task)?,
                        flat_prompt: policy.flat_prompt(&step.task)?,
                        lagged_action_prompt: action_prompt.clone(),
                        action_prompt,
                        task: step.task,
                        pixels: img.into_raw(),
                        state: step.state,
                        objects: step.objects,
                        action_tokens: bins
                            .iter()
                            .map(|&b| policy.tokenizer.action_id(b))
                            .collect(),
                        action: step.action,
                        motion: step.motion.clone(),
                        motion_query_target: step.motion,
                        motion_query_tokens: vec![],
                    });
                    progress(out.all.len());
                }
            }
            seeds.sort_unstable();
            out.sources.push(TrainingData {
                path: dir.display().to_string(),
                episodes: by_episode.len(),
                frames: out.all.len() - first,
                seeds: match (seeds.first(), seeds.last()) {
                    (Some(a), Some(b)) => format!("{a}..={b}"),
                    _ => "none".into(),
                },
            });
        }
        if out.all.is_empty() {
            return Err(ModelError::Dataset {
                path: dirs.first().cloned().unwrap_or_default(),
                reason: "no steps of successful episodes to train on".into(),
            });
        }
        for ep in &mut out.episodes {
            ep.steps.sort_by_key(|&i| out.all[i].frame_index);
        }
        out.delay_targets(action_delay);
        out.link_lagged_prompts();
        out.link_motion_targets(policy, motion_target)?;
        Ok(out)
    }

    /// Makes each step's action and motion (the action query's target and
    /// condition) those of the step `delay` steps later in its episode, the
    /// last step's where the episode ends sooner; frame and state stay. A
    /// robot that sends its next frame while the current action executes
    /// applies each answer one control period after the frame it was computed
    /// from: trained with delay 1, the policy answers with the action for the
    /// state the robot will be in. The motion query's target follows (the
    /// motion one step after the delayed one).
    fn delay_targets(&mut self, delay: usize) {
        if delay == 0 {
            return;
        }
        for ep in &self.episodes {
            let Some(last) = ep.steps.len().checked_sub(1) else {
                continue;
            };
            let targets: Vec<_> = (0..ep.steps.len())
                .map(|k| {
                    let later = &self.all[ep.steps[(k + delay).min(last)]];
                    (
                        later.action.clone(),
                        later.action_tokens.clone(),
                        later.motion.clone(),
                        later.action_prompt.clone(),
                    )
                })
                .collect();
            for (&i, (action, action_tokens, motion, action_prompt)) in ep.steps.iter().zip(targets)
            {
                let ex = &mut self.all[i];
                ex.action = action;
                ex.action_tokens = action_tokens;
                ex.motion = motion;
                ex.action_prompt = action_prompt;
            }
        }
    }

    fn link_lagged_prompts(&mut self) {
        for ep in &self.episodes {
            for (k, &i) in ep.steps.iter().enumerate().skip(1) {
                self.all[i].lagged_action_prompt = self.all[ep.steps[k - 1]].action_prompt.clone();
            }
        }
    }

    fn link_motion_targets(&mut self, policy: &Policy, target: MotionTarget) -> Result<()> {
        let ahead = match target {
            MotionTarget::Next => 1,
            MotionTarget::Current => 0,
        };
        for ep in &self.episodes {
            for (k, &i) in ep.steps.iter().enumerate() {
                let next = ep.steps.get(k + ahead).copied().unwrap_or(i);
                self.all[i].motion_query_target = self.all[next].motion.clone();
            }
        }
        for ex in &mut self.all {
            let mut tokens = policy.tokenizer.encode(&ex.motion_query_target)?;
            if tokens.len() > policy.config.max_motion_tokens {
                return Err(ModelError::InvalidPrompt(format!(
                    "motion {:?} has {} tokens, the checkpoint allows {}",
                    ex.motion_query_target,
                    tokens.len(),
                    policy.config.max_motion_tokens
                )));
            }
            tokens.push(policy.tokenizer.eos);
            ex.motion_query_tokens = tokens;
        }
        Ok(())
    }

    /// Normalized `[3, S, S]` pixels of the steps `idx`, augmented with `rng`.
    pub fn pixels(
        &self,
        idx: &[usize],
        norm: &ImageNormalization,
        aug: &Augmentation,
        rng: &mut StdRng,
        device: &Device,
    ) -> Result<Vec<Tensor>> {
        idx.iter()
            .map(|&i| frame_pixels(&self.all[i].pixels, self.image_size, norm, aug, rng, device))
            .collect()
    }

    /// The recorded object positions of the steps `idx`.
    pub fn objects(&self, idx: &[usize]) -> Vec<&[f32]> {
        idx.iter()
            .map(|&i| self.all[i].objects.as_slice())
            .collect()
    }

    /// The robot states of the steps `idx`.
    pub fn states(&self, idx: &[usize]) -> Vec<Vec<f32>> {
        idx.iter().map(|&i| self.all[i].state.clone()).collect()
    }

    /// Per-value mean and standard deviation of the robot states of the steps
    /// `idx`; a value that never varies gets std 1 (it carries nothing to scale).
    pub fn state_moments(&self, idx: &[usize]) -> (Vec<f32>, Vec<f32>) {
        let dim = idx.first().map_or(0, |&i| self.all[i].state.len());
        let n = idx.len().max(1) as f64;
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for &i in idx {
            for (k, &v) in self.all[i].state.iter().enumerate().take(dim) {
                sum[k] += v as f64;
                sq[k] += (v as f64) * (v as f64);
            }
        }
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| {
                let sd = (q / n - m * m).max(0.0).sqrt();
                if sd > 1e-6 {
                    sd as f32
                } else {
                    1.0
                }
            })
            .collect();
        (mean.into_iter().map(|m| m as f32).collect(), std)
    }

    /// The mean normalized frame of the steps `idx`, `[1, 3, S, S]` (no augmentation).
    pub fn mean_pixels(
        &self,
        idx: &[usize],
        norm: &ImageNormalization,
        device: &Device,
    ) -> Result<Tensor> {
        let plane = self.image_size * self.image_size;
        let mut sums = vec![0u64; 3 * plane];
        for &i in idx {
            for (p, rgb) in self.all[i].pixels.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    sums[c * plane + p] += rgb[c] as u64;
                }
            }
        }
        let n = idx.len().max(1) as f64;
        let mean: Vec<f32> = sums
            .iter()
            .enumerate()
            .map(|(k, &s)| {
                let c = k / plane;
                ((s as f64 / n / 255.0) as f32 - norm.mean[c]) / norm.std[c]
            })
            .collect();
        let size = self.image_size;
        Ok(Tensor::from_vec(mean, (1, 3, size, size), device)?)
    }

    /// Splits episodes into (train, validation) step indices: a seeded shuffle
    /// of each task's episodes, `val_fraction` of them (at least one per task
    /// with two or more episodes) held out.
    pub fn split(&self, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let mut by_task: std::collections::BTreeMap<&str, Vec<usize>> = Default::default();
        for (i, ep) in self.episodes.iter().enumerate() {
            by_task.entry(ep.task.as_str()).or_default().push(i);
        }
        let mut rng = StdRng::seed_from_u64(seed ^ SPLIT_SALT);
        let (mut train, mut val) = (vec![], vec![]);
        for episodes in by_task.values_mut() {
            episodes.shuffle(&mut rng);
            let n_val = if episodes.len() < 2 {
                0
            } else {
                ((episodes.len() as f64 * val_fraction).round() as usize).max(1)
            };
            for (k, &e) in episodes.iter().enumerate() {
                let target = if k < n_val { &mut val } else { &mut train };
                target.extend(&self.episodes[e].steps);
            }
        }
        if val.is_empty() && self.episodes.len() >= 2 {
            // Every task has a single episode: hold out the last one.
            let last = &self.episodes[self.episodes.len() - 1].steps;
            train.retain(|i| !last.contains(i));
            val.extend(last);
        }
        train.sort_unstable();
        val.sort_unstable();
        (train, val)
    }
}

/// Keeps the split's shuffle apart from other uses of the run's seed.
const SPLIT_SALT: u64 = 0x5eed_5911;

fn dataset_error(dir: &Path, reason: String) -> ModelError {
    ModelError::Dataset {
        path: dir.to_path_buf(),
        reason,
    }
}

/// Image augmentation that suits a fixed camera: a small random shift (edge
/// pixels repeat) and colour jitter (brightness, contrast, per-channel gain).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augmentation {
    pub max_shift: i32,
    pub brightness: f32,
    pub contrast: f32,
    pub channel_gain: f32,
}

impl Augmentation {
    pub const NONE: Augmentation = Augmentation {
        max_shift: 0,
        brightness: 0.0,
        contrast: 0.0,
        channel_gain: 0.0,
    };
}

impl Default for Augmentation {
    fn default() -> Self {
        Self {
            max_shift: 3,
            brightness: 0.1,
            contrast: 0.1,
            channel_gain: 0.05,
        }
    }
}

/// Normalized `[3, S, S]` pixels of an RGB8 frame, augmented with `rng`.
pub fn frame_pixels(
    pixels: &[u8],
    size: usize,
    norm: &ImageNormalization,
    aug: &Augmentation,
    rng: &mut StdRng,
    device: &Device,
) -> Result<Tensor> {
    let mut jitter = |range: f32| {
        if range > 0.0 {
            rng.random_range(-range..=range)
        } else {
            0.0
        }
    };
    let brightness = jitter(aug.brightness);
    let contrast = 1.0 + jitter(aug.contrast);
    let gains = [
        1.0 + jitter(aug.channel_gain),
        1.0 + jitter(aug.channel_gain),
        1.0 + jitter(aug.channel_gain),
    ];
    let (dx, dy) = if aug.max_shift > 0 {
        (
            rng.random_range(-aug.max_shift..=aug.max_shift),
            rng.random_range(-aug.max_shift..=aug.max_shift),
        )
    } else {
        (0, 0)
    };
    let plane = size * size;
    let last = size as i32 - 1;
    let mut chw = vec![0f32; 3 * plane];
    for y in 0..size {
        let sy = (y as i32 + dy).clamp(0, last) as usize;
        for x in 0..size {
            let sx = (x as i32 + dx).clamp(0, last) as usize;
            let src = 3 * (sy * size + sx);
            for c in 0..3 {
                let p = pixels[src + c] as f32 / 255.0;
                let p = ((p - 0.5) * contrast + 0.5 + brightness) * gains[c];
                chw[c * plane + y * size + x] = (p.clamp(0.0, 1.0) - norm.mean[c]) / norm.std[c];
            }
        }
    }
    Ok(Tensor::from_vec(chw, (3, size, size), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_augmentation_matches_the_serving_preprocessing() {
        let size = 8;
        let pixels: Vec<u8> = (0..size * size * 3).map(|i| (i * 7 % 256) as u8).collect();
        let norm = ImageNormalization::default();
        let mut rng = StdRng::seed_from_u64(0);
        let ours = frame_pixels(
            &pixels,
            size,
            &norm,
            &Augmentation::NONE,
            &mut rng,
            &Device::Cpu,
        )
        .unwrap();
        let img = image::RgbImage::from_raw(size as u32, size as u32, pixels.clone()).unwrap();
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png).unwrap();
        let served = crate::image_input::frame_to_tensor(
            crate::Frame::Encoded(png.get_ref()),
            size,
            &norm,
            &Device::Cpu,
        )
        .unwrap();
        let diff = crate::nn::max_abs_diff(&ours, &served).unwrap();
        assert!(diff < 1e-6, "{diff}");
    }

    #[test]
    fn shifts_stay_within_the_limit_and_repeat_edges() {
        let size = 6;
        // A frame whose red channel is the column index.
        let pixels: Vec<u8> = (0..size * size)
            .flat_map(|i| [(i % size) as u8, 0, 0])
            .collect();
        let norm = ImageNormalization {
            mean: [0.0; 3],
            std: [1.0 / 255.0; 3],
        };
        let aug = Augmentation {
            max_shift: 2,
            ..Augmentation::NONE
        };
        for seed in 0..20 {
            let mut rng = StdRng::seed_from_u64(seed);
            let t = frame_pixels(&pixels, size, &norm, &aug, &mut rng, &Device::Cpu).unwrap();
            let row: Vec<f32> = t.get(0).unwrap().get(0).unwrap().to_vec1().unwrap();
            let shift = row[2].round() as i32 - 2;
            assert!(shift.abs() <= 2, "{row:?}");
            for (x, v) in row.iter().enumerate() {
                let want = (x as i32 + shift).clamp(0, size as i32 - 1) as f32;
                assert!((v - want).abs() < 1e-3, "{row:?}");
            }
        }
    }
}
