//! `config.json` of a checkpoint: architecture sizes, image preprocessing,
//! action space, labeler thresholds, prompts, and whether it was ever trained.

use serde::{Deserialize, Serialize};

use crate::action::ActionSpace;
use crate::error::{ModelError, Result};
use crate::image_input::Resample;
use crate::motion::{LabelerConfig, MotionLabeler};
use crate::nn::Activation;
use crate::prompts::PromptTemplates;

/// Sizes of the ViT and the encoder-decoder transformer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArchConfig {
    /// Square input size in pixels after resizing.
    pub image_size: usize,
    pub patch_size: usize,
    /// Model width, shared by the ViT and the encoder-decoder.
    pub width: usize,
    pub heads: usize,
    pub mlp_dim: usize,
    pub vit_layers: usize,
    pub encoder_layers: usize,
    pub decoder_layers: usize,
    pub vocab_size: usize,
    /// Longest prompt, in tokens, the encoder has positions for.
    pub max_prompt_len: usize,
    /// Longest output, in tokens including the start token, the decoder has positions for.
    pub max_decode_len: usize,
    pub layer_norm_eps: f64,
    pub activation: Activation,
    /// Length of the robot state (proprioception) the model reads beside the
    /// frame, as one extra image-side token; 0 for a model that sees only pixels.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub state_dim: usize,
    /// Spatial-softmax keypoints read off the ViT's patch features: each is
    /// the expected patch position under a learned softmax over patches, and
    /// their coordinates together form one more image-side token. 0: none.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub keypoints: usize,
    /// A patch-wise stem (the hierarchical-MLP stem of Touvron et al. 2022,
    /// a stack of convolutions whose kernel equals their stride): each
    /// patch's cells of `stem_cell` px go through one shared linear map and
    /// the activation, and the patch embedding mixes the cells' features.
    /// It sees colour edges inside a patch at the cost of no extra tokens.
    /// 0: the patch embedding reads the pixels directly.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stem_cell: usize,
    /// Features per stem cell (with `stem_cell > 0`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub stem_channels: usize,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_zero_f64(x: &f64) -> bool {
    *x == 0.0
}

/// Which step's labeled motion the motion query learns for a frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionTarget {
    /// The next step's (the paper's asynchronous querying: the answer is
    /// applied one step after its frame).
    #[default]
    Next,
    /// The frame's own step's (synchronous querying: the answer conditions
    /// the action query on the same frame).
    Current,
}

impl MotionTarget {
    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "next" => Ok(Self::Next),
            "current" => Ok(Self::Current),
            other => Err(ModelError::InvalidConfig(format!(
                "--motion-target {other:?}: use next or current"
            ))),
        }
    }

    fn is_next(&self) -> bool {
        *self == Self::Next
    }
}

impl ArchConfig {
    /// The committed default: 96 px frames in 64 patches, width 128.
    pub fn tiny(vocab_size: usize) -> Self {
        Self {
            image_size: 96,
            patch_size: 12,
            width: 128,
            heads: 4,
            mlp_dim: 512,
            vit_layers: 3,
            encoder_layers: 2,
            decoder_layers: 2,
            vocab_size,
            max_prompt_len: 48,
            max_decode_len: 16,
            layer_norm_eps: 1e-5,
            activation: Activation::QuickGelu,
            state_dim: 0,
            keypoints: 0,
            stem_cell: 0,
            stem_channels: 0,
        }
    }

    /// STACK-NOTES' measured model: 96 px, width 192, 4 ViT layers, 3+3 encoder-decoder.
    pub fn small(vocab_size: usize) -> Self {
        Self {
            width: 192,
            heads: 4,
            mlp_dim: 768,
            vit_layers: 4,
            encoder_layers: 3,
            decoder_layers: 3,
            ..Self::tiny(vocab_size)
        }
    }

    /// A model small enough to train a few steps in a unit test: 24 px frames
    /// in 16 patches, width 32, one layer of each kind.
    pub fn micro(vocab_size: usize) -> Self {
        Self {
            image_size: 24,
            patch_size: 6,
            width: 32,
            heads: 2,
            mlp_dim: 64,
            vit_layers: 1,
            encoder_layers: 1,
            decoder_layers: 1,
            ..Self::tiny(vocab_size)
        }
    }

    /// `tiny` with 8 px patches: 144 patches of the 96 px frame, a cube about
    /// 1.5 patches wide (issue #32's "see the objects").
    pub fn tiny_p8(vocab_size: usize) -> Self {
        Self {
            patch_size: 8,
            ..Self::tiny(vocab_size)
        }
    }

