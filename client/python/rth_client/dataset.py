"""Demonstration datasets: scripted-expert episodes recorded to the rth-dataset/1
layout (Parquet with PNG frames), which rth-models reads in Rust.

    <root>/meta/info.json       format, fps, image size, action and state names,
                                tasks, counts, the chunk files, the labeler used;
                                keep_failed_episodes (true for a DAgger
                                collection) makes training keep failed episodes
    <root>/meta/episodes.jsonl  one line per episode: index, task, seed, length,
                                success, chunk
    <root>/data/chunk-NNN.parquet
                                one row per step: episode_index (int64),
                                frame_index (int64), task (string), image
                                (binary, PNG RGB8), state (list<float32>),
                                action (list<float32>), motion (string),
                                done (bool, the episode's last step), and
                                where the simulator knows them, objects
                                (list<float32>: the objects' positions,
                                info.json's object_position_names; for
                                training only, never a policy input)

Row t of an episode holds the frame and state the robot saw before action t.
Motions come from the Rust labeler (`rth-models label`, or a server's Label
call), never from Python. meta/info.json is written last: a directory without
it is an interrupted collection.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .cli import UsageError, friendly_errors, parser
from .binaries import find_binary
from .environments import ENVIRONMENTS, TABLETOP, Environment, add_env_args, resolve
from .client import MODES, RthClient
from .dagger import PolicyInTheLoop
from .experts import Perturbation, run_expert, run_reactive_expert

FORMAT = "rth-dataset/1"
STATE_NAMES = TABLETOP.state_names


def encode_png(frame: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame, mode="RGB").save(buf, format="PNG")
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


# -- labelers ---------------------------------------------------------------
class CliLabeler:
    """The Rust labeler through a long-lived `rth-models label` process."""

    def __init__(self, binary: Path | None = None, checkpoint: str | None = None):
        binary = binary or find_binary("rth-models", "RTH_MODELS_BIN")
        extra = ["--checkpoint", checkpoint] if checkpoint else []
        info = json.loads(subprocess.run([str(binary), "info", *extra], check=True, capture_output=True, text=True).stdout)
        self.action_names = [d["name"] for d in info["action_space"]["dims"]]
        self.image_size = info["architecture"]["image_size"]
        self.description = f"rth-models label (checkpoint {info['name']})"
        self._proc = subprocess.Popen([str(binary), "label", *extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def label(self, actions) -> list[str]:
        motions = []
        for a in actions:
            self._proc.stdin.write(json.dumps([float(v) for v in a]) + "\n")
            self._proc.stdin.flush()
            line = self._proc.stdout.readline()
            if not line:
                raise RuntimeError(f"rth-models label exited with {self._proc.wait()} on action {list(a)}")
            motions.append(json.loads(line)["motion"])
        return motions

    def close(self):
        self._proc.stdin.close()
        self._proc.wait(timeout=10)


class ServerLabeler:
    """The Rust labeler through a running server's Label call."""

    def __init__(self, target: str, token: str | None = None):
        from .client import RthClient

        self._client = RthClient(target, token=token)
        info = self._client.model_info()
        self.action_names = [d.name for d in info.action_space]
        self.image_size = info.image_size
        self.description = f"Label on the server at {target} (checkpoint {info.name})"

    def label(self, actions) -> list[str]:
        return self._client.label(actions)

    def close(self):
        self._client.close()


