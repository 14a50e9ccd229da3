//! What a PaliGemma checkpoint directory says about itself: Hugging Face's
//! `config.json` (the architecture) and rth's `rth.json` (what those files
//! cannot say: prompts, action space, action tokens, image preprocessing).
//!
//! Google's original 3B `config.json` leaves out `head_dim`, `rope_theta`,
//! `rms_norm_eps` and the activation; they get Gemma's defaults, as
//! `transformers` gives them.

use serde::{Deserialize, Serialize};

use crate::action::ActionSpace;
use crate::config::ImageNormalization;
use crate::error::{ModelError, Result};
use crate::image_input::Resample;
use crate::motion::{LabelerConfig, MotionLabeler};
use crate::prompts::PromptTemplates;

pub const HF_CONFIG_FILE: &str = "config.json";
pub const RTH_FILE: &str = "rth.json";

fn bad(file: &str, msg: impl std::fmt::Display) -> ModelError {
    ModelError::InvalidConfig(format!("{file}: {msg}"))
}

/// The Gemma decoder's sizes, after defaults.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TextConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub vocab_size: usize,
    pub rope_theta: f64,
    pub rms_norm_eps: f64,
}

/// The SigLIP vision tower's sizes, after defaults.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_channels: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub layer_norm_eps: f64,
}

impl VisionConfig {
    pub fn image_tokens(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }

    pub(crate) fn to_candle(&self) -> candle_transformers::models::siglip::VisionConfig {
        candle_transformers::models::siglip::VisionConfig {
            hidden_size: self.hidden_size,
            intermediate_size: self.intermediate_size,
            num_hidden_layers: self.num_hidden_layers,
            num_attention_heads: self.num_attention_heads,
            num_channels: self.num_channels,
            image_size: self.image_size,
            patch_size: self.patch_size,
            hidden_act: candle_nn::Activation::GeluPytorchTanh,
            layer_norm_eps: self.layer_norm_eps,
        }
    }
}

/// A PaliGemma `config.json`, after defaults.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PaliGemmaConfig {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub projection_dim: usize,
    pub image_token_id: u32,
    pub tie_word_embeddings: bool,
}

#[derive(Deserialize)]
struct RawConfig {
    model_type: Option<String>,
    text_config: Option<RawText>,
    vision_config: Option<RawVision>,
    image_token_index: Option<u32>,
    image_token_id: Option<u32>,
    projection_dim: Option<usize>,
    tie_word_embeddings: Option<bool>,
}

#[derive(Deserialize)]
struct RawText {
    model_type: Option<String>,
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_hidden_layers: Option<usize>,
    num_attention_heads: Option<usize>,
    num_key_value_heads: Option<usize>,
    head_dim: Option<usize>,
    vocab_size: Option<usize>,
    rope_theta: Option<f64>,
    rope_parameters: Option<RawRope>,
    rms_norm_eps: Option<f64>,
    hidden_act: Option<String>,
    hidden_activation: Option<String>,
}

#[derive(Deserialize)]
struct RawRope {
    rope_theta: Option<f64>,
    rope_type: Option<String>,
}

#[derive(Deserialize)]
struct RawVision {
    model_type: Option<String>,
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_hidden_layers: Option<usize>,
    num_attention_heads: Option<usize>,
    num_channels: Option<usize>,
    image_size: Option<usize>,
    patch_size: Option<usize>,
    layer_norm_eps: Option<f64>,
    hidden_act: Option<String>,
    vision_use_head: Option<bool>,
}

/// Gemma's activations are GELU with the tanh approximation; `transformers`
/// reads a plain `"gelu"` in a Gemma config as that too.
fn check_gelu_tanh(field: &str, act: Option<&str>) -> Result<()> {
    match act {
        None | Some("gelu" | "gelu_pytorch_tanh" | "gelu_new" | "gelu_fast") => Ok(()),
        Some(other) => Err(bad(
            HF_CONFIG_FILE,
            format!("{field} is {other:?}; this backend runs GELU with the tanh approximation"),
        )),
    }
}

fn positive(field: &str, v: Option<usize>, default: Option<usize>) -> Result<usize> {
    match v.or(default) {
        Some(0) => Err(bad(HF_CONFIG_FILE, format!("{field} must be > 0"))),
        Some(n) => Ok(n),
        None => Err(bad(HF_CONFIG_FILE, format!("{field} is missing"))),
    }
}