    /// `tiny` with a patch-wise stem of 4 px cells, 64 features each: still
    /// 64 patches of 12 px, each embedded from its 3×3 cells' features.
    pub fn tiny_stem(vocab_size: usize) -> Self {
        Self {
            stem_cell: 4,
            stem_channels: 64,
            ..Self::tiny(vocab_size)
        }
    }

    /// `tiny` with a finer stem: 2 px cells, 32 features each (6×6 per patch).
    pub fn tiny_stem2(vocab_size: usize) -> Self {
        Self {
            stem_cell: 2,
            stem_channels: 32,
            ..Self::tiny(vocab_size)
        }
    }

    /// The preset names [`Self::by_name`] knows, for messages.
    pub const PRESETS: &'static str = "tiny, tiny-p8, tiny-stem, tiny-stem2 or small";

    pub fn by_name(preset: &str, vocab_size: usize) -> Option<Self> {
        match preset {
            "tiny" => Some(Self::tiny(vocab_size)),
            "tiny-p8" => Some(Self::tiny_p8(vocab_size)),
            "tiny-stem" => Some(Self::tiny_stem(vocab_size)),
            "tiny-stem2" => Some(Self::tiny_stem2(vocab_size)),
            "small" => Some(Self::small(vocab_size)),
            _ => None,
        }
    }

    pub fn patch_tokens(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }

    /// Stem cells along a patch's side (0 without a stem).
    pub fn stem_cells_per_side(&self) -> usize {
        self.patch_size.checked_div(self.stem_cell).unwrap_or(0)
    }

    /// Inputs of the patch embedding: a patch's pixels, or its stem cells' features.
    pub fn patch_embed_inputs(&self) -> usize {
        match self.stem_cell {
            0 => 3 * self.patch_size * self.patch_size,
            _ => self.stem_cells_per_side().pow(2) * self.stem_channels,
        }
    }

    /// Positions a frame contributes to the encoder: its patches, plus the
    /// state token of a model that reads the robot state and the keypoint
    /// token of one with keypoints.
    pub fn image_tokens(&self) -> usize {
        self.patch_tokens() + usize::from(self.state_dim > 0) + usize::from(self.keypoints > 0)
    }

    pub fn head_dim(&self) -> usize {
        self.width / self.heads
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::InvalidConfig(m));
        let positive = [
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("width", self.width),
            ("heads", self.heads),
            ("mlp_dim", self.mlp_dim),
            ("vit_layers", self.vit_layers),
            ("encoder_layers", self.encoder_layers),
            ("decoder_layers", self.decoder_layers),
            ("vocab_size", self.vocab_size),
            ("max_prompt_len", self.max_prompt_len),
            ("max_decode_len", self.max_decode_len),
        ];
        for (name, v) in positive {
            if v == 0 {
                return bad(format!("architecture.{name} must be > 0"));
            }
        }
        if !self.image_size.is_multiple_of(self.patch_size) {
            return bad(format!(
                "architecture.image_size {} is not a multiple of patch_size {}",
                self.image_size, self.patch_size
            ));
        }
        if !self.width.is_multiple_of(self.heads) {
            return bad(format!(
                "architecture.width {} is not a multiple of heads {}",
                self.width, self.heads
            ));
        }
        if self.image_size > 1024 {
            return bad("architecture.image_size must be <= 1024".into());
        }
        if self.state_dim > 64 {
            return bad("architecture.state_dim must be <= 64".into());
        }
        if self.keypoints > 256 {
            return bad("architecture.keypoints must be <= 256".into());
        }
        match (self.stem_cell, self.stem_channels) {
            (0, 0) => {}
            (0, _) => return bad("architecture.stem_channels needs stem_cell > 0".into()),
            (_, 0) => return bad("architecture.stem_cell needs stem_channels > 0".into()),
            (cell, _) if !self.patch_size.is_multiple_of(cell) => {
                return bad(format!(
                    "architecture.stem_cell {cell} does not divide patch_size {}",
                    self.patch_size
                ))
            }
            (_, channels) if channels > 1024 => {
                return bad("architecture.stem_channels must be <= 1024".into())
            }
            _ => {}
        }
        if !(self.layer_norm_eps > 0.0 && self.layer_norm_eps < 1.0) {
            return bad("architecture.layer_norm_eps must be in (0, 1)".into());
        }
        Ok(())
    }
}

/// Per-channel normalization applied after scaling pixels to [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageNormalization {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for ImageNormalization {
    fn default() -> Self {
        Self {
            mean: [0.5, 0.5, 0.5],
            std: [0.5, 0.5, 0.5],
        }
    }
}