# -- writing ----------------------------------------------------------------
def _frames_table(episode_index: int, ep, motions: list[str], object_position_names: list[str]):
    import pyarrow as pa

    n = len(ep.actions)
    objects = {}
    if object_position_names:
        if len(ep.objects) != n or any(len(o) != len(object_position_names) for o in ep.objects):
            raise ValueError(f"episode {episode_index}: {len(ep.objects)} object-position records for {n} steps, each of {len(object_position_names)} values expected")
        objects["objects"] = pa.array([o.astype(np.float32) for o in ep.objects], pa.list_(pa.float32()))
    return pa.table(
        {
            "episode_index": pa.array([episode_index] * n, pa.int64()),
            "frame_index": pa.array(range(n), pa.int64()),
            "task": pa.array([ep.task] * n, pa.string()),
            "image": pa.array([encode_png(f) for f in ep.frames[:n]], pa.binary()),
            "state": pa.array([s.astype(np.float32) for s in ep.states], pa.list_(pa.float32())),
            "action": pa.array([a.astype(np.float32) for a in ep.actions], pa.list_(pa.float32())),
            "motion": pa.array(motions, pa.string()),
            "done": pa.array([i == n - 1 for i in range(n)], pa.bool_()),
            **objects,
        }
    )


def _write_atomically(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _perturbation_note(p: Perturbation) -> str:
    if p == Perturbation():
        return ""
    return f", executed actions perturbed (x/y/z noise {p.scale} x speed limit on {p.prob:.0%} of steps; recorded actions are the expert's)"


def collect(
    root: Path,
    labeler,
    tasks: list[str],
    episodes_per_task: int,
    seed: int = 0,
    chunk_episodes: int = 50,
    max_steps: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    expert: str | None = None,
    perturbation: Perturbation = Perturbation(),
    environment: Environment = TABLETOP,
    policy=None,
) -> dict:
    """Records `episodes_per_task` expert episodes of each task of `environment`;
    returns meta/info.json's content. `expert` is one of `environment.experts`
    (default the first): on the tabletop "scripted" (waypoint generators) or
    "reactive" (a function of the current state, which alone can be
    perturbed); Meta-World's own scripted policies are reactive. `max_steps`
    defaults to the environment's episode limit. `policy` (a
    `rth_client.dagger.PolicyInTheLoop`) makes a served policy drive instead,
    with the reactive expert's actions recorded (DAgger)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    expert = expert or ("reactive" if policy is not None else next(iter(environment.experts)))
    max_steps = environment.max_steps if max_steps is None else max_steps
    unknown = [t for t in tasks if t not in environment.tasks]
    if unknown:
        raise ValueError(f"tasks: unknown {environment.title} tasks {unknown}; known: {sorted(environment.tasks)}")
    if episodes_per_task < 1 or chunk_episodes < 1 or max_steps < 1:
        raise ValueError("episodes_per_task, chunk_episodes and max_steps must be at least 1")
    if expert not in environment.experts:
        raise ValueError(f"expert: unknown {expert!r} (not a {environment.title} expert); known: {sorted(environment.experts)}")
    if expert == "scripted" and perturbation != Perturbation():
        raise ValueError("perturbation: only the reactive expert recovers from perturbed actions")
    if policy is not None and (expert != "reactive" or perturbation != Perturbation()):
        raise ValueError("policy: a policy-driven collection records the reactive expert's labels, unperturbed")
    if policy is not None and policy.action_names != environment.action_names:
        raise ValueError(f"policy: the served checkpoint's action space {policy.action_names} is not {environment.title}'s {environment.action_names}")
    if labeler.action_names != environment.action_names:
        raise ValueError(f"the labeler's action space {labeler.action_names} is not {environment.title}'s {environment.action_names}")
    root = Path(root)
    if root.exists() and any(root.iterdir()) and not overwrite:
        raise FileExistsError(f"{root} is not empty; pass overwrite=True (--overwrite) to replace it")
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "data").mkdir(parents=True, exist_ok=True)
    # An overwritten dataset must not keep chunks or metadata of the old one.
    for stale in [root / "meta" / "info.json", root / "meta" / "episodes.jsonl", *(root / "data").glob("chunk-*.parquet*")]:
        stale.unlink(missing_ok=True)

    env = environment.make(labeler.image_size)
    jobs = [(task, seed + i) for task in tasks for i in range(episodes_per_task)]
    episodes, chunks, pending = [], [], []
    total_frames = wins = 0

    def flush():
        name = f"data/chunk-{len(chunks):03d}.parquet"
        table = pa.concat_tables(pending)
        _write_atomically(root / name, lambda p: pq.write_table(table, p, compression="snappy"))
        chunks.append(name)
        pending.clear()

    bar = tqdm(total=len(jobs), desc="collecting", unit="ep", disable=not progress)
    for index, (task, ep_seed) in enumerate(jobs):
        if policy is not None:
            ep = policy.run(env, task, ep_seed, max_steps)
        elif expert == "reactive":
            ep = run_reactive_expert(env, task, ep_seed, max_steps=max_steps, perturbation=perturbation, speed_limit=environment.speed_limit)
        else:
            ep = run_expert(env, task, ep_seed, max_steps=max_steps)
        motions = labeler.label(ep.actions)
        pending.append(_frames_table(index, ep, motions, environment.object_position_names))
        episodes.append({"episode_index": index, "task": task, "seed": ep_seed, "length": len(ep.actions), "success": bool(ep.success), "chunk": len(chunks)})
        total_frames += len(ep.actions)
        wins += ep.success
        if len(pending) == chunk_episodes:
            flush()
        bar.set_postfix(success=f"{wins / (index + 1):.0%}", frames=total_frames, refresh=False)
        bar.update(1)
    bar.close()
    if pending:
        flush()
    env.close()

    info = {
        "format": FORMAT,
        "fps": environment.fps,
        "image_size": labeler.image_size,
        "image_encoding": "png",
        "action_names": environment.action_names,
        "state_names": environment.state_names,
        **({"object_position_names": environment.object_position_names} if environment.object_position_names else {}),
        "tasks": tasks,
        "total_episodes": len(episodes),
        "total_frames": total_frames,
        "chunks": chunks,
        "source": policy.describe(environment.experts[expert]) if policy is not None else environment.experts[expert] + _perturbation_note(perturbation),
        "labeler": labeler.description,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if policy is not None:
        # The expert labeled every state, so a failed rollout's steps teach too.
        info["keep_failed_episodes"] = True
    lines = "".join(json.dumps(e) + "\n" for e in episodes)
    _write_atomically(root / "meta" / "episodes.jsonl", lambda p: p.write_text(lines))
    _write_atomically(root / "meta" / "info.json", lambda p: p.write_text(json.dumps(info, indent=2) + "\n"))
    return info


# -- reading ----------------------------------------------------------------
@dataclass
class Dataset:
    root: Path
    info: dict
    episodes: list[dict]

    def table(self):
        """All steps as one pyarrow table (images still PNG bytes)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        return pa.concat_tables([pq.read_table(self.root / c) for c in self.info["chunks"]])

    def frames(self):
        """Each step as a dict with the image decoded to an HxWx3 uint8 array."""
        for row in self.table().to_pylist():
            row["image"] = decode_png(row["image"])
            row["state"] = np.array(row["state"], dtype=np.float32)
            row["action"] = np.array(row["action"], dtype=np.float32)
            yield row


def read(root: Path) -> Dataset:
    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path} is missing: not a dataset, or its collection was interrupted")
    info = json.loads(info_path.read_text())
    if info.get("format") != FORMAT:
        raise ValueError(f"{info_path}: format is {info.get('format')!r}, expected {FORMAT!r}")
    episodes = [json.loads(line) for line in (root / "meta" / "episodes.jsonl").read_text().splitlines() if line]
    return Dataset(root, info, episodes)