impl PaliGemmaConfig {
    /// Whether a `config.json` describes a PaliGemma checkpoint (`"model_type": "paligemma"`).
    pub fn is_paligemma(text: &str) -> bool {
        serde_json::from_str::<serde_json::Value>(text)
            .ok()
            .and_then(|v| v.get("model_type")?.as_str().map(|s| s == "paligemma"))
            .unwrap_or(false)
    }

    pub fn from_json(text: &str) -> Result<Self> {
        let raw: RawConfig =
            serde_json::from_str(text).map_err(|e| bad(HF_CONFIG_FILE, e.to_string()))?;
        match raw.model_type.as_deref() {
            Some("paligemma") => {}
            Some(other) => {
                return Err(bad(
                    HF_CONFIG_FILE,
                    format!("model_type {other:?} is not one rth serves (paligemma)"),
                ))
            }
            None => return Err(bad(HF_CONFIG_FILE, "model_type is missing")),
        }
        let t = raw
            .text_config
            .ok_or_else(|| bad(HF_CONFIG_FILE, "text_config is missing"))?;
        match t.model_type.as_deref() {
            None | Some("gemma") => {}
            Some("gemma2") => {
                return Err(bad(
                    HF_CONFIG_FILE,
                    "text_config.model_type is \"gemma2\" (PaliGemma 2); this backend serves PaliGemma's Gemma decoder",
                ))
            }
            Some(other) => {
                return Err(bad(
                    HF_CONFIG_FILE,
                    format!("text_config.model_type {other:?} is not gemma"),
                ))
            }
        }
        check_gelu_tanh(
            "text_config.hidden_activation",
            t.hidden_activation.as_deref().or(t.hidden_act.as_deref()),
        )?;
        if let Some(kind) = t
            .rope_parameters
            .as_ref()
            .and_then(|r| r.rope_type.as_deref())
        {
            if kind != "default" {
                return Err(bad(
                    HF_CONFIG_FILE,
                    format!("text_config.rope_parameters.rope_type {kind:?} is not supported (default only)"),
                ));
            }
        }
        let heads = positive(
            "text_config.num_attention_heads",
            t.num_attention_heads,
            None,
        )?;
        let text = TextConfig {
            hidden_size: positive("text_config.hidden_size", t.hidden_size, None)?,
            intermediate_size: positive(
                "text_config.intermediate_size",
                t.intermediate_size,
                None,
            )?,
            num_hidden_layers: positive(
                "text_config.num_hidden_layers",
                t.num_hidden_layers,
                None,
            )?,
            num_attention_heads: heads,
            num_key_value_heads: positive(
                "text_config.num_key_value_heads",
                t.num_key_value_heads,
                Some(heads),
            )?,
            head_dim: positive("text_config.head_dim", t.head_dim, Some(256))?,
            vocab_size: positive("text_config.vocab_size", t.vocab_size, None)?,
            rope_theta: t
                .rope_theta
                .or(t.rope_parameters.as_ref().and_then(|r| r.rope_theta))
                .unwrap_or(10_000.0),
            rms_norm_eps: t.rms_norm_eps.unwrap_or(1e-6),
        };
        if !text
            .num_attention_heads
            .is_multiple_of(text.num_key_value_heads)
        {
            return Err(bad(
                HF_CONFIG_FILE,
                format!(
                    "text_config.num_attention_heads ({}) must be a multiple of num_key_value_heads ({})",
                    text.num_attention_heads, text.num_key_value_heads
                ),
            ));
        }
        if !text.head_dim.is_multiple_of(2) {
            return Err(bad(
                HF_CONFIG_FILE,
                "text_config.head_dim must be even (RoPE)",
            ));
        }
        if !(text.rms_norm_eps > 0.0 && text.rope_theta > 0.0) {
            return Err(bad(
                HF_CONFIG_FILE,
                "text_config.rms_norm_eps and rope_theta must be > 0",
            ));
        }
        let v = raw
            .vision_config
            .ok_or_else(|| bad(HF_CONFIG_FILE, "vision_config is missing"))?;
        if let Some(kind) = v.model_type.as_deref() {
            if kind != "siglip_vision_model" {
                return Err(bad(
                    HF_CONFIG_FILE,
                    format!("vision_config.model_type {kind:?} is not siglip_vision_model"),
                ));
            }
        }
        check_gelu_tanh("vision_config.hidden_act", v.hidden_act.as_deref())?;
        if v.vision_use_head == Some(true) {
            return Err(bad(
                HF_CONFIG_FILE,
                "vision_config.vision_use_head is true; PaliGemma's vision tower has no pooling head",
            ));
        }
        let vision = VisionConfig {
            hidden_size: positive("vision_config.hidden_size", v.hidden_size, Some(768))?,
            intermediate_size: positive(
                "vision_config.intermediate_size",
                v.intermediate_size,
                Some(3072),
            )?,
            num_hidden_layers: positive(
                "vision_config.num_hidden_layers",
                v.num_hidden_layers,
                Some(12),
            )?,
            num_attention_heads: positive(
                "vision_config.num_attention_heads",
                v.num_attention_heads,
                Some(12),
            )?,
            num_channels: positive("vision_config.num_channels", v.num_channels, Some(3))?,
            image_size: positive("vision_config.image_size", v.image_size, Some(224))?,
            patch_size: positive("vision_config.patch_size", v.patch_size, Some(16))?,
            layer_norm_eps: v.layer_norm_eps.unwrap_or(1e-6),
        };
        if vision.num_channels != 3 {
            return Err(bad(
                HF_CONFIG_FILE,
                "vision_config.num_channels must be 3 (RGB)",
            ));
        }
        if !vision.image_size.is_multiple_of(vision.patch_size) {
            return Err(bad(
                HF_CONFIG_FILE,
                "vision_config.image_size must be a multiple of patch_size",
            ));
        }
        if !vision
            .hidden_size
            .is_multiple_of(vision.num_attention_heads)
        {
            return Err(bad(
                HF_CONFIG_FILE,
                "vision_config.hidden_size must be a multiple of num_attention_heads",
            ));
        }
        let projection_dim = raw.projection_dim.unwrap_or(text.hidden_size);
        if projection_dim != text.hidden_size {
            return Err(bad(
                HF_CONFIG_FILE,
                format!(
                    "projection_dim ({projection_dim}) must equal text_config.hidden_size ({})",
                    text.hidden_size
                ),
            ));
        }
        let image_token_id = raw
            .image_token_index
            .or(raw.image_token_id)
            .ok_or_else(|| bad(HF_CONFIG_FILE, "image_token_index is missing"))?;
        Ok(Self {
            text,
            vision,
            projection_dim,
            image_token_id,
            tie_word_embeddings: raw.tie_word_embeddings.unwrap_or(true),
        })
    }
}