/// Everything in `config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointConfig {
    pub name: String,
    /// False for a randomly initialized checkpoint: its outputs mean nothing.
    pub trained: bool,
    /// What the weights were trained on, or how they were initialized.
    pub training: String,
    pub architecture: ArchConfig,
    pub image: ImageNormalization,
    pub action_space: ActionSpace,
    pub labeler: LabelerConfig,
    pub prompts: PromptTemplates,
    /// Longest motion phrase, in tokens, a motion query may generate.
    pub max_motion_tokens: usize,
    /// Names of the robot state values the model reads, in order
    /// (`architecture.state_dim` of them); empty for a pixels-only model.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub state_names: Vec<String>,
    /// How a trained checkpoint was made (`rth-models train`); absent for untrained ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_run: Option<TrainingRun>,
}

/// The record of the training run that produced a checkpoint's weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingRun {
    /// The exact command line.
    pub command: String,
    /// `rt-h` (motion and action queries) or `flat` (RT-2-style action query only).
    pub objective: String,
    pub datasets: Vec<TrainingData>,
    pub seed: u64,
    pub steps: u64,
    pub batch_frames: usize,
    pub peak_lr: f64,
    /// Optimizer step whose weights these are (the best validation action MSE).
    pub best_step: u64,
    /// Normalized action MSE on the validation episodes at `best_step`.
    pub best_val_action_mse: f64,
    pub train_episodes: usize,
    pub val_episodes: usize,
    pub wall_seconds: f64,
    /// Each frame learned the action this many steps later (`--action-delay`):
    /// 1 suits a robot that sends its next frame while the current action executes.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub action_delay: usize,
    /// Which step's motion the motion query learned (`--motion-target`).
    #[serde(default, skip_serializing_if = "MotionTarget::is_next")]
    pub motion_target: MotionTarget,
    /// Share of action-query examples conditioned on the previous step's
    /// labeled motion (`--motion-jitter`), the answer of a lagging query.
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub motion_jitter: f64,
    /// Weight of the auxiliary loss that regressed the recorded object
    /// positions from the keypoints (`--object-loss`; training only).
    #[serde(default, skip_serializing_if = "is_zero_f64")]
    pub object_loss: f64,
    /// The trained checkpoint this run started from (`rth-models train --init`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initialized_from: Option<Box<ParentCheckpoint>>,
    /// The correction recordings it also learned from (`--corrections`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrections: Option<CorrectionsUsed>,
}

/// How a run learned from correction recordings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorrectionsUsed {
    /// `motion` (RT-H-Intervene), `motion_and_action` (RT-H-InterveneAction)
    /// or `action` (flat-IWR).
    pub queries: String,
    /// `next_step` or `steered`: which correction labels a frame for the motion query.
    pub labels: String,
    /// How many times as often a corrected step was drawn as a demonstration step.
    pub weight: f64,
    /// The share of each batch's training queries that came from the corrections.
    pub share: f64,
    pub recordings: Vec<CorrectionData>,
}

/// What a run took from one correction recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CorrectionData {
    pub path: String,
    /// Steered steps of the kind the run learns from, in episodes reported successful.
    pub steps: usize,
    pub episodes: usize,
    /// Steps left out: their episode failed or never reported an outcome.
    pub unsuccessful_steps: usize,
    /// Steps of the other kind (teleoperated for RT-H, language for flat).
    pub other_kind_steps: usize,
}

/// A checkpoint a training run started from, with the record of how it was trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParentCheckpoint {
    pub path: String,
    pub name: String,
    pub training_run: Option<TrainingRun>,
}

/// One dataset a checkpoint was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingData {
    pub path: String,
    pub episodes: usize,
    pub frames: usize,
    /// Seeds of the episodes used, as first..=last.
    pub seeds: String,
}

