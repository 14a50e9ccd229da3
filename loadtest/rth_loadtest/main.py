"""`rth-loadtest`: K simulated robots (one process each, each its own session
running full MuJoCo episodes) against a running rth server on a loopback
address, for a bounded time, once per K. Writes report.json, report.png
(latency distribution and latency over time, one line per K) and report.md."""

from __future__ import annotations

import argparse
import ipaddress
import json
import multiprocessing as mp
import os
import platform
import queue
import sys
import time
from collections import Counter
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from rth_client.cli import add_mode_arg, add_server_args, connect, friendly_errors, parser, resolve_mode
from .robot import RobotConfig, run_robot

STEP_FIELDS = ["t_s", "client_ms", "queue_wait_ms", "model_ms", "batch_size"]
# A fleet keeps up when it reaches this share of its target rate (robots x Hz).
KEPT_UP_SHARE = 0.9


def is_loopback(target: str) -> bool:
    host = target.rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores of {cpu}, {platform.system()} {platform.release()}"


def run_fleet(k: int, base: RobotConfig, start_timeout_s: float = 120.0) -> dict:
    """Starts k robot processes together; returns their merged results."""
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    start = ctx.Event()
    procs, readies = [], []
    for i in range(k):
        ready = ctx.Event()
        cfg = RobotConfig(**{**base.__dict__, "index": i})
        p = ctx.Process(target=run_robot, args=(cfg, ready, start, results), daemon=True)
        p.start()
        procs.append(p)
        readies.append(ready)
    deadline = time.monotonic() + start_timeout_s
    for r in readies:
        r.wait(max(0.0, deadline - time.monotonic()))
    started = time.monotonic()
    start.set()
    collected = []
    # A robot finishes its last step at most one step timeout after its deadline.
    wait_until = started + base.duration_s + base.timeout_s + 30
    while len(collected) < k and time.monotonic() < wait_until:
        try:
            collected.append(results.get(timeout=1.0))
        except queue.Empty:
            if not any(p.is_alive() for p in procs) and results.empty():
                break
    wall = time.monotonic() - started
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.kill()
    errors = Counter()
    for r in collected:
        errors.update(r["errors"])
    if len(collected) < k:
        errors["robot_lost"] += k - len(collected)
    steps = sorted((s for r in collected for s in r["steps"]), key=lambda s: s[0])
    episodes = [e for r in collected for e in r["episodes"]]
    return {"robots": k, "wall_s": wall, "steps": steps, "episodes": episodes, "errors": dict(errors)}


def summarize(run: dict, hz: float = 0.0) -> dict:
    """The run's numbers; with `hz` > 0, also its target rate (robots x hz) and
    whether the robots kept up with it."""
    steps = np.array(run["steps"], dtype=np.float64).reshape(-1, len(STEP_FIELDS))

    def pct(col, ps):
        return {f"p{p}": float(np.percentile(steps[:, col], p)) for p in ps} if len(steps) else {}

    episodes = run["episodes"]
    batch = steps[:, 4].astype(int) if len(steps) else np.array([], dtype=int)
    rate = round(len(steps) / run["wall_s"], 2) if run["wall_s"] > 0 else 0.0
    target = run["robots"] * hz if hz > 0 else None
    return {
        "robots": run["robots"],
        "steps": int(len(steps)),
        "wall_s": round(run["wall_s"], 2),
        "steps_per_s": rate,
        "target_steps_per_s": target,
        "kept_up": None if target is None else rate >= KEPT_UP_SHARE * target,
        "client_latency_ms": {**pct(1, (50, 95, 99)), "mean": float(steps[:, 1].mean()) if len(steps) else None},
        "server_queue_wait_ms": {**pct(2, (50, 95)), "mean": float(steps[:, 2].mean()) if len(steps) else None},
        "server_model_ms": pct(3, (50, 95)),
        "batch_size": {
            "mean": float(batch.mean()) if len(batch) else None,
            "max": int(batch.max()) if len(batch) else None,
            "histogram": {str(b): int(n) for b, n in zip(*np.unique(batch, return_counts=True))},
        },
        "errors": run["errors"],
        "episodes": len(episodes),
        "success_rate": (sum(e["success"] for e in episodes) / len(episodes)) if episodes else None,
    }


