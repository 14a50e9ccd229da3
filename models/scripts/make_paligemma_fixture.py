#!/usr/bin/env python3
"""Writes the tiny random PaliGemma test checkpoint and what transformers answers on it.

The checkpoint is an UNTRAINED, randomly initialized PaliGemma (SigLIP + Gemma) in
Hugging Face's files, made by PyPI `transformers` on CPU, plus a tiny `tokenizer.json`
made by PyPI `tokenizers` (a SentencePiece-style BPE over the prompt and motion words,
`<bos>`/`<eos>`, `<image>`, "\\n" and 256 action tokens at the end of the
vocabulary, OpenVLA's convention) and rth's `rth.json`. `expected.json` holds, per
image and query, the prompt ids, the first generated step's logits and the tokens of
constrained greedy decoding, all computed by `transformers`:

- the prefix (image tokens, `<bos>`, prompt, "\\n") attends both ways
  (`token_type_ids` zeros over it), generated tokens causally;
- a motion query may only emit a phrase of the motion grammar (a trie over its
  tokens, from `rth-models info --motions`), then `<eos>`; an action query exactly
  one action token per action dimension.

Usage (needs torch, transformers, tokenizers<1, safetensors, pillow):
    rth-models info models/checkpoints/rth-tiny-untrained --motions > /tmp/motions.txt
    python models/scripts/make_paligemma_fixture.py --motions /tmp/motions.txt \\
        --out models/tests/fixtures/paligemma-tiny

With `--mid-size` it writes instead a random checkpoint of about 300 M parameters
(SigLIP-B/16 at 224 px and a 6-layer Gemma) for the benchmark, and no expected.json.
"""

import argparse
import json
import os

import numpy as np
import torch
from PIL import Image
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import GemmaConfig, PaliGemmaConfig, PaliGemmaForConditionalGeneration, SiglipVisionConfig

ACTION_BINS = 256
TASKS = ["pick the red cube", "push the blue cube left", "place the cube on the green pad"]
PROMPTS = {
    "motion": "Q: What skill should the robot do to {task}? A: ",
    "action": "Q: What action should the robot do to {task}, with current skill: {motion}? A: ",
    "flat": "Q: What action should the robot do to {task}? A: ",
}
ACTION_SPACE = {
    "dims": [
        {"name": "terminate", "low": 0.0, "high": 1.0},
        {"name": "x", "low": -0.05, "high": 0.05},
        {"name": "y", "low": -0.05, "high": 0.05},
        {"name": "z", "low": -0.05, "high": 0.05},
        {"name": "roll", "low": -0.25, "high": 0.25},
        {"name": "pitch", "low": -0.25, "high": 0.25},
        {"name": "yaw", "low": -0.25, "high": 0.25},
        {"name": "gripper", "low": -1.0, "high": 1.0},
    ],
    "bins": ACTION_BINS,
}
MAX_MOTION_TOKENS = 16


def build_tokenizer(motions):
    """A SentencePiece-style BPE ("▁" marks a word start) over the prompt and motion words."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    tok.decoder = decoders.Metaspace()
    corpus = [p.format(task=t, motion=m) for p in PROMPTS.values() for t in TASKS for m in motions[:50]]
    corpus += motions
    trainer = trainers.BpeTrainer(
        vocab_size=160,
        special_tokens=["<pad>", "<eos>", "<bos>", "<unk>", "<image>"],
        show_progress=False,
    )
    tok.train_from_iterator(corpus, trainer)
    tok.add_tokens(["\n"])
    tok.add_special_tokens([f"<act{b:03d}>" for b in range(ACTION_BINS)])
    return tok


def prompt_ids(tok, text):
    """<bos> + the prompt's tokens + "\\n", as rth builds a PaliGemma prefix."""
    return [tok.token_to_id("<bos>")] + tok.encode(text, add_special_tokens=False).ids + [tok.token_to_id("\n")]


