"""`rth-eval`: closed-loop success rates of the served policy, the way the RT-H
paper reports them, through a running rth server.

For each task, `--episodes` seeded episodes (seed, seed + 1, ...) run in the
MuJoCo tabletop with the server's policy in control, as fast as the server
answers: in lockstep (each action is computed from the frame it is applied to),
or with `--overlap` as `rth-run` and a pipelined robot run (the next frame is
sent while the current action executes, so each action is applied one control
period after the frame it was computed from). Overlapped, the state sent with a
frame is the one the executing action commands (`--no-forecast-state`: the
frame's own), as a robot's controller knows its commanded pose.
The policy ends an episode by emitting terminate (honoured) or runs out of
`--max-steps`; success is the simulator's check at the end. The report has the
success rate with a 95 % Wilson interval, mean steps of the successful
episodes, and the p50/p99 step latency seen by the client.

Besides success, each episode records its *reach*: the closest the fingertips
came to the task's object (the cube to pick, push or carry, the cylinder to
knock), in cm. A policy that fails with a small reach got there and fumbled;
one with a large reach never found the object. The table reports the median.

`--operator scripted` adds a simulated operator (`rth_client.operator`) that
watches each session and corrects it in language through the correction API
when the policy's motion disagrees with the scripted expert's: the paper's
"RT-H + human intervention" setting (`--operator teleop` drives the robot with
the expert's actions instead). The report then counts interventions (times the
operator took over); the JSON also has correction calls and corrected steps
per episode, and each episode's outcome is reported to the server.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
import os
import sys
import time
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np

from .cli import add_mode_arg, add_server_args, connect, friendly_errors, parser, resolve_mode
from .operator import make_operator
from .run import add_operator_args, add_overlap_args, check_operator_args, run_episode
from .environments import add_env_args, resolve


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a binomial proportion."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


class ReachTracker:
    """The closest the fingertips come to the env's task object, in metres, over
    the states it is shown (call it after every step)."""

    def __init__(self, env):
        self.env = env
        self.closest = math.inf

    def __call__(self, *_):
        self.closest = min(self.closest, self.env.reach_distance())


def summarize(task: str, reports, reach_cm=None) -> dict:
    wins = [r for r in reports if r.success]
    operated = [r for r in reports if r.interventions is not None]
    lo, hi = wilson_interval(len(wins), len(reports))
    ms = [m for r in reports for m in r.client_ms]
    return {
        "task": task,
        "episodes": len(reports),
        "successes": len(wins),
        "success_rate": len(wins) / len(reports) if reports else 0.0,
        "wilson95": [lo, hi],
        "mean_steps_to_success": float(np.mean([r.steps for r in wins])) if wins else None,
        "terminated": sum(r.terminated for r in reports),
        "latency_p50_ms": float(np.percentile(ms, 50)) if ms else None,
        "latency_p99_ms": float(np.percentile(ms, 99)) if ms else None,
        "steps": len(ms),
        "interventions_per_episode": float(np.mean([r.interventions for r in operated])) if operated else None,
        "corrected_steps_per_episode": float(np.mean([r.corrected_steps for r in operated])) if operated else None,
        "reach_cm_median": float(np.median(reach_cm)) if reach_cm else None,
    }


def markdown(label: str, rows: list[dict]) -> str:
    corrected = any(r["interventions_per_episode"] is not None for r in rows)
    extra = " interventions per episode |" if corrected else ""
    lines = [
        f"| {label}: task | success | 95 % Wilson | mean steps to success | terminated | reach cm (median) | p50 ms | p99 ms |{extra}",
        "|---|---:|---|---:|---:|---:|---:|---:|" + ("---:|" if corrected else ""),
    ]
    for r in rows:
        steps = f"{r['mean_steps_to_success']:.1f}" if r["mean_steps_to_success"] is not None else "–"
        reach = f"{r['reach_cm_median']:.1f}" if r.get("reach_cm_median") is not None else "–"
        line = (
            f"| {r['task']} | {r['successes']}/{r['episodes']} ({100 * r['success_rate']:.0f} %) |"
            f" {100 * r['wilson95'][0]:.0f}–{100 * r['wilson95'][1]:.0f} % | {steps} | {r['terminated']} | {reach} |"
            f" {r['latency_p50_ms']:.1f} | {r['latency_p99_ms']:.1f} |"
        )
        if corrected:
            line += f" {r['interventions_per_episode']:.1f} |"
        lines.append(line)
    total = sum(r["successes"] for r in rows)
    n = sum(r["episodes"] for r in rows)
    mean = float(np.mean([r["success_rate"] for r in rows])) if rows else 0.0
    lines.append(f"| **mean over tasks** | {total}/{n} ({100 * mean:.0f} %) | | | | | | |" + (" |" if corrected else ""))
    return "\n".join(lines)


def write_report(path, report: dict) -> None:
    """Writes an `rth-eval` report as JSON, gzip-compressed when `path` ends in `.gz`
    (per-episode reports are large; the repository keeps them compressed)."""
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "wt") as f:
        json.dump(report, f, indent=1)


def read_report(path) -> dict:
    """Reads what `write_report` wrote, `.json` or `.json.gz`."""
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "rt") as f:
        return json.load(f)


# What must be equal for two reports to be parts of one evaluation.
SAME_RUN_KEYS = ("label", "checkpoint", "trained", "environment", "mode", "overlap", "forecast_state")


def merge_reports(reports: list[dict]) -> dict:
    """One report from the reports of one evaluation run in parts on disjoint
    seeds (seeds 0-19 one day, 20-49 the next): the episodes of all, and each
    task's summary computed anew from them. Refuses parts of different runs
    (checkpoint, mode, label, ...) and an episode (task, seed) in two parts;
    episodes are deterministic in lockstep, so a part rerun is a duplicate."""
    if not reports:
        raise ValueError("no reports to merge")
    if len(reports) == 1:
        return reports[0]
    for key in SAME_RUN_KEYS:
        values = {json.dumps(r.get(key)) for r in reports}
        if len(values) > 1:
            raise ValueError(f"the reports are not parts of one run: their {key!r} differ ({', '.join(sorted(values))})")
    episodes, seen = [], set()
    for r in reports:
        for e in r["episodes"]:
            key = (e["task"], e["seed"])
            if key in seen:
                raise ValueError(f"task {e['task']!r} seed {e['seed']} is in more than one report")
            seen.add(key)
            episodes.append(e)
    tasks = list(dict.fromkeys(row["task"] for r in reports for row in r["summary"]))
    rows = []
    for task in tasks:
        mine = sorted((e for e in episodes if e["task"] == task), key=lambda e: e["seed"])
        reaches = [e.get("reach_cm") for e in mine]
        rows.append(summarize(task, [SimpleNamespace(**e) for e in mine], None if None in reaches else reaches))
    return {**reports[0], "seed": min(r["seed"] for r in reports), "summary": rows, "episodes": episodes}


@friendly_errors
def main(argv=None) -> int:
    ap = parser("Closed-loop success rates of the served policy on the simulator's tasks.")
    add_server_args(ap)
    add_mode_arg(ap)
    add_env_args(ap, "a task (repeatable); default: all the environment's")
    ap.add_argument("--episodes", type=int, default=50, help="episodes per task")
    ap.add_argument("--seed", type=int, default=0, help="episode k of each task uses seed + k (training data uses seeds from 10000)")
    ap.add_argument("--max-steps", type=int, help="steps at most per episode (default: the environment's limit, tabletop 80, Meta-World 500)")
    add_overlap_args(ap, default=False)
    add_operator_args(ap)
    ap.add_argument("--label", help="name of this run in the table (default: the checkpoint and mode)")
    ap.add_argument("--json", help="write the summary and every episode here (gzip-compressed if it ends in .gz)")
    args = ap.parse_args(argv)
    if args.episodes < 1 or (args.max_steps is not None and args.max_steps < 1):
        ap.error("--episodes and --max-steps must be at least 1")
    check_operator_args(ap, args)
    if args.overlap and args.operator != "none":
        ap.error("--overlap cannot go with --operator: the operator judges each step on the scene it was answered for, so operated episodes run in lockstep")

    client = connect(args)
    info = client.model_info()
    resolve_mode(args, info)
    environment, tasks = resolve([d.name for d in info.action_space], args.env, args.tasks)
    max_steps = args.max_steps or environment.max_steps
    operated = args.operator != "none"
    if not info.trained:
        print(f"note: checkpoint {info.name} is UNTRAINED; expect every episode to fail", file=sys.stderr)
    env = environment.make(info.image_size)
    forecast = args.overlap and args.forecast_state and env.commands_state
    overlapped = f", overlapped{', state forecast' if forecast else ''}" if args.overlap else ""
    label = args.label or f"{info.name} ({args.mode}{overlapped}{f', {args.operator} operator' if operated else ''})"
    rows, episodes = [], []
    started = time.perf_counter()
    for task in tasks:
        reports, reaches = [], []
        for k in range(args.episodes):
            session = f"rth-eval-{args.mode}-{args.operator}-{os.getpid()}"
            operator = make_operator(args.operator, client, session, args.mode, args.patience, args.expire_steps)
            reach = ReachTracker(env)
            try:
                r = run_episode(
                    client, env, task, args.seed + k, session, f"eval-{environment.tasks[task]}-{args.seed + k}-{time.time_ns()}",
                    mode=args.mode, max_steps=max_steps, hz=0.0, overlap=args.overlap, forecast_state=forecast, honor_terminate=True,
                    on_step=lambda frame, result, reach=reach: reach(), operator=operator,
                )
            finally:
                if operator:
                    operator.close()
            reach()  # the state the last action left
            reports.append(r)
            reaches.append(100 * reach.closest)
            episode = asdict(r)
            episode["reach_cm"] = 100 * reach.closest
            episodes.append(episode)
        row = summarize(task, reports, reaches)
        rows.append(row)
        print(f"{task!r}: {row['successes']}/{row['episodes']} succeeded ({time.perf_counter() - started:.0f} s so far)", flush=True)
    env.close()
    client.close()
    print()
    print(markdown(label, rows))
    if args.json:
        write_report(args.json, {"label": label, "checkpoint": info.name, "trained": info.trained, "environment": environment.name, "mode": args.mode, "overlap": args.overlap, "forecast_state": forecast, "seed": args.seed, "summary": rows, "episodes": episodes})
    return 0


if __name__ == "__main__":
    sys.exit(main())
