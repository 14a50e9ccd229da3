//! Checkpoint directories: `config.json`, `model.safetensors`, `tokenizer.json`.
//! Loading checks each file and names what is wrong; [`init_checkpoint`] writes
//! a randomly initialized (untrained) checkpoint.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};
use rand::{rngs::StdRng, Rng, SeedableRng};

use crate::action::ActionSpace;
use crate::config::{ArchConfig, CheckpointConfig, ImageNormalization};
use crate::error::{ModelError, Result};
use crate::motion::LabelerConfig;
use crate::nn::Kernels;
use crate::policy::Policy;
use crate::tabletop::model::RthModel;
use crate::vocab::{build_tokenizer_json, PolicyTokenizer};

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// The three files of a checkpoint, in memory (read from a directory or embedded).
#[derive(Debug, Clone)]
pub struct CheckpointFiles {
    pub config: Vec<u8>,
    pub weights: Vec<u8>,
    pub tokenizer: Vec<u8>,
}

impl CheckpointFiles {
    pub fn read_dir(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(ModelError::Checkpoint(format!(
                "{} is not a checkpoint directory",
                dir.display()
            )));
        }
        let read = |file: &'static str| -> Result<Vec<u8>> {
            let path = dir.join(file);
            match std::fs::read(&path) {
                Ok(bytes) => Ok(bytes),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    Err(ModelError::MissingFile {
                        path: dir.to_path_buf(),
                        file,
                    })
                }
                Err(source) => Err(ModelError::Io { path, source }),
            }
        };
        Ok(Self {
            config: read(CONFIG_FILE)?,
            weights: read(WEIGHTS_FILE)?,
            tokenizer: read(TOKENIZER_FILE)?,
        })
    }
}

/// Loaded tensors that remember which names the model asked for, so tensors
/// the architecture does not use are reported instead of silently ignored.
struct TrackedTensors {
    tensors: HashMap<String, Tensor>,
    used: Mutex<HashSet<String>>,
}

#[derive(Clone)]
struct TrackedBackend(Arc<TrackedTensors>);

impl SimpleBackend for TrackedBackend {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let tensor = self.get_unchecked(name, dtype, dev)?;
        if tensor.shape() != &s {
            candle_core::bail!(
                "tensor {name} has shape {:?}, the config's architecture needs {:?}",
                tensor.dims(),
                s.dims()
            );
        }
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let Some(t) = self.0.tensors.get(name) else {
            candle_core::bail!("tensor {name} is missing");
        };
        self.0
            .used
            .lock()
            .expect("not poisoned")
            .insert(name.to_string());
        t.to_device(dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.0.tensors.contains_key(name)
    }
}

/// Loads a checkpoint for inference.
pub fn load_policy(files: &CheckpointFiles, device: &Device) -> Result<Policy> {
    load_with_kernels(files, device, Kernels::Fused)
}

/// Loads any checkpoint directory in f32: the family is read from its `config.json`.
pub fn load_policy_dir(dir: &Path, device: &Device) -> Result<Policy> {
    load_policy_dir_as(dir, DType::F32, device)
}

/// Which model family a checkpoint directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    Tabletop,
    PaliGemma,
}

pub fn checkpoint_family(dir: &Path) -> Result<Family> {
    let path = dir.join(CONFIG_FILE);
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(if dir.is_dir() {
                ModelError::MissingFile {
                    path: dir.to_path_buf(),
                    file: CONFIG_FILE,
                }
            } else {
                ModelError::Checkpoint(format!("{} is not a checkpoint directory", dir.display()))
            })
        }
        Err(source) => return Err(ModelError::Io { path, source }),
    };
    let hf_model_type = serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .is_some_and(|v| v.get("model_type").is_some());
    if hf_model_type {
        // A Hugging Face config: its parser names a model_type rth does not serve.
        crate::paligemma::config::PaliGemmaConfig::from_json(&text)?;
        return Ok(Family::PaliGemma);
    }
    Ok(Family::Tabletop)
}