def randomize(model, seed):
    """Every parameter from a seeded normal, norms included (transformers starts them at zero)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            if "patch_embedding.weight" in name:
                std = 1.0 / np.sqrt(p[0].numel())
            elif p.dim() >= 2:
                # Rows of unit norm for embeddings; unit-variance outputs for linear layers.
                std = 1.0 / np.sqrt(p.shape[-1])
            else:
                std = 0.3
            p.copy_(torch.randn(p.shape, generator=gen) * std)


def config(vocab, image_token, tiny=True):
    if tiny:
        vision = SiglipVisionConfig(
            hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
            image_size=20, patch_size=5, vision_use_head=False, projection_dim=32,
        )
        text = GemmaConfig(
            hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
            num_key_value_heads=1, head_dim=8, vocab_size=vocab, max_position_embeddings=256,
        )
        hidden = 32
    else:
        vision = SiglipVisionConfig(
            hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
            image_size=224, patch_size=16, vision_use_head=False, projection_dim=2048,
        )
        # Gemma's shape at half width, with a vocabulary padded to 32768 so the
        # output head costs what a real one does per token.
        text = GemmaConfig(
            hidden_size=1024, intermediate_size=8192, num_hidden_layers=6, num_attention_heads=8,
            num_key_value_heads=1, head_dim=128, vocab_size=32768, max_position_embeddings=8192,
        )
        hidden = 1024
    return PaliGemmaConfig(
        vision_config=vision.to_dict(), text_config=text.to_dict(), image_token_index=image_token,
        projection_dim=hidden, hidden_size=hidden, vocab_size=text.vocab_size,
        pad_token_id=0, eos_token_id=1, bos_token_id=2,
    )


def make_images(out, n, size, seed):
    """Frames with a background gradient and a few coloured squares, as PNG."""
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        img = np.zeros((size, size, 3), np.uint8)
        img[..., 0] = np.linspace(0, 255, size)[None, :]
        img[..., 1] = rng.integers(0, 256)
        img[..., 2] = np.linspace(255, 0, size)[:, None]
        for _ in range(3):
            y, x = rng.integers(0, size - 4, 2)
            img[y:y + 4, x:x + 4] = rng.integers(0, 256, 3)
        path = os.path.join(out, f"image{i}.png")
        Image.fromarray(img).save(path)
        paths.append(path)
    return paths


def pixels(path):
    """SigLIP's preprocessing at the model's own size: [0, 1], then mean/std 0.5."""
    arr = np.asarray(Image.open(path).convert("RGB"), np.float32) / 255.0
    return torch.from_numpy(((arr - 0.5) / 0.5).transpose(2, 0, 1).copy())


class Grammar:
    """The motion grammar as a token trie, walked as rth's constrained decoding walks it."""

    def __init__(self, tok, motions):
        self.children = [{}]
        self.complete = [False]
        for phrase in motions:
            ids = tok.encode(phrase, add_special_tokens=False).ids
            if len(ids) > MAX_MOTION_TOKENS:
                continue
            node = 0
            for t in ids:
                if t not in self.children[node]:
                    self.children.append({})
                    self.complete.append(False)
                    self.children[node][t] = len(self.children) - 1
                node = self.children[node][t]
            self.complete[node] = True


