#!/usr/bin/env python3
"""Writes a checkpoint with PaliGemma-3B's shapes and random (UNTRAINED) bf16
weights, about 5.9 GB, for the load-time and memory benchmark.

The files are laid out as Google's `paligemma-3b-pt-224` on Hugging Face: its
`config.json` (which leaves out head_dim, rope_theta, rms_norm_eps and the
activation, so rth's defaults are exercised), the legacy key names
(`vision_tower.vision_model.*`, `multi_modal_projector.*`,
`language_model.model.*`, tied head) in two shards with
`model.safetensors.index.json`. The tokenizer and rth.json come from the tiny
test fixture (its 417 tokens fit the 257 216-token vocabulary); rth.json's
image size is set to 224.

    python models/scripts/make_paligemma_3b_shapes.py --out /tmp/paligemma-3b-shapes
    cargo bench -p rth-models --bench paligemma -- --checkpoint /tmp/paligemma-3b-shapes \\
        --dtype bf16 --robots 1 --rounds 1

Needs torch and safetensors.
"""

import argparse
import json
import os
import shutil

import torch
from safetensors.torch import save_file

FIXTURE = os.path.join(os.path.dirname(__file__), "..", "tests", "fixtures", "paligemma-tiny")

CONFIG = {
    "architectures": ["PaliGemmaForConditionalGeneration"], "bos_token_id": 2, "eos_token_id": 1,
    "hidden_size": 2048, "ignore_index": -100, "image_token_index": 257152, "model_type": "paligemma",
    "pad_token_id": 0, "projection_dim": 2048,
    "text_config": {"hidden_size": 2048, "intermediate_size": 16384, "model_type": "gemma",
                    "num_attention_heads": 8, "num_hidden_layers": 18, "num_image_tokens": 256,
                    "num_key_value_heads": 1, "torch_dtype": "float32", "vocab_size": 257216},
    "torch_dtype": "float32", "transformers_version": "4.41.0.dev0",
    "vision_config": {"hidden_size": 1152, "intermediate_size": 4304, "model_type": "siglip_vision_model",
                      "num_attention_heads": 16, "num_hidden_layers": 27, "num_image_tokens": 256,
                      "patch_size": 14, "projection_dim": 2048, "projector_hidden_act": "gelu_fast",
                      "vision_use_head": False},
}


def shapes():
    v, t = CONFIG["vision_config"], CONFIG["text_config"]
    vh, vi = v["hidden_size"], v["intermediate_size"]
    out = {
        "vision_tower.vision_model.embeddings.patch_embedding.weight": (vh, 3, 14, 14),
        "vision_tower.vision_model.embeddings.patch_embedding.bias": (vh,),
        "vision_tower.vision_model.embeddings.position_embedding.weight": (256, vh),
        "vision_tower.vision_model.post_layernorm.weight": (vh,),
        "vision_tower.vision_model.post_layernorm.bias": (vh,),
        "multi_modal_projector.linear.weight": (2048, vh),
        "multi_modal_projector.linear.bias": (2048,),
        "language_model.model.embed_tokens.weight": (t["vocab_size"], t["hidden_size"]),
        "language_model.model.norm.weight": (t["hidden_size"],),
    }
    for i in range(v["num_hidden_layers"]):
        p = f"vision_tower.vision_model.encoder.layers.{i}."
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"]:
            out[p + f"self_attn.{n}.weight"] = (vh, vh)
            out[p + f"self_attn.{n}.bias"] = (vh,)
        for n in ["layer_norm1", "layer_norm2"]:
            out[p + f"{n}.weight"] = (vh,)
            out[p + f"{n}.bias"] = (vh,)
        out[p + "mlp.fc1.weight"], out[p + "mlp.fc1.bias"] = (vi, vh), (vi,)
        out[p + "mlp.fc2.weight"], out[p + "mlp.fc2.bias"] = (vh, vi), (vh,)
    h, hd = t["hidden_size"], 256
    for i in range(t["num_hidden_layers"]):
        p = f"language_model.model.layers.{i}."
        out[p + "self_attn.q_proj.weight"] = (t["num_attention_heads"] * hd, h)
        out[p + "self_attn.k_proj.weight"] = (t["num_key_value_heads"] * hd, h)
        out[p + "self_attn.v_proj.weight"] = (t["num_key_value_heads"] * hd, h)
        out[p + "self_attn.o_proj.weight"] = (h, t["num_attention_heads"] * hd)
        out[p + "mlp.gate_proj.weight"] = (t["intermediate_size"], h)
        out[p + "mlp.up_proj.weight"] = (t["intermediate_size"], h)
        out[p + "mlp.down_proj.weight"] = (h, t["intermediate_size"])
        out[p + "input_layernorm.weight"] = (h,)
        out[p + "post_attention_layernorm.weight"] = (h,)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    gen = torch.Generator().manual_seed(args.seed)
    names = sorted(shapes().items())
    total = sum(torch.Size(s).numel() for _, s in names)
    half, done, shard, index = total // 2, 0, {}, {}
    files = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    for name, shape in names:
        std = 0.3 if len(shape) == 1 else shape[-1] ** -0.5 if len(shape) == 2 else (3 * 14 * 14) ** -0.5
        shard[name] = (torch.randn(shape, generator=gen) * std).to(torch.bfloat16)
        index[name] = files[0] if done < half else files[1]
        done += torch.Size(shape).numel()
        if done >= half and index[name] == files[0]:
            save_file(shard, os.path.join(args.out, files[0]))
            shard = {}
    save_file(shard, os.path.join(args.out, files[1]))
    with open(os.path.join(args.out, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": 2 * total}, "weight_map": index}, f)
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(CONFIG, f, indent=2)
    shutil.copy(os.path.join(FIXTURE, "tokenizer.json"), args.out)
    rth = json.load(open(os.path.join(FIXTURE, "rth.json")))
    rth["name"] = "paligemma-3b-shapes-random"
    rth["training"] = f"UNTRAINED: random bf16 weights (seed {args.seed}) in PaliGemma-3B's shapes, from models/scripts/make_paligemma_3b_shapes.py"
    rth["image"].update(size=224, resample="bicubic")
    with open(os.path.join(args.out, "rth.json"), "w") as f:
        json.dump(rth, f, indent=2)
    print(f"wrote {args.out}: {total / 1e9:.2f} B parameters in bf16")


if __name__ == "__main__":
    main()
