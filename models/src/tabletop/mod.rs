//! The tabletop family: rth's own ViT + encoder-decoder in the shape of PaLI-X
//! (`config.json` with an `architecture`, `model.safetensors`, a word-level
//! `tokenizer.json`), trained by `rth-models train`.

pub mod model;
pub mod spatial_softmax;
