//! PaliGemma's weights as `transformers` writes them: one `model.safetensors`
//! or shards listed in `model.safetensors.index.json`, memory-mapped, in any of
//! the key layouts its versions have used.
//!
//! | part | legacy (≤ 4.51, Google's files) | in memory ≥ 4.52 | saved by 5.x |
//! |---|---|---|---|
//! | vision tower | `vision_tower.vision_model.` | `model.vision_tower.vision_model.` | `vision_tower.` |
//! | projector | `multi_modal_projector.` | `model.multi_modal_projector.` | `multi_modal_projector.` |
//! | Gemma | `language_model.model.` | `model.language_model.` | `language_model.model.` |
//! | head | tied, or `language_model.lm_head.` | `lm_head.` | tied |
//!
//! (5.x also keeps `model.vision_tower.` without `vision_model.` in memory.)

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use serde::Deserialize;

use crate::error::{ModelError, Result};

pub const SINGLE_FILE: &str = "model.safetensors";
pub const INDEX_FILE: &str = "model.safetensors.index.json";

/// The safetensors files of a checkpoint directory.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let single = dir.join(SINGLE_FILE);
    if single.is_file() {
        return Ok(vec![single]);
    }
    let index = dir.join(INDEX_FILE);
    let text = match std::fs::read_to_string(&index) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ModelError::Checkpoint(format!(
                "{}: neither {SINGLE_FILE} nor {INDEX_FILE} is there",
                dir.display()
            )))
        }
        Err(source) => {
            return Err(ModelError::Io {
                path: index,
                source,
            })
        }
    };
    #[derive(Deserialize)]
    struct Index {
        weight_map: std::collections::BTreeMap<String, String>,
    }
    let parsed: Index = serde_json::from_str(&text)
        .map_err(|e| ModelError::Checkpoint(format!("{INDEX_FILE}: {e}")))?;
    let shards: BTreeSet<&String> = parsed.weight_map.values().collect();
    if shards.is_empty() {
        return Err(ModelError::Checkpoint(format!(
            "{INDEX_FILE}: weight_map lists no shard"
        )));
    }
    shards
        .into_iter()
        .map(|shard| {
            if shard.contains('/') || shard.contains('\\') || shard.starts_with('.') {
                return Err(ModelError::Checkpoint(format!(
                    "{INDEX_FILE}: shard name {shard:?} must be a file beside it"
                )));
            }
            let path = dir.join(shard);
            if !path.is_file() {
                return Err(ModelError::Checkpoint(format!(
                    "{INDEX_FILE} lists shard {shard}, which is missing from {}",
                    dir.display()
                )));
            }
            Ok(path)
        })
        .collect()
}

/// Where each part's tensors live in the files.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyLayout {
    pub vision: String,
    pub projector: String,
    pub language: String,
    /// The output head's weight; `None`: tied to the token embeddings.
    pub head: Option<String>,
}

impl KeyLayout {
    /// Finds the layout by probing for one known tensor of each part.
    pub fn detect(has: impl Fn(&str) -> bool, tied: bool) -> Result<Self> {
        let find = |part: &str, candidates: &[&str], probe: &str| -> Result<String> {
            candidates
                .iter()
                .find(|p| has(&format!("{p}{probe}")))
                .map(|p| p.to_string())
                .ok_or_else(|| {
                    ModelError::Checkpoint(format!(
                        "the weights have no {part}: none of {} is there",
                        candidates
                            .iter()
                            .map(|p| format!("{p}{probe}"))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })
        };
        let vision = find(
            "vision tower",
            &[
                "vision_tower.vision_model.",
                "model.vision_tower.vision_model.",
                "vision_tower.",
                "model.vision_tower.",
            ],
            "embeddings.patch_embedding.weight",
        )?;
        let projector = find(
            "multi-modal projector",
            &["multi_modal_projector.", "model.multi_modal_projector."],
            "linear.weight",
        )?;
        let language = find(
            "Gemma decoder",
            &[
                "language_model.model.",
                "model.language_model.",
                "language_model.",
            ],
            "embed_tokens.weight",
        )?;
        let head = ["lm_head.weight", "language_model.lm_head.weight"]
            .iter()
            .find(|h| has(h))
            .map(|h| h.to_string());
        if head.is_none() && !tied {
            return Err(ModelError::Checkpoint(
                "config.json says tie_word_embeddings is false, but the weights have no lm_head.weight"
                    .into(),
            ));
        }
        Ok(Self {
            vision,
            projector,
            language,
            head,
        })
    }
}

/// Memory-maps the files; tensors are read, and converted to `dtype`, as the
/// model asks for them.
pub fn map_weights(
    files: &[PathBuf],
    dtype: DType,
    device: &Device,
) -> Result<VarBuilder<'static>> {
    for f in files {
        // Each file alone first, so a broken one is named.
        // SAFETY: as below.
        unsafe { candle_core::safetensors::MmapedSafetensors::new(f) }.map_err(|e| {
            ModelError::Checkpoint(format!(
                "{} does not parse as safetensors: {e}",
                f.display()
            ))
        })?;
    }
    // SAFETY: the files are mapped read-only; like every memory-mapped loader,
    // this assumes no one truncates them while the model loads.
    unsafe { VarBuilder::from_mmaped_safetensors(files, dtype, device) }
        .map_err(|e| ModelError::Checkpoint(format!("the weight files do not load: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layout(names: &[&str], tied: bool) -> Result<KeyLayout> {
        KeyLayout::detect(|n| names.contains(&n), tied)
    }

    #[test]
    fn every_layout_transformers_wrote_is_found() {
        let legacy = layout(
            &[
                "vision_tower.vision_model.embeddings.patch_embedding.weight",
                "multi_modal_projector.linear.weight",
                "language_model.model.embed_tokens.weight",
            ],
            true,
        )
        .unwrap();
        assert_eq!(legacy.vision, "vision_tower.vision_model.");
        assert_eq!(legacy.language, "language_model.model.");
        assert_eq!(legacy.head, None);
        let new = layout(
            &[
                "model.vision_tower.vision_model.embeddings.patch_embedding.weight",
                "model.multi_modal_projector.linear.weight",
                "model.language_model.embed_tokens.weight",
                "lm_head.weight",
            ],
            false,
        )
        .unwrap();
        assert_eq!(new.projector, "model.multi_modal_projector.");
        assert_eq!(new.head.as_deref(), Some("lm_head.weight"));
    }

    #[test]
    fn a_missing_part_or_head_is_named() {
        let err = layout(&["multi_modal_projector.linear.weight"], true)
            .unwrap_err()
            .to_string();
        assert!(err.contains("vision tower"), "{err}");
        let err = layout(
            &[
                "vision_tower.embeddings.patch_embedding.weight",
                "multi_modal_projector.linear.weight",
                "language_model.model.embed_tokens.weight",
            ],
            false,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("lm_head.weight"), "{err}");
    }
}
