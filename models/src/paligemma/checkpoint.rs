//! A PaliGemma checkpoint directory as a [`Policy`]: Hugging Face's
//! `config.json`, weights and `tokenizer.json`, and rth's `rth.json`.

use std::path::Path;

use candle_core::{DType, Device};

use super::config::{ActionTokens, PaliGemmaConfig, RthJson, HF_CONFIG_FILE, RTH_FILE};
use super::PaliGemma;
use crate::backend::Backend;
use crate::checkpoint::TOKENIZER_FILE;
use crate::config::PolicyConfig;
use crate::error::{ModelError, Result};
use crate::policy::Policy;
use crate::vocab::{HfActionTokens, PolicyTokenizer};

/// Frames the vision tower takes at once.
const ENCODE_FRAMES: usize = 16;

fn read_text(dir: &Path, file: &'static str) -> Result<String> {
    let path = dir.join(file);
    match std::fs::read(&path) {
        Ok(bytes) => String::from_utf8(bytes)
            .map_err(|_| ModelError::InvalidConfig(format!("{file} is not UTF-8"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(ModelError::MissingFile {
            path: dir.to_path_buf(),
            file,
        }),
        Err(source) => Err(ModelError::Io { path, source }),
    }
}

/// Reads `config.json` and `rth.json` and checks them against each other.
pub fn read_configs(dir: &Path) -> Result<(PaliGemmaConfig, RthJson)> {
    let config = PaliGemmaConfig::from_json(&read_text(dir, HF_CONFIG_FILE)?)?;
    let rth = RthJson::from_json(&read_text(dir, RTH_FILE)?)?;
    if rth.image.size != config.vision.image_size {
        return Err(ModelError::InvalidConfig(format!(
            "{RTH_FILE}: image.size is {}, but {HF_CONFIG_FILE}'s vision_config.image_size is {}",
            rth.image.size, config.vision.image_size
        )));
    }
    Ok((config, rth))
}

pub fn read_tokenizer(
    dir: &Path,
    config: &PaliGemmaConfig,
    rth: &RthJson,
) -> Result<PolicyTokenizer> {
    let bytes = read_text(dir, TOKENIZER_FILE)?;
    let bins = match &rth.action_tokens {
        ActionTokens::Tokens(names) => HfActionTokens::Named(names),
        ActionTokens::Convention(_) => HfActionTokens::OpenVla {
            bins: rth.action_space.bins,
        },
    };
    let tokenizer = PolicyTokenizer::from_hf(bytes.as_bytes(), bins)?;
    if tokenizer.vocab_size() > config.text.vocab_size {
        return Err(ModelError::Tokenizer(format!(
            "tokenizer.json has {} tokens, more than {HF_CONFIG_FILE}'s text_config.vocab_size {}",
            tokenizer.vocab_size(),
            config.text.vocab_size
        )));
    }
    Ok(tokenizer)
}

/// Loads a PaliGemma checkpoint directory with its weights in `dtype`.
pub fn load_policy(dir: &Path, dtype: DType, device: &Device) -> Result<Policy> {
    let (config, rth) = read_configs(dir)?;
    let tokenizer = read_tokenizer(dir, &config, &rth)?;
    let vocab_size = config.text.vocab_size;
    let mut model = PaliGemma::load(dir, config, dtype, device)?;
    // The start token's position, then the longest output either query makes.
    let longest = rth.action_space.len().max(rth.max_motion_tokens + 1);
    model.set_limits(1 + longest, ENCODE_FRAMES)?;
    let parameters = model.parameter_count();
    let policy_config = PolicyConfig {
        name: rth.name.clone(),
        trained: rth.trained,
        training: rth.training.clone(),
        image_size: rth.image.size,
        image: rth.image.normalization(),
        resample: rth.image.resample,
        labeler: rth.labeler(),
        action_space: rth.action_space.clone(),
        prompts: rth.prompts.clone(),
        max_motion_tokens: rth.max_motion_tokens,
        // <bos> and "\n" around the prompt's own tokens.
        max_prompt_len: rth.max_prompt_tokens + 2,
        state_names: vec![],
        vocab_size,
        training_run: None,
        openvla_normalization: rth.normalization.clone(),
    };
    Policy::with_backend(
        policy_config,
        tokenizer,
        Backend::PaliGemma(model),
        parameters,
    )
}