/// How action bins map to tokens of the text vocabulary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ActionTokens {
    /// `"openvla"`: bin b is token id `V − 1 − b`, V the tokenizer's vocabulary size.
    Convention(String),
    /// One token string per bin, bin 0 first (e.g. PaliGemma's `<loc0000>`…).
    Tokens(Vec<String>),
}

/// Image preprocessing: resize to `size` with `resample`, scale to [0, 1],
/// then `(x − mean) / std` per channel (SigLIP: 0.5 / 0.5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImagePreprocessing {
    pub size: usize,
    pub resample: Resample,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl ImagePreprocessing {
    pub fn normalization(&self) -> ImageNormalization {
        ImageNormalization {
            mean: self.mean,
            std: self.std,
        }
    }
}

/// OpenVLA's action decoding: bin b (token `V − 1 − b`) is the centre of
/// interval `min(b, 254)` of 256 edges spread over [−1, 1], then un-normalized
/// per dimension by the dataset's 1st and 99th percentiles,
/// `0.5 (c + 1)(q99 − q01) + q01`, where `mask` is true (all by default; OpenVLA
/// leaves the gripper unnormalized).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenVlaNormalization {
    pub q01: Vec<f32>,
    pub q99: Vec<f32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask: Option<Vec<bool>>,
}

impl OpenVlaNormalization {
    pub fn validate(&self, dims: usize) -> Result<()> {
        if self.q01.len() != dims || self.q99.len() != dims {
            return Err(bad(
                RTH_FILE,
                format!(
                    "normalization.q01 and q99 need {dims} values (one per action dimension), have {} and {}",
                    self.q01.len(),
                    self.q99.len()
                ),
            ));
        }
        if let Some(i) = (0..dims).find(|&i| {
            !(self.q01[i].is_finite() && self.q99[i].is_finite() && self.q01[i] <= self.q99[i])
        }) {
            return Err(bad(
                RTH_FILE,
                format!("normalization: dimension {i} needs finite q01 <= q99"),
            ));
        }
        if self.mask.as_ref().is_some_and(|m| m.len() != dims) {
            return Err(bad(
                RTH_FILE,
                format!("normalization.mask needs {dims} values"),
            ));
        }
        Ok(())
    }

