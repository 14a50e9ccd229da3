//! The model is trainable: with differentiable kernels, one optimizer step on
//! a tiny batch gives every parameter a non-zero gradient and changes it.

use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, VarBuilder, VarMap};
use rth_models::nn::Kernels;
use rth_models::vocab::{build_tokenizer_json, PolicyTokenizer};
use rth_models::{ArchConfig, PrefillItem, RthModel};

#[test]
fn one_optimizer_step_gives_every_parameter_a_gradient() {
    let dev = Device::Cpu;
    let tokenizer = PolicyTokenizer::from_bytes(build_tokenizer_json(256).as_bytes(), 256).unwrap();
    let cfg = ArchConfig {
        image_size: 24,
        patch_size: 6,
        width: 32,
        heads: 2,
        mlp_dim: 64,
        vit_layers: 1,
        encoder_layers: 1,
        decoder_layers: 1,
        max_prompt_len: 8,
        max_decode_len: 4,
        ..ArchConfig::tiny(tokenizer.vocab_size())
    };
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let model = RthModel::new(&cfg, vb, Kernels::Differentiable).unwrap();

    let pixels = Tensor::randn(0f32, 1.0, (2, 3, 24, 24), &dev).unwrap();
    let images = model.encode_images(&pixels).unwrap();
    // Prompts fill every prompt position so each positional row is used.
    let prompts = [
        tokenizer
            .encode("pick the red cube in the bowl now")
            .unwrap(),
        tokenizer
            .encode("push the blue cube left and then up")
            .unwrap(),
    ];
    let prompts: Vec<Vec<u32>> = prompts.iter().map(|p| p[..8].to_vec()).collect();
    let items: Vec<PrefillItem> = images
        .iter()
        .zip(&prompts)
        .map(|(image, prompt)| PrefillItem { image, prompt })
        .collect();
    let queries: Vec<Arc<_>> = model
        .prefill(&items)
        .unwrap()
        .into_iter()
        .map(Arc::new)
        .collect();
    let refs: Vec<&_> = queries.iter().map(|q| q.as_ref()).collect();
    let a = tokenizer.action_base;
    let inputs = Tensor::new(
        &[
            [tokenizer.bos, a + 3, a + 9, a + 200],
            [tokenizer.bos, a + 1, a + 2, a + 3],
        ],
        &dev,
    )
    .unwrap();
    let targets = Tensor::new(
        &[
            [a + 3, a + 9, a + 200, tokenizer.eos],
            [a + 1, a + 2, a + 3, tokenizer.eos],
        ],
        &dev,
    )
    .unwrap();
    let logits = model.decode_teacher_forced(&refs, &inputs).unwrap();
    let loss = candle_nn::loss::cross_entropy(
        &logits.reshape(((), cfg.vocab_size)).unwrap(),
        &targets.flatten_all().unwrap(),
    )
    .unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert!(vars.len() > 20, "{} parameters", vars.len());
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    for name in &names {
        let g = grads
            .get(vars[*name].as_tensor())
            .unwrap_or_else(|| panic!("{name} has no gradient"));
        let norm = g
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(norm > 0.0, "{name} has a zero gradient");
    }
    let before: Vec<Tensor> = names
        .iter()
        .map(|n| vars[*n].as_tensor().copy().unwrap())
        .collect();
    let mut opt = candle_nn::AdamW::new_lr(vars.values().cloned().collect(), 1e-3).unwrap();
    opt.step(&grads).unwrap();
    for (name, old) in names.iter().zip(before) {
        let moved = (vars[*name].as_tensor() - old)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap();
        assert!(
            moved.to_scalar::<f32>().unwrap() > 0.0,
            "{name} did not change"
        );
    }
    // The loss is a proper mean cross-entropy over the vocabulary.
    let l = loss.to_scalar::<f32>().unwrap();
    assert!(l.is_finite() && l > 0.0);
}
