"""`rth-run`: simulator episodes against a running rth server.

Each episode is one streaming session. With `--overlap` (the default) the frame
seen when an action starts executing is sent at once, so the server computes
the next action while the robot executes this one: the control loop runs at
max(latency, 1/hz) per step instead of latency + 1/hz, and each action is
computed from a frame one control period old. The state sent with that frame
is the one the executing action commands (`--no-forecast-state`: the frame's
own), so only the picture is old. `--no-overlap` waits for each action before
sending the next frame (lockstep).

`--operator scripted` adds the scripted operator (`rth_client.operator`): it
corrects the policy in language when its motion disagrees with the scripted
expert's, through the real correction API, so the server records the corrected
steps. `--operator teleop` (for a flat policy, the IWR baseline) drives the
robot with the expert's actions instead while it intervenes, and the server
records those. With an operator, every episode's outcome is reported to the
server (`EndEpisode`) and recorded beside its corrections, and steps run in
lockstep (the operator judges each step on the scene it was answered for).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .cli import add_mode_arg, add_server_args, connect, friendly_errors, parser, resolve_mode
from .client import RthClient
from .operator import OPERATORS, make_operator
from .session import StreamingSession
from .environments import ENVIRONMENTS, resolve


@dataclass
class EpisodeReport:
    task: str
    seed: int
    success: bool
    steps: int
    terminated: bool
    wall_s: float
    client_ms: list[float] = field(default_factory=list)
    queue_wait_ms: list[float] = field(default_factory=list)
    batch_sizes: list[int] = field(default_factory=list)
    motions: list[str] = field(default_factory=list)
    # Set when an operator took part: times it took over, corrections it
    # sent, and steps it steered.
    interventions: int | None = None
    corrections: int | None = None
    corrected_steps: int | None = None

    @property
    def control_hz(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else 0.0

    def summary(self) -> str:
        lat = np.percentile(self.client_ms, [50, 95]) if self.client_ms else [float("nan")] * 2
        queue = float(np.mean(self.queue_wait_ms)) if self.queue_wait_ms else float("nan")
        return (
            f"seed {self.seed}: {'success' if self.success else 'failure'}, {self.steps} steps"
            f"{' (terminated)' if self.terminated else ''}, latency p50 {lat[0]:.1f} ms p95 {lat[1]:.1f} ms,"
            f" queue {queue:.1f} ms, {self.control_hz:.1f} steps/s"
            + (f", {self.interventions} interventions ({self.corrected_steps} steps steered)" if self.interventions is not None else "")
        )


def run_episode(
    client: RthClient,
    env,
    task: str,
    seed: int,
    session_id: str,
    episode_id: str,
    mode: str | None = None,
    max_steps: int = 60,
    hz: float = 0.0,
    overlap: bool = True,
    honor_terminate: bool = True,
    on_step=None,
    deadline: float | None = None,
    operator=None,
    forecast_state: bool = True,
) -> EpisodeReport:
    """One episode; `hz` > 0 makes each action take 1/hz s of wall clock, as on a robot.
    `on_step(frame, result)` sees each frame with the step whose action is applied to it.
    The episode also ends at `deadline` (a time.perf_counter() value), and on a
    simulator whose `ends_on_success` is set (Meta-World), at its first success.
    `operator` (from `rth_client.operator`) reviews every step; the episode then
    runs in lockstep and its outcome is reported to the server at the end.
    With `forecast_state`, an overlapped frame goes with the state the executing
    action commands (`env.proprio_after`) where the simulator knows it
    (`env.commands_state`): the frame is a period old, the state is not."""
    frame = env.reset(task, seed)
    report = EpisodeReport(task, seed, False, 0, False, 0.0)
    overlap = overlap and operator is None
    forecast_state = forecast_state and env.commands_state
    steered = 0
    start = time.perf_counter()
    with StreamingSession(client, session_id, task, episode_id=episode_id, mode=mode) as session:
        operator_action = operator.action_for(env) if operator else None
        pending = session.submit(frame, env.proprio(), operator_action)
        for _ in range(max_steps):
            result = pending.result(client.timeout)
            report.client_ms.append(result.client_ms)
            report.queue_wait_ms.append(result.timings["queue_wait_ms"])
            report.batch_sizes.extend(result.timings["batch_sizes"])
            report.motions.append(result.motion_used)
            report.steps += 1
            if on_step is not None:
                on_step(frame, result)
            action = result.action if operator_action is None else operator_action
            steered += int(result.correction_active or operator_action is not None)
            if operator is not None and not operator.judges_next_scene:
                operator.review(env, result)
            more = report.steps < max_steps
            if overlap and more:
                state = env.proprio_after(action) if forecast_state else env.proprio()
                pending = session.submit(frame, state)
            executing = time.perf_counter()
            frame = env.step(action)
            if hz > 0:
                time.sleep(max(0.0, executing + 1 / hz - time.perf_counter()))
            if honor_terminate and action[0] >= 0.5:
                report.terminated = True
                break
            if env.ends_on_success and env.success():
                break
            if deadline is not None and time.perf_counter() >= deadline:
                break
            if operator is not None and operator.judges_next_scene:
                operator.review(env, result)
            if not more:
                break
            if not overlap:
                operator_action = operator.action_for(env) if operator else None
                pending = session.submit(frame, env.proprio(), operator_action)
    report.wall_s = time.perf_counter() - start
    report.success = bool(env.success())
    if operator is not None:
        client.end_episode(session_id, report.success, episode_id)
        report.interventions, report.corrections, report.corrected_steps = operator.interventions, operator.corrections, steered
    return report


# rth-run's tabletop episodes are shorter than rth-eval's limit, as they always were.
RUN_MAX_STEPS = {"tabletop": 60}


def caption_lines(text: str, width_of, max_width: float) -> list[str]:
    """`text` broken at spaces into lines no wider than `max_width` (a word wider
    than that gets a line of its own)."""
    lines: list[str] = []
    for word in text.split():
        if lines and width_of(f"{lines[-1]} {word}") <= max_width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


class GifRecorder:
    """Front-camera frames, upscaled, with the motion in use written on them.

    At most 10 frames a second (browsers slow frame delays under 20 ms down to
    100 ms, and a 500-step episode must stay small): at a higher control rate it
    keeps every n-th step and always the last one, and plays them at the rate the
    robot ran."""

    MAX_GIF_FPS = 10

    def __init__(self, control_hz: float, size: int = 256):
        self.size = size
        self.every = max(1, math.ceil(control_hz / self.MAX_GIF_FPS))
        self.frame_ms = int(1000 * self.every / control_hz)
        self.frames = []
        self.steps = 0
        self.last_skipped = None  # (frame, result) of the latest step not kept

    def __call__(self, frame, result):
        if self.steps % self.every == 0:
            self.frames.append(self.caption(frame, result))
            self.last_skipped = None
        else:
            self.last_skipped = (frame.copy(), result)
        self.steps += 1

    def caption(self, frame, result):
        from PIL import Image, ImageDraw, ImageFont

        img = Image.fromarray(frame).resize((self.size, self.size), Image.NEAREST)
        draw = ImageDraw.Draw(img)
        font = ImageFont.load_default(size=max(12, self.size // 18))
        line_h = font.size + 3
        caption = caption_lines(f"{result.step_index}: {result.motion_used}", lambda t: draw.textlength(t, font=font), self.size - 8)
        if result.correction_active:
            caption.append("(operator correction)")
        top = self.size - line_h * len(caption) - 4
        draw.rectangle([0, top, self.size, self.size], fill=(0, 0, 0))
        for i, line in enumerate(caption):
            colour = (255, 200, 0) if result.correction_active and i == len(caption) - 1 else (255, 255, 255)
            draw.text((4, top + 2 + i * line_h), line, fill=colour, font=font)
        return img

    def save(self, path):
        frames = self.frames + ([self.caption(*self.last_skipped)] if self.last_skipped else [])
        if not frames:
            raise ValueError("no frames to save")
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=self.frame_ms, loop=0)


def add_operator_args(ap):
    ap.add_argument("--operator", choices=OPERATORS, default="none", help="scripted: correct the policy in language when it disagrees with the expert; teleop: drive the robot with the expert's actions then (IWR data)")
    ap.add_argument("--patience", type=int, default=2, help="operator: disagreeing steps in a row before it takes over")
    ap.add_argument("--expire-steps", type=int, default=3, help="operator: each correction expires after this many steps unless re-sent")


def check_operator_args(ap, args):
    if args.patience < 1 or args.expire_steps < 1:
        ap.error("--patience and --expire-steps must be at least 1")
    if args.operator == "scripted" and args.mode == "flat":
        ap.error("--operator scripted corrects motions, which a flat policy has none of; use --operator teleop")


def add_overlap_args(ap, default: bool) -> None:
    """--overlap and --forecast-state, as rth-run and rth-eval take them."""
    ap.add_argument("--overlap", action=argparse.BooleanOptionalAction, default=default, help="send the next frame while the action executes, as a pipelined robot does (not with --operator)")
    ap.add_argument("--forecast-state", action=argparse.BooleanOptionalAction, default=True, help="with --overlap, send with each frame the state the executing action commands, not the older one the frame shows (tabletop; Meta-World's state is measured, so it sends the frame's)")


@friendly_errors
def main(argv=None) -> int:
    ap = parser("Run simulator episodes against a running rth server.")
    add_server_args(ap)
    ap.add_argument("--env", choices=sorted(ENVIRONMENTS), help="the simulator (default: the one whose action space the checkpoint has)")
    ap.add_argument("--task", help="the task to run (default: tabletop 'pick the red cube', Meta-World 'reach the goal')")
    ap.add_argument("--episodes", type=int, default=3, help="episodes to run")
    ap.add_argument("--seed", type=int, default=0, help="episode k uses seed + k")
    add_mode_arg(ap)
    ap.add_argument("--max-steps", type=int, help="steps at most per episode (default: tabletop 60, Meta-World 500)")
    ap.add_argument("--hz", type=float, default=10.0, help="control rate each action takes in wall clock; 0 = as fast as possible")
    add_overlap_args(ap, default=True)
    ap.add_argument("--ignore-terminate", action="store_true", help="run --max-steps steps even when the policy says terminate")
    ap.add_argument("--session-id", default="rth-run", help="the session (robot) id; `rth-console --session` attaches to it")
    ap.add_argument("--gif", help="save a GIF per episode: PATH with {episode} in it, e.g. out/ep{episode}.gif")
    ap.add_argument("--gif-size", type=int, default=256, help="the GIF's width and height in pixels")
    add_operator_args(ap)
    ap.add_argument("--json", help="write the per-episode reports here")
    args = ap.parse_args(argv)
    if args.episodes < 1 or (args.max_steps is not None and args.max_steps < 1):
        ap.error("--episodes and --max-steps must be at least 1")
    check_operator_args(ap, args)
    if args.gif_size < 64:
        ap.error("--gif-size must be at least 64")
    if args.gif and "{episode}" not in args.gif and args.episodes > 1:
        ap.error("--gif needs {episode} in the path when --episodes > 1")

    client = connect(args)
    info = client.model_info()
    resolve_mode(args, info)
    if not info.trained:
        print(f"note: checkpoint {info.name} is UNTRAINED; its actions are meaningless and episodes will fail", file=sys.stderr)
    environment, tasks = resolve([d.name for d in info.action_space], args.env, [args.task] if args.task else None)
    task = tasks[0]
    max_steps = args.max_steps or RUN_MAX_STEPS.get(environment.name, environment.max_steps)
    env = environment.make(info.image_size)
    reports = []
    for k in range(args.episodes):
        gif = GifRecorder(args.hz or environment.fps, args.gif_size) if args.gif else None
        operator = make_operator(args.operator, client, args.session_id, args.mode, args.patience, args.expire_steps)
        try:
            r = run_episode(
                client, env, task, args.seed + k, args.session_id, f"{args.session_id}-{environment.tasks[task]}-{args.seed + k}-{time.time_ns()}",
                mode=args.mode, max_steps=max_steps, hz=args.hz, overlap=args.overlap, forecast_state=args.forecast_state,
                honor_terminate=not args.ignore_terminate, on_step=gif, operator=operator,
            )
        finally:
            if operator is not None:
                operator.close()
        print(f"episode {k} {r.summary()}", flush=True)
        if gif:
            path = args.gif.format(episode=k)
            gif.save(path)
            print(f"  saved {path}")
        reports.append(r)
    env.close()
    client.close()
    wins = sum(r.success for r in reports)
    all_ms = [m for r in reports for m in r.client_ms]
    print(f"{task!r}: {wins}/{len(reports)} succeeded; latency p50 {np.percentile(all_ms, 50):.1f} ms, p95 {np.percentile(all_ms, 95):.1f} ms over {len(all_ms)} steps")
    if args.json:
        with open(args.json, "w") as f:
            json.dump([asdict(r) for r in reports], f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