def rate_cell(s: dict) -> str:
    if s.get("target_steps_per_s") is None:
        return f"{s['steps_per_s']:.1f}"
    share = 100 * s["steps_per_s"] / s["target_steps_per_s"]
    mark = "" if s["kept_up"] else " **fell behind**"
    return f"{s['steps_per_s']:.1f} of {s['target_steps_per_s']:g} ({share:.0f} %){mark}"


def verdict(summaries: list[dict]) -> str:
    """One line on whether every robot count kept its target rate."""
    behind = [s for s in summaries if s.get("kept_up") is False]
    if not any(s.get("target_steps_per_s") for s in summaries):
        return "No target rate (--hz 0): robots stepped as fast as the server answered."
    if not behind:
        return f"Every robot count reached at least {KEPT_UP_SHARE:.0%} of its target rate."
    parts = ", ".join(f"K={s['robots']} ({s['steps_per_s']:.1f} of {s['target_steps_per_s']:g} steps/s)" for s in behind)
    return f"**Overloaded**: the robots fell behind their control rate at {parts}; the latencies there include waiting for the server."


def table(summaries: list[dict]) -> str:
    rows = [
        "| robots | steps | steps/s (of target) | p50 ms | p95 ms | p99 ms | queue p50 ms | queue p95 ms | mean batch | max batch | errors | episodes | success |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|",
    ]
    def f(d, key):
        return f"{d[key]:.1f}" if d.get(key) is not None else "n/a"

    for s in summaries:
        lat, q, b = s["client_latency_ms"], s["server_queue_wait_ms"], s["batch_size"]
        errors = ", ".join(f"{k} {v}" for k, v in sorted(s["errors"].items())) or "none"
        success = "n/a" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f}%"
        rows.append(
            f"| {s['robots']} | {s['steps']} | {rate_cell(s)} | {f(lat, 'p50')} | {f(lat, 'p95')} | {f(lat, 'p99')} |"
            f" {f(q, 'p50')} | {f(q, 'p95')} | {f(b, 'mean')} | {b['max'] if b['max'] is not None else 'n/a'} | {errors} | {s['episodes']} | {success} |"
        )
    return "\n".join(rows)