def constrained_greedy(model, prefix_ids, image_token, n_image, pix, kind, tok, grammar, action_ids, dims):
    eos = tok.token_to_id("<eos>")
    generated, first_logits, node = [], None, 0
    while True:
        ids = [image_token] * n_image + prefix_ids + generated
        types = [0] * (n_image + len(prefix_ids)) + [1] * len(generated)
        with torch.no_grad():
            out = model(
                input_ids=torch.tensor([ids]), pixel_values=pix[None],
                token_type_ids=torch.tensor([types]), attention_mask=torch.ones(1, len(ids), dtype=torch.long),
            )
        logits = out.logits[0, -1].double()
        if first_logits is None:
            first_logits = logits.tolist()
        if kind == "action":
            allowed = action_ids
        else:
            allowed = list(grammar.children[node]) + ([eos] if grammar.complete[node] else [])
        mask = torch.full_like(logits, float("-inf"))
        mask[allowed] = 0.0
        token = int(torch.argmax(logits + mask))
        generated.append(token)
        if kind == "action":
            if len(generated) == dims:
                return generated, first_logits
        else:
            if token == eos:
                return generated[:-1], first_logits
            node = grammar.children[node][token]
            if not grammar.children[node]:
                return generated, first_logits


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--motions", required=True, help="every motion phrase, one a line (rth-models info --motions)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images", type=int, default=6)
    ap.add_argument("--mid-size", action="store_true", help="a ~300 M-parameter random checkpoint for benchmarks")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    motions = [m for m in open(args.motions).read().splitlines() if m]

    tok = build_tokenizer(motions)
    vocab = tok.get_vocab_size(with_added_tokens=True)
    image_token = tok.token_to_id("<image>")
    # OpenVLA's convention: bin b is token id V - 1 - b of the text vocabulary V.
    action_ids = [vocab - 1 - b for b in range(ACTION_BINS)]
    assert all(tok.id_to_token(i).startswith("<act") for i in action_ids)
    tok.save(os.path.join(args.out, "tokenizer.json"))

    cfg = config(vocab, image_token, tiny=not args.mid_size)
    torch.manual_seed(args.seed)
    model = PaliGemmaForConditionalGeneration(cfg).eval()
    randomize(model, args.seed)
    model.save_pretrained(args.out, safe_serialization=True)
    size = cfg.vision_config.image_size
    rth = {
        "name": "paligemma-mid-random" if args.mid_size else "paligemma-tiny-random",
        "trained": False,
        "training": f"UNTRAINED: random weights (seed {args.seed}) from models/scripts/make_paligemma_fixture.py",
        "prompts": PROMPTS,
        "action_space": ACTION_SPACE,
        "action_tokens": "openvla",
        "image": {"size": size, "resample": "bilinear", "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]},
        "max_motion_tokens": MAX_MOTION_TOKENS,
    }
    with open(os.path.join(args.out, "rth.json"), "w") as f:
        json.dump(rth, f, indent=2)
        f.write("\n")
    if args.mid_size:
        print(f"wrote {args.out}: {sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters")
        return

    grammar = Grammar(tok, motions)
    n_image = (size // cfg.vision_config.patch_size) ** 2
    dims = len(ACTION_SPACE["dims"])
    cases = []
    for i, path in enumerate(make_images(args.out, args.images, size, args.seed)):
        task = TASKS[i % len(TASKS)]
        motion = motions[(7 * i) % len(motions)]
        for kind, text in [
            ("motion", PROMPTS["motion"].format(task=task)),
            ("action", PROMPTS["action"].format(task=task, motion=motion)),
        ]:
            ids = prompt_ids(tok, text)
            tokens, first = constrained_greedy(
                model, ids, image_token, n_image, pixels(path), kind, tok, grammar, action_ids, dims
            )
            cases.append({
                "image": os.path.basename(path), "task": task, "kind": kind,
                "motion": motion if kind == "action" else None,
                "prompt_ids": ids, "tokens": tokens,
                "text": tok.decode(tokens) if kind == "motion" else None,
                "first_logits": [round(x, 7) for x in first],
            })
    expected = {
        "made_by": f"transformers {__import__('transformers').__version__}, torch {torch.__version__}, "
                   f"tokenizers {__import__('tokenizers').__version__}",
        "cases": cases,
    }
    with open(os.path.join(args.out, "expected.json"), "w") as f:
        json.dump(expected, f)
    print(f"wrote {args.out}: {sum(p.numel() for p in model.parameters())} parameters, {len(cases)} cases")


if __name__ == "__main__":
    main()
