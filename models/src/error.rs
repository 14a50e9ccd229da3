//! The one error type of `rth-models`.

use std::path::PathBuf;

/// Everything that can go wrong in the policy library. Each variant names the
/// input (field, file, tensor) that caused it, so callers can pass the message on.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid action: {0}")]
    InvalidAction(String),
    #[error("invalid language motion {phrase:?}: {reason}")]
    InvalidMotion { phrase: String, reason: String },
    #[error("invalid frame: {0}")]
    InvalidFrame(String),
    #[error("invalid prompt: {0}")]
    InvalidPrompt(String),
    #[error("invalid config: {0}")]
    InvalidConfig(String),
    #[error("checkpoint {path}: missing file {file}")]
    MissingFile { path: PathBuf, file: &'static str },
    #[error("dataset {path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("io error on {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, ModelError>;
