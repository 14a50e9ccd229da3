#!/usr/bin/env python3
"""rth's PaliGemma backend beside Hugging Face `transformers` on the same
weights and the same threads: one async robot step (a frame, its action query
and its next-step motion query) for N robots batched, median over rounds.

    python models/benches/paligemma_vs_transformers.py --checkpoint DIR [--robots 1,4,16]

DIR is any PaliGemma checkpoint with an rth.json (make the ~300 M-parameter
random one with `models/scripts/make_paligemma_fixture.py --mid-size`). Needs
torch, transformers, tokenizers<1, safetensors, pillow. rth runs as
`cargo bench -p rth-models --bench paligemma`, in its own process, alternating
with transformers per robot count, so drift of the machine hits both.

The robot's wait: rth answers an async step once its action is decoded (the
next-step motion follows, as rth-server runs it); transformers' `generate`
returns both queries together. transformers runs its standard path: one `generate` over the 2N prompts
(left-padded, greedy, KV cache, the prefix attending both ways via
token_type_ids), each row with its frame's pixels, so the vision tower runs
per row; every row generates as many tokens as the action has dimensions.
rth encodes each frame once and decodes under its constraints (the action's
bins; the motion grammar), so its rows stop when their phrase ends.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

# torch's OpenMP threads would otherwise spin after each op, taking the cores
# from rth while it runs in its own process.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from tokenizers import Tokenizer  # noqa: E402
from transformers import PaliGemmaForConditionalGeneration  # noqa: E402

TASK = "pick the red cube"
PREVIOUS_MOTION = "move arm forward"


def rth(args, robots):
    cmd = ["cargo", "bench", "-q", "-p", "rth-models", "--bench", "paligemma", "--",
           "--checkpoint", args.checkpoint, "--robots", str(robots), "--rounds", str(args.rounds),
           "--threads", str(args.threads), "--json"]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    return next(r for r in rows if r.get("robots") == robots), next(r for r in rows if r.get("what") == "load")


class Transformers:
    def __init__(self, checkpoint, threads):
        torch.set_num_threads(threads)
        t = time.time()
        self.model = PaliGemmaForConditionalGeneration.from_pretrained(checkpoint, dtype=torch.float32).eval()
        self.load_s = time.time() - t
        self.tok = Tokenizer.from_file(os.path.join(checkpoint, "tokenizer.json"))
        rth_json = json.load(open(os.path.join(checkpoint, "rth.json")))
        cfg = self.model.config
        self.size = cfg.vision_config.image_size
        self.n_image = (self.size // cfg.vision_config.patch_size) ** 2
        self.image_token = cfg.image_token_index
        self.dims = len(rth_json["action_space"]["dims"])
        p = rth_json["prompts"]
        bos, nl = self.tok.token_to_id("<bos>"), self.tok.token_to_id("\n")
        ids = lambda text: [bos] + self.tok.encode(text, add_special_tokens=False).ids + [nl]
        self.prompts = [ids(p["action"].format(task=TASK, motion=PREVIOUS_MOTION)), ids(p["motion"].format(task=TASK))]

    def round(self, robots):
        rows = [self.prompts[i % 2] for i in range(2 * robots)]
        longest = max(len(r) for r in rows)
        pad = [[0] * (longest - len(r)) for r in rows]
        ids = torch.tensor([p + [self.image_token] * self.n_image + r for p, r in zip(pad, rows)])
        mask = torch.tensor([[0] * len(p) + [1] * (self.n_image + len(r)) for p, r in zip(pad, rows)])
        gen = torch.Generator().manual_seed(0)
        frames = torch.rand((robots, 3, self.size, self.size), generator=gen) * 2 - 1
        pixels = frames.repeat_interleave(2, dim=0)
        t = time.time()
        with torch.no_grad():
            self.model.generate(input_ids=ids, attention_mask=mask, pixel_values=pixels,
                                token_type_ids=torch.zeros_like(ids), max_new_tokens=self.dims,
                                min_new_tokens=self.dims, do_sample=False)
        return time.time() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--robots", default="1,4,16")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    hf = Transformers(args.checkpoint, args.threads)
    print(f"transformers loaded in {hf.load_s:.2f} s; torch {torch.__version__}, {args.threads} threads", file=sys.stderr)
    table = []
    for n in [int(x) for x in args.robots.split(",")]:
        hf.round(n)
        hf_ms = statistics.median(hf.round(n) for _ in range(args.rounds)) * 1e3
        ours, load = rth(args, n)
        table.append((n, ours, hf_ms))
        print(f"{n} robots: rth {ours['round_ms']:.0f} ms, transformers {hf_ms:.0f} ms", file=sys.stderr)
    print(f"rth: {load['parameters'] / 1e6:.1f} M parameters ({load['dtype']}), loaded in {load['seconds']:.2f} s, "
          f"resident {load['resident_bytes'] / 1e9:.2f} GB; transformers loaded in {hf.load_s:.2f} s")
    print("| robots | rth: action ready, action first, ms | rth: both queries, ms | rth steps/s "
          "| transformers: both queries, ms | transformers steps/s | steps/s, rth ÷ transformers "
          "| wait for the action, transformers ÷ rth |")
    print("|---|---|---|---|---|---|---|---|")
    for n, ours, hf_ms in table:
        hf_sps = n / (hf_ms / 1e3)
        print(f"| {n} | {ours['action_first_ms']:.0f} | {ours['round_ms']:.0f} | {ours['steps_per_s']:.2f} "
              f"| {hf_ms:.0f} | {hf_sps:.2f} | {ours['steps_per_s'] / hf_sps:.2f} "
              f"| {hf_ms / ours['action_first_ms']:.2f} |")


if __name__ == "__main__":
    main()