    /// The action of one bin per dimension.
    pub fn decode(&self, bins: &[u32]) -> Vec<f32> {
        bins.iter()
            .enumerate()
            .map(|(i, &b)| {
                let centre = -1.0 + (2 * b.min(254) + 1) as f32 / 255.0;
                if self.mask.as_ref().is_none_or(|m| m[i]) {
                    0.5 * (centre + 1.0) * (self.q99[i] - self.q01[i]) + self.q01[i]
                } else {
                    centre
                }
            })
            .collect()
    }
}

/// `rth.json`: what serving a fine-tuned PaliGemma as an RT-H policy needs
/// beyond Hugging Face's files.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RthJson {
    pub name: String,
    /// False for random weights: their outputs mean nothing.
    pub trained: bool,
    pub training: String,
    /// Motion and action query templates (`{task}`, `{motion}`); the flat one for flat mode.
    pub prompts: PromptTemplates,
    pub action_space: ActionSpace,
    pub action_tokens: ActionTokens,
    pub image: ImagePreprocessing,
    /// The labeler's thresholds; by default half of each dimension's range, threshold 0.2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labeler: Option<LabelerConfig>,
    /// Longest motion phrase, in tokens, a motion query may generate.
    pub max_motion_tokens: usize,
    /// Longest prompt, in tokens, after `<bos>` and before "\n" (default 256).
    #[serde(default = "default_max_prompt_tokens")]
    pub max_prompt_tokens: usize,
    /// OpenVLA's `q01`/`q99` (its `norm_stats` or `dataset_statistics.json`),
    /// with `"action_tokens": "openvla"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normalization: Option<OpenVlaNormalization>,
    /// Robot state the model reads. PaliGemma reads none of its own, so only
    /// an empty list is accepted.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub state_names: Vec<String>,
}

fn default_max_prompt_tokens() -> usize {
    256
}