impl CheckpointConfig {
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::InvalidConfig(m));
        if self.name.trim().is_empty() {
            return bad("name is empty".into());
        }
        self.architecture.validate()?;
        if self.state_names.len() != self.architecture.state_dim {
            return bad(format!(
                "state_names has {} names but architecture.state_dim is {}",
                self.state_names.len(),
                self.architecture.state_dim
            ));
        }
        self.action_space.validate()?;
        MotionLabeler::new(&self.action_space, &self.labeler)?;
        self.prompts.validate()?;
        for (i, (m, s)) in self.image.mean.iter().zip(&self.image.std).enumerate() {
            if !(m.is_finite() && s.is_finite() && *s > 0.0) {
                return bad(format!(
                    "image: channel {i} needs a finite mean and a std > 0"
                ));
            }
        }
        // The decoder's first position holds the start token.
        let room = self.architecture.max_decode_len - 1;
        if self.action_space.len() > room {
            return bad(format!(
                "action_space has {} dimensions but the decoder has room for {room} output tokens",
                self.action_space.len()
            ));
        }
        if self.max_motion_tokens == 0 || self.max_motion_tokens > room {
            return bad(format!(
                "max_motion_tokens is {}, must be in 1..={room}",
                self.max_motion_tokens
            ));
        }
        Ok(())
    }

    pub fn from_json(text: &str) -> Result<Self> {
        let cfg: Self = serde_json::from_str(text)
            .map_err(|e| ModelError::InvalidConfig(format!("config.json: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serializes")
    }
}

/// What serving and the querying modes need of any checkpoint, whatever its
/// model family: the tabletop `config.json` or PaliGemma's `rth.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PolicyConfig {
    pub name: String,
    /// False for random weights: their outputs mean nothing.
    pub trained: bool,
    pub training: String,
    /// Square input size in pixels after resizing.
    pub image_size: usize,
    pub image: ImageNormalization,
    pub resample: Resample,
    pub action_space: ActionSpace,
    pub labeler: LabelerConfig,
    pub prompts: PromptTemplates,
    pub max_motion_tokens: usize,
    /// Longest prompt in tokens, framing tokens included.
    pub max_prompt_len: usize,
    /// Names of the robot state values the model reads (empty: pixels only).
    pub state_names: Vec<String>,
    pub vocab_size: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub training_run: Option<TrainingRun>,
    /// OpenVLA's bin centres and percentiles, in place of uniform bins over
    /// each dimension's range (PaliGemma checkpoints that say so).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub openvla_normalization: Option<crate::paligemma::config::OpenVlaNormalization>,
}

impl From<&CheckpointConfig> for PolicyConfig {
    fn from(c: &CheckpointConfig) -> Self {
        Self {
            name: c.name.clone(),
            trained: c.trained,
            training: c.training.clone(),
            image_size: c.architecture.image_size,
            image: c.image.clone(),
            resample: Resample::Bilinear,
            action_space: c.action_space.clone(),
            labeler: c.labeler.clone(),
            prompts: c.prompts.clone(),
            max_motion_tokens: c.max_motion_tokens,
            max_prompt_len: c.architecture.max_prompt_len,
            state_names: c.state_names.clone(),
            vocab_size: c.architecture.vocab_size,
            training_run: c.training_run.clone(),
            openvla_normalization: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> CheckpointConfig {
        let space = ActionSpace::tabletop();
        CheckpointConfig {
            state_names: vec![],
            name: "t".into(),
            trained: false,
            training: "none".into(),
            architecture: ArchConfig::tiny(300),
            image: Default::default(),
            labeler: LabelerConfig::for_space(&space),
            action_space: space,
            prompts: Default::default(),
            max_motion_tokens: 10,
            training_run: None,
        }
    }

    #[test]
    fn presets_are_found_by_name() {
        assert_eq!(ArchConfig::by_name("tiny", 300).unwrap().patch_tokens(), 64);
        let p8 = ArchConfig::by_name("tiny-p8", 300).unwrap();
        assert_eq!((p8.patch_size, p8.patch_tokens()), (8, 144));
        assert_eq!(p8.width, ArchConfig::tiny(300).width);
        let stem = ArchConfig::by_name("tiny-stem", 300).unwrap();
        assert_eq!((stem.patch_tokens(), stem.stem_cells_per_side()), (64, 3));
        assert_eq!(stem.patch_embed_inputs(), 9 * 64);
        let stem2 = ArchConfig::by_name("tiny-stem2", 300).unwrap();
        assert_eq!(stem2.patch_embed_inputs(), 36 * 32);
        assert_eq!(ArchConfig::tiny(300).patch_embed_inputs(), 3 * 12 * 12);
        assert!(ArchConfig::by_name("huge", 300).is_none());
    }

    #[test]
    fn json_roundtrip() {
        let c = cfg();
        assert_eq!(CheckpointConfig::from_json(&c.to_json()).unwrap(), c);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let mut c = cfg();
        c.architecture.heads = 3;
        assert!(c.validate().unwrap_err().to_string().contains("heads"));
        let mut c = cfg();
        c.max_motion_tokens = 40;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("max_motion_tokens"));
        let mut c = cfg();
        c.image.std[1] = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("channel 1"));
        for (cell, channels, field) in [
            (5, 64, "stem_cell 5"),
            (0, 8, "stem_channels"),
            (4, 0, "stem_cell"),
        ] {
            let mut c = cfg();
            (c.architecture.stem_cell, c.architecture.stem_channels) = (cell, channels);
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(field), "{err}");
        }
        let err = CheckpointConfig::from_json("{\"name\": 3}")
            .unwrap_err()
            .to_string();
        assert!(err.contains("config.json"), "{err}");
    }
}