/// Loads any checkpoint directory with its weights in `dtype` (the tabletop
/// model runs in f32 only).
pub fn load_policy_dir_as(dir: &Path, dtype: DType, device: &Device) -> Result<Policy> {
    match checkpoint_family(dir)? {
        Family::PaliGemma => crate::paligemma::checkpoint::load_policy(dir, dtype, device),
        Family::Tabletop if dtype != DType::F32 => Err(ModelError::InvalidConfig(format!(
            "dtype {} is for PaliGemma checkpoints; the tabletop model runs in f32",
            crate::backend::dtype_name(dtype)
        ))),
        Family::Tabletop => load_policy(&CheckpointFiles::read_dir(dir)?, device),
    }
}

/// Loads a checkpoint with the chosen kernels (`Differentiable` for training).
pub fn load_with_kernels(
    files: &CheckpointFiles,
    device: &Device,
    kernels: Kernels,
) -> Result<Policy> {
    let text = std::str::from_utf8(&files.config)
        .map_err(|_| ModelError::InvalidConfig("config.json is not UTF-8".into()))?;
    let config = CheckpointConfig::from_json(text)?;
    let tokenizer = PolicyTokenizer::from_bytes(&files.tokenizer, config.action_space.bins)?;
    if tokenizer.vocab_size() != config.architecture.vocab_size {
        return Err(ModelError::Checkpoint(format!(
            "config.json says architecture.vocab_size = {}, but tokenizer.json has {} tokens",
            config.architecture.vocab_size,
            tokenizer.vocab_size()
        )));
    }
    let tensors = candle_core::safetensors::load_buffer(&files.weights, device)
        .map_err(|e| ModelError::Checkpoint(format!("model.safetensors does not parse: {e}")))?;
    let tracked = Arc::new(TrackedTensors {
        tensors,
        used: Mutex::new(HashSet::new()),
    });
    let vb = VarBuilder::from_backend(
        Box::new(TrackedBackend(tracked.clone())),
        DType::F32,
        device.clone(),
    );
    let model = RthModel::new(&config.architecture, vb, kernels).map_err(|e| {
        ModelError::Checkpoint(format!(
            "model.safetensors does not match config.json: {}",
            first_line(&e.to_string())
        ))
    })?;
    let used = tracked.used.lock().expect("not poisoned");
    let mut unused: Vec<&String> = tracked
        .tensors
        .keys()
        .filter(|k| !used.contains(*k))
        .collect();
    if !unused.is_empty() {
        unused.sort();
        return Err(ModelError::Checkpoint(format!(
            "model.safetensors has tensors the config.json architecture does not use: {}",
            unused
                .iter()
                .take(5)
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    let parameters = tracked.tensors.values().map(|t| t.elem_count()).sum();
    Policy::new(config, tokenizer, model, parameters)
}

fn first_line(s: &str) -> &str {
    s.lines().next().unwrap_or(s)
}

/// Creates tensors from their init hints with a seeded generator and keeps them for saving.
struct InitState {
    rng: Mutex<StdRng>,
    created: Mutex<HashMap<String, Tensor>>,
}

#[derive(Clone)]
struct SeededInit(Arc<InitState>);

impl SimpleBackend for SeededInit {
    fn get(
        &self,
        s: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(t) = self.0.created.lock().expect("not poisoned").get(name) {
            return Ok(t.clone());
        }
        let n = s.elem_count();
        let mut rng = self.0.rng.lock().expect("not poisoned");
        let values: Vec<f32> = match init {
            Init::Const(c) => vec![c as f32; n],
            Init::Randn { mean, stdev } => (0..n)
                .map(|_| (mean + stdev * standard_normal(&mut rng)) as f32)
                .collect(),
            Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up) as f32).collect(),
            Init::Kaiming { .. } => candle_core::bail!("Kaiming init is not used by rth models"),
        };
        let t = Tensor::from_vec(values, s, dev)?.to_dtype(dtype)?;
        self.0
            .created
            .lock()
            .expect("not poisoned")
            .insert(name.to_string(), t.clone());
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("tensor {name} requested without a shape during init")
    }

    fn contains_tensor(&self, _: &str) -> bool {
        false
    }
}

/// Box–Muller: one draw from N(0, 1).
fn standard_normal(rng: &mut StdRng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// What `init_checkpoint` should write.
#[derive(Debug, Clone)]
pub struct InitOptions {
    pub name: String,
    /// Architecture preset: `tiny` or `small`.
    pub preset: String,
    pub action_space: ActionSpace,
    pub seed: u64,
    /// Storage type of the weights file; they load as f32 either way.
    pub storage: DType,
    /// Robot state values the model reads beside each frame (none: pixels only).
    pub state_names: Vec<String>,
    /// Spatial-softmax keypoints (0: none).
    pub keypoints: usize,
}

/// Writes a randomly initialized checkpoint, marked `trained: false`.
pub fn init_checkpoint(dir: &Path, opts: &InitOptions) -> Result<CheckpointConfig> {
    if !matches!(opts.storage, DType::F32 | DType::F16 | DType::BF16) {
        return Err(ModelError::InvalidConfig(format!(
            "weights can be stored as f32, f16 or bf16, not {:?}",
            opts.storage
        )));
    }
    let (config, tokenizer_json) = fresh_config(opts)?;
    let tensors = seeded_weights(&config.architecture, opts.seed)?
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(opts.storage)?)))
        .collect::<candle_core::Result<_>>()?;
    write_checkpoint(dir, &config, &tokenizer_json, &tensors)?;
    Ok(config)
}