impl RthJson {
    pub fn from_json(text: &str) -> Result<Self> {
        let cfg: Self = serde_json::from_str(text).map_err(|e| bad(RTH_FILE, e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn labeler(&self) -> LabelerConfig {
        self.labeler
            .clone()
            .unwrap_or_else(|| LabelerConfig::for_space(&self.action_space))
    }

    pub fn validate(&self) -> Result<()> {
        if self.name.trim().is_empty() {
            return Err(bad(RTH_FILE, "name is empty"));
        }
        self.action_space.validate().map_err(|e| bad(RTH_FILE, e))?;
        MotionLabeler::new(&self.action_space, &self.labeler()).map_err(|e| bad(RTH_FILE, e))?;
        self.prompts.validate().map_err(|e| bad(RTH_FILE, e))?;
        match &self.action_tokens {
            ActionTokens::Convention(c) if c == "openvla" => {}
            ActionTokens::Convention(c) => {
                return Err(bad(
                    RTH_FILE,
                    format!("action_tokens {c:?} is not \"openvla\" or a list of token strings"),
                ))
            }
            ActionTokens::Tokens(list) if list.len() != self.action_space.bins as usize => {
                return Err(bad(
                    RTH_FILE,
                    format!(
                        "action_tokens lists {} tokens; action_space.bins is {}",
                        list.len(),
                        self.action_space.bins
                    ),
                ))
            }
            ActionTokens::Tokens(_) => {}
        }
        if let Some(norm) = &self.normalization {
            if self.action_tokens != ActionTokens::Convention("openvla".into()) {
                return Err(bad(
                    RTH_FILE,
                    "normalization (OpenVLA's q01/q99) needs \"action_tokens\": \"openvla\"",
                ));
            }
            if self.action_space.bins != 256 {
                return Err(bad(RTH_FILE, "normalization needs action_space.bins = 256"));
            }
            norm.validate(self.action_space.len())?;
        }
        let img = &self.image;
        if img.size == 0 || img.size > 4096 {
            return Err(bad(RTH_FILE, "image.size must be in 1..=4096"));
        }
        for c in 0..3 {
            if !(img.mean[c].is_finite() && img.std[c].is_finite() && img.std[c] > 0.0) {
                return Err(bad(
                    RTH_FILE,
                    format!("image: channel {c} needs a finite mean and a std > 0"),
                ));
            }
        }
        if !(1..=64).contains(&self.max_motion_tokens) {
            return Err(bad(RTH_FILE, "max_motion_tokens must be in 1..=64"));
        }
        if !(1..=4096).contains(&self.max_prompt_tokens) {
            return Err(bad(RTH_FILE, "max_prompt_tokens must be in 1..=4096"));
        }
        if !self.state_names.is_empty() {
            return Err(bad(
                RTH_FILE,
                "state_names must be empty: this backend feeds PaliGemma no robot state",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOGLE_3B: &str = r#"{"architectures":["PaliGemmaForConditionalGeneration"],"bos_token_id":2,
      "eos_token_id":1,"hidden_size":2048,"ignore_index":-100,"image_token_index":257152,
      "model_type":"paligemma","pad_token_id":0,"projection_dim":2048,
      "text_config":{"hidden_size":2048,"intermediate_size":16384,"model_type":"gemma",
        "num_attention_heads":8,"num_hidden_layers":18,"num_image_tokens":256,
        "num_key_value_heads":1,"torch_dtype":"float32","vocab_size":257216},
      "torch_dtype":"float32","transformers_version":"4.41.0.dev0",
      "vision_config":{"hidden_size":1152,"intermediate_size":4304,"model_type":"siglip_vision_model",
        "num_attention_heads":16,"num_hidden_layers":27,"num_image_tokens":256,"patch_size":14,
        "projection_dim":2048,"projector_hidden_act":"gelu_fast","vision_use_head":false}}"#;

    #[test]
    fn googles_3b_config_gets_gemmas_defaults() {
        let c = PaliGemmaConfig::from_json(GOOGLE_3B).unwrap();
        assert_eq!(c.text.head_dim, 256);
        assert_eq!(c.text.rope_theta, 10_000.0);
        assert_eq!(c.text.rms_norm_eps, 1e-6);
        assert_eq!(c.vision.image_size, 224);
        assert_eq!(c.vision.image_tokens(), 256);
        assert_eq!(c.image_token_id, 257152);
        assert!(c.tie_word_embeddings);
    }

    #[test]
    fn openvla_bins_decode_to_its_bin_centres_and_percentiles() {
        let norm = OpenVlaNormalization {
            q01: vec![-0.5, 0.0],
            q99: vec![0.5, 2.0],
            mask: Some(vec![true, false]),
        };
        norm.validate(2).unwrap();
        let first = norm.decode(&[0, 0]);
        assert!(
            (first[0] - (0.5 * (1.0 / 255.0) - 0.5)).abs() < 1e-6,
            "{first:?}"
        );
        assert!(
            (first[1] - (-1.0 + 1.0 / 255.0)).abs() < 1e-6,
            "unnormalized"
        );
        // Bins 254 and 255 share OpenVLA's last centre.
        assert_eq!(norm.decode(&[254, 254]), norm.decode(&[255, 255]));
        assert!(norm.validate(3).unwrap_err().to_string().contains("q01"));
        let inverted = OpenVlaNormalization {
            q01: vec![1.0],
            q99: vec![0.0],
            mask: None,
        };
        assert!(inverted
            .validate(1)
            .unwrap_err()
            .to_string()
            .contains("dimension 0"));
    }

    #[test]
    fn unsupported_configs_name_the_field() {
        let swap = |from: &str, to: &str| {
            PaliGemmaConfig::from_json(&GOOGLE_3B.replace(from, to))
                .unwrap_err()
                .to_string()
        };
        assert!(swap("\"model_type\":\"paligemma\"", "\"model_type\":\"llava\"").contains("llava"));
        assert!(swap("\"model_type\":\"gemma\"", "\"model_type\":\"gemma2\"").contains("gemma2"));
        assert!(
            swap("\"num_key_value_heads\":1", "\"num_key_value_heads\":3")
                .contains("num_key_value_heads")
        );
        assert!(
            swap("\"vision_use_head\":false", "\"vision_use_head\":true")
                .contains("vision_use_head")
        );
        assert!(swap("\"vocab_size\":257216", "\"vocab_size\":0").contains("vocab_size"));
        assert!(PaliGemmaConfig::from_json("{")
            .unwrap_err()
            .to_string()
            .contains("config.json"));
        assert!(PaliGemmaConfig::is_paligemma(GOOGLE_3B));
        assert!(!PaliGemmaConfig::is_paligemma(
            "{\"name\": \"rth-tabletop\"}"
        ));
    }
}