@friendly_errors
def main(argv=None) -> int:
    ap = parser("Record scripted-expert demonstrations as an rth-dataset/1 directory.")
    ap.add_argument("--out", type=Path, required=True, help="dataset directory (must be empty unless --overwrite)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes per task")
    add_env_args(ap, "a task (repeatable); default: all the environment's")
    ap.add_argument("--seed", type=int, default=0, help="episode k of each task uses seed + k")
    ap.add_argument("--chunk-episodes", type=int, default=50, help="episodes per Parquet file")
    ap.add_argument("--max-steps", type=int, help="steps at most per episode (default: the environment's limit, tabletop 80, Meta-World 500)")
    ap.add_argument("--server", help="label with this server's Label call (host:port) instead of `rth-models label`")
    ap.add_argument("--checkpoint", help="checkpoint directory for `rth-models label` (default: the committed tabletop one); its action space picks the environment")
    ap.add_argument("--overwrite", action="store_true", help="replace what --out holds")
    ap.add_argument("--expert", choices=sorted({x for e in ENVIRONMENTS.values() for x in e.experts}), help="which experts demonstrate (default: tabletop scripted, Meta-World its own policies, which are reactive; with --policy, the reactive expert labels)")
    ap.add_argument("--perturb-scale", type=float, default=0.0, help="reactive expert: noise on executed x/y/z moves, in speed limits")
    ap.add_argument("--perturb-prob", type=float, default=0.0, help="reactive expert: share of steps perturbed")
    ap.add_argument("--policy", help="DAgger: the served policy at this gRPC address (host:port) drives, and the reactive expert's action at each state it visits is recorded")
    ap.add_argument("--policy-mode", choices=sorted(MODES), help="with --policy: its querying mode (default: the checkpoint's)")
    ap.add_argument("--expert-share", type=float, default=0.0, help="with --policy: share of steps on which the expert's action is executed instead (DAgger's beta)")
    args = ap.parse_args(argv)
    try:
        perturbation = Perturbation(scale=args.perturb_scale, prob=args.perturb_prob)
    except ValueError as e:
        raise UsageError(f"--perturb-scale/--perturb-prob: {e}") from None
    if args.expert == "scripted" and perturbation != Perturbation():
        raise UsageError("--perturb-scale/--perturb-prob need --expert reactive: only it recovers from perturbed actions")
    if args.policy is None and (args.policy_mode is not None or args.expert_share != 0.0):
        raise UsageError("--policy-mode and --expert-share go with --policy")
    if args.policy is not None:
        if args.expert == "scripted" or perturbation != Perturbation():
            raise UsageError("--policy: the reactive expert labels the states the policy visits; drop --expert scripted and --perturb-*")
        if not 0.0 <= args.expert_share <= 1.0:
            raise UsageError(f"--expert-share must be within 0..1, got {args.expert_share}")
        args.expert = "reactive"
    if args.env == "metaworld" and not (args.checkpoint or args.server):
        raise UsageError(
            "--env metaworld: label with a Meta-World checkpoint (--checkpoint models/checkpoints/rth-metaworld-mt10 "
            "in a checkout, or --server of one); `rth-models init --action-space metaworld --out DIR` makes an "
            "untrained one, whose labeler is the same"
        )
    labeler = ServerLabeler(args.server) if args.server else CliLabeler(checkpoint=args.checkpoint)
    policy = None
    try:
        if args.policy is not None:
            policy = PolicyInTheLoop(RthClient(args.policy), args.policy_mode, args.expert_share)
        environment, tasks = resolve(labeler.action_names, args.env, args.tasks)
        if args.expert is not None and args.expert not in environment.experts:
            raise UsageError(f"--expert {args.expert}: {environment.title} has {sorted(environment.experts)}")
        info = collect(
            args.out,
            labeler,
            tasks,
            args.episodes,
            seed=args.seed,
            chunk_episodes=args.chunk_episodes,
            max_steps=args.max_steps,
            overwrite=args.overwrite,
            expert=args.expert,
            perturbation=perturbation,
            environment=environment,
            policy=policy,
        )
    finally:
        labeler.close()
        if policy is not None:
            policy.client.close()
    ds = read(args.out)
    wins = sum(e["success"] for e in ds.episodes)
    print(f"wrote {info['total_episodes']} episodes ({info['total_frames']} frames, {wins} successful) to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