/// The initial weights of `arch`, drawn from each parameter's init hint by a
/// generator seeded with `seed`: the same seed gives the same weights.
pub fn seeded_weights(arch: &ArchConfig, seed: u64) -> Result<HashMap<String, Tensor>> {
    let init = SeededInit(Arc::new(InitState {
        rng: Mutex::new(StdRng::seed_from_u64(seed)),
        created: Mutex::new(HashMap::new()),
    }));
    let vb = VarBuilder::from_backend(Box::new(init.clone()), DType::F32, Device::Cpu);
    RthModel::new(arch, vb, Kernels::Fused)?;
    let created = init.0.created.lock().expect("not poisoned").clone();
    Ok(created)
}

/// Writes a checkpoint directory. Each file is written beside its final name
/// and renamed into place, weights before config, so a reader never sees a
/// half-written file.
pub fn write_checkpoint(
    dir: &Path,
    config: &CheckpointConfig,
    tokenizer_json: &str,
    tensors: &HashMap<String, Tensor>,
) -> Result<()> {
    config.validate()?;
    std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ModelError::Io { path, source }
    };
    let place = |file: &str, write: &dyn Fn(&Path) -> Result<()>| -> Result<()> {
        let path: PathBuf = dir.join(file);
        let tmp = dir.join(format!("{file}.tmp"));
        write(&tmp)?;
        std::fs::rename(&tmp, &path).map_err(io(&path))
    };
    place(TOKENIZER_FILE, &|p| {
        std::fs::write(p, tokenizer_json).map_err(io(p))
    })?;
    place(WEIGHTS_FILE, &|p| {
        Ok(candle_core::safetensors::save(tensors, p)?)
    })?;
    place(CONFIG_FILE, &|p| {
        std::fs::write(p, config.to_json()).map_err(io(p))
    })
}

/// The config and `tokenizer.json` of a new checkpoint of `opts.preset`,
/// marked untrained (training replaces that once it has trained).
pub fn fresh_config(opts: &InitOptions) -> Result<(CheckpointConfig, String)> {
    let tokenizer_json = build_tokenizer_json(opts.action_space.bins);
    let tokenizer = PolicyTokenizer::from_bytes(tokenizer_json.as_bytes(), opts.action_space.bins)?;
    let architecture = ArchConfig {
        state_dim: opts.state_names.len(),
        keypoints: opts.keypoints,
        ..ArchConfig::by_name(&opts.preset, tokenizer.vocab_size()).ok_or_else(|| {
            ModelError::InvalidConfig(format!(
                "unknown preset {:?}; use {}",
                opts.preset,
                ArchConfig::PRESETS
            ))
        })?
    };
    let config = CheckpointConfig {
        name: opts.name.clone(),
        trained: false,
        training: format!(
            "UNTRAINED: randomly initialized by `rth-models init --preset {} --seed {}`; its motions and actions are meaningless",
            opts.preset, opts.seed
        ),
        architecture,
        image: ImageNormalization::default(),
        labeler: LabelerConfig::for_space(&opts.action_space),
        action_space: opts.action_space.clone(),
        prompts: Default::default(),
        state_names: opts.state_names.clone(),
        max_motion_tokens: 10,
        training_run: None,
    };
    config.validate()?;
    Ok((config, tokenizer.to_json()?))
}