def plot(runs: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (dist, over_time) = plt.subplots(1, 2, figsize=(12, 4.5))
    for run in runs:
        steps = np.array(run["steps"], dtype=np.float64).reshape(-1, len(STEP_FIELDS))
        if not len(steps):
            continue
        label = f"K={run['robots']}"
        lat = np.sort(steps[:, 1])
        dist.plot(lat, np.arange(1, len(lat) + 1) / len(lat), label=label)
        window = max(1, len(steps) // 50)
        smooth = np.convolve(steps[:, 1], np.ones(window) / window, mode="valid")
        over_time.plot(steps[window - 1 :, 0], smooth, label=label)
    dist.set(xlabel="client step latency (ms)", ylabel="fraction of steps", title="latency distribution (CDF)")
    dist.set_xscale("log")
    over_time.set(xlabel="time since start (s)", ylabel="client step latency (ms), moving mean", title="latency over time")
    for ax in (dist, over_time):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_robots(text: str) -> list[int]:
    try:
        ks = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--robots: expected a comma-separated list of counts, got {text!r}")
    if not ks or any(k < 1 or k > 64 for k in ks):
        raise argparse.ArgumentTypeError("--robots: each count must be in 1..64")
    return ks


@friendly_errors
def main(argv=None) -> int:
    from rth_client.environments import add_env_args, resolve
    from rth_client.run import add_overlap_args

    ap = parser(__doc__.split("\n\n")[0].replace("\n", " "))
    add_server_args(ap)  # --server (loopback only here), --token and the TLS files
    ap.add_argument("--robots", type=parse_robots, default=[1, 4, 16], help="robot counts to run, one after another")
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per robot count (1..600)")
    ap.add_argument("--episodes-per-robot", type=int, default=0, help="stop a robot after this many episodes (0 = run for --duration)")
    ap.add_argument("--max-steps", type=int, default=40, help="steps per episode")
    ap.add_argument("--hz", type=float, default=10.0, help="control rate; each action takes 1/hz s (0 = as fast as possible)")
    add_mode_arg(ap)
    add_overlap_args(ap, default=True)
    ap.add_argument("--honor-terminate", action="store_true", help="end episodes when the policy says terminate (off: a load test measures serving, and an untrained checkpoint says it at once)")
    add_env_args(ap, "a task to cycle through (repeatable; default: all the environment's)")
    ap.add_argument("--seed", type=int, default=0, help="episode seeds start here")
    ap.add_argument("--step-timeout", type=float, default=10.0, help="seconds before a step counts as DEADLINE_EXCEEDED")
    ap.add_argument("--out", type=Path, default=Path("loadtest/out"), help="directory for report.json, report.png, report.md")
    args = ap.parse_args(argv)
    if not is_loopback(args.server):
        ap.error(f"--server {args.server}: load tests target loopback addresses only")
    if not 1 <= args.duration <= 600:
        ap.error("--duration must be in 1..600 seconds")
    if args.max_steps < 1 or args.episodes_per_robot < 0:
        ap.error("--max-steps must be >= 1 and --episodes-per-robot >= 0")

    client = connect(args, timeout=args.step_timeout)
    info = client.model_info()
    client.close()
    resolve_mode(args, info)
    environment, tasks = resolve([d.name for d in info.action_space], args.env, args.tasks)
    trained = "trained" if info.trained else "UNTRAINED"
    base = RobotConfig(
        index=0, server=args.server, tasks=tasks, duration_s=args.duration,
        max_episodes=args.episodes_per_robot, max_steps=args.max_steps, hz=args.hz, mode=args.mode,
        overlap=args.overlap, forecast_state=args.forecast_state, honor_terminate=args.honor_terminate, seed=args.seed, timeout_s=args.step_timeout,
        token=args.token, tls=client.tls, env=environment.name,
    )
    # The report never holds the token; TLS shows as on or off.
    config = {k: v for k, v in base.__dict__.items() if k not in ("index", "token", "tls")}
    config["tls"] = client.tls is not None
    runs, summaries = [], []
    for k in args.robots:
        print(f"K={k}: {k} robot(s) for up to {args.duration:.0f} s ...", file=sys.stderr, flush=True)
        run = run_fleet(k, base)
        runs.append(run)
        summaries.append(summarize(run, args.hz))
        print(f"K={k}: {summaries[-1]['steps']} steps, {rate_cell(summaries[-1])} steps/s", file=sys.stderr, flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    overlap = ("on, state forecast" if args.forecast_state else "on") if args.overlap else "off"
    title = (
        f"rth-loadtest vs {args.server}: checkpoint {info.name} ({trained}), mode {args.mode}, "
        f"{args.hz:g} Hz, overlap {overlap}; {machine()}"
    )
    report = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
        "server": args.server,
        "checkpoint": {"name": info.name, "trained": info.trained},
        "config": config,
        "results": summaries,
        "steps": {str(r["robots"]): {"fields": STEP_FIELDS, "rows": r["steps"]} for r in runs},
    }
    (args.out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    plot(runs, args.out / "report.png", title)
    md = f"{title}\n\n{table(summaries)}\n\n{verdict(summaries)}\n"
    (args.out / "report.md").write_text(md)
    print(md)
    print(f"wrote {args.out / 'report.json'}, {args.out / 'report.png'}, {args.out / 'report.md'}", file=sys.stderr)
    return 0 if not any(s["errors"] for s in summaries) else 1


if __name__ == "__main__":
    sys.exit(main())
