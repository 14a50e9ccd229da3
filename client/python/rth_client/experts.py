"""Scripted experts: one waypoint controller per task, producing the same
8-dimensional delta actions a policy would. `rth-sim-experts` measures their
success rates over random initial states.

The experts never wait a fixed number of steps: a policy that sees only the
current frame cannot count, so a demonstration that holds still for k steps
and then moves teaches it to hold still forever. Every action is a function
of what the scene shows (waits last until the scene changes)."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from .cli import friendly_errors, parser
from .sim import ACTION_HIGH, TASKS, TabletopEnv

# Gripper actions are rates: CLOSE/OPEN move the fingers, HOLD keeps them.
OPEN, HOLD, CLOSE = -1.0, 0.0, 1.0
# Hand heights: the finger pads' centers sit 0.04 m below the hand.
GRASP_Z = 0.062
PUSH_Z = 0.07
KNOCK_Z = 0.11


def even_step(delta: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """The next step of the way `delta`, split into equal steps within `limit`.
    Clipping instead would end on a sliver of a step that the labeler calls
    "stop", and a policy trained on that learns to stop in mid-task."""
    n = max(1, int(np.ceil(np.max(np.abs(delta) / limit) - 1e-9)))
    return delta / n


def _toward(env: TabletopEnv, target, grip: float = HOLD, tol: float = 0.004, speed: float = 1.0):
    """Actions that move the hand to `target` at `speed` times the speed limit, then stop."""
    limit = speed * ACTION_HIGH[1:4]
    while True:
        delta = np.asarray(target) - env.hand_pos
        if np.linalg.norm(delta) <= tol:
            return
        yield np.array([0, *even_step(delta, limit), 0, 0, 0, grip])


def _hold(grip: float, n: int):
    for _ in range(n):
        yield np.array([0, 0, 0, 0, 0, 0, 0, grip])


def _pick_and_carry(env: TabletopEnv, name: str, dest_xy=None, lift: float = 0.15):
    p = env.object_pos(name)
    yield from _toward(env, [p[0], p[1], 0.12])
    yield from _toward(env, [p[0], p[1], GRASP_Z])
    yield from _hold(CLOSE, 2)
    yield from _toward(env, [p[0], p[1], lift])
    if dest_xy is not None:
        yield from _toward(env, [dest_xy[0], dest_xy[1], lift])
        yield from _toward(env, [dest_xy[0], dest_xy[1], GRASP_Z + 0.01])
        yield from _hold(OPEN, 2)
        yield from _toward(env, [dest_xy[0], dest_xy[1], 0.15])


def _push_left(env: TabletopEnv, target: float = 0.11):
    """Closed-loop pushing: strokes from the cube's right side until it has
    moved `target` to the left."""
    start = env.start["red_cube"]
    yield from _hold(CLOSE, 2)  # closed fingers make a flat pusher
    for _ in range(3):
        p = env.object_pos("red_cube")
        if p[1] - start[1] >= target:
            return
        yield from _toward(env, [p[0], p[1] - 0.06, 0.12])
        yield from _toward(env, [p[0], p[1] - 0.06, PUSH_Z])
        # Slowly, so the cube slides with the fingers instead of flying off.
        yield from _toward(env, [p[0], start[1] + target + 0.025, PUSH_Z], speed=0.3)
        yield from _toward(env, [p[0], start[1] + target + 0.025, 0.12])


def _knock(env: TabletopEnv):
    p = env.object_pos("blue_cylinder")
    yield from _hold(CLOSE, 2)
    yield from _toward(env, [p[0] - 0.07, p[1], 0.15])
    yield from _toward(env, [p[0] - 0.07, p[1], KNOCK_Z])
    yield from _toward(env, [p[0] + 0.08, p[1], KNOCK_Z])
    for _ in range(10):  # until the cylinder is seen to be down
        if env.object_up("blue_cylinder")[2] < 0.5:
            return
        yield np.array([0, 0, 0, 0, 0, 0, 0, HOLD])


def expert_actions(env: TabletopEnv):
    """The expert's actions for the env's current task, ending with terminate."""
    kind = TASKS[env.task]
    if kind == "pick":
        yield from _pick_and_carry(env, "red_cube")
    elif kind == "place":
        yield from _pick_and_carry(env, "red_cube", dest_xy=[0.15, -0.15])
    elif kind == "near":
        b = env.object_pos("blue_cube")
        g = env.object_pos("green_cube")
        away = (g[:2] - b[:2]) / max(np.linalg.norm(g[:2] - b[:2]), 1e-6)
        yield from _pick_and_carry(env, "green_cube", dest_xy=b[:2] + 0.06 * away)
    elif kind == "push_left":
        yield from _push_left(env)
    elif kind == "knock":
        yield from _knock(env)
    yield np.array([1, 0, 0, 0, 0, 0, 0, HOLD])


@dataclass
class ExpertEpisode:
    """frames[t] and states[t] are what the robot saw before actions[t]; frames has
    one more. objects[t], where the simulator has `object_positions()`, is where
    the objects were at frame t (empty otherwise)."""

    task: str
    seed: int
    success: bool
    actions: list[np.ndarray]
    frames: list[np.ndarray]
    states: list[np.ndarray]
    objects: list[np.ndarray] = field(default_factory=list)

    def observe(self, env) -> np.ndarray:
        """Records the robot state and the objects' positions before the next
        action; returns the state."""
        state = env.proprio()
        self.states.append(state)
        if hasattr(env, "object_positions"):
            self.objects.append(env.object_positions())
        return state


def run_expert(env: TabletopEnv, task: str, seed: int, max_steps: int = 80) -> ExpertEpisode:
    """Runs one episode of the task's scripted expert."""
    ep = ExpertEpisode(task, seed, False, [], [env.reset(task, seed)], [])
    for a in expert_actions(env):
        ep.observe(env)
        ep.actions.append(a)
        ep.frames.append(env.step(a))
        if a[0] >= 0.5 or len(ep.actions) >= max_steps:
            break
    ep.success = env.success()
    return ep


@friendly_errors
def main(argv=None) -> int:
    ap = parser("Measure the scripted experts' success rates.")
    ap.add_argument("--episodes", type=int, default=50, help="episodes per task")
    ap.add_argument("--seed", type=int, default=0, help="episode k uses seed + k")
    args = ap.parse_args(argv)
    env = TabletopEnv()
    print("| task | episodes | success |\n|---|---:|---:|")
    for task in TASKS:
        wins = sum(run_expert(env, task, args.seed + i).success for i in range(args.episodes))
        print(f"| {task} | {args.episodes} | {100 * wins / args.episodes:.0f}% |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())


# -- reactive experts -----------------------------------------------------------
# The same strategies as the scripted experts above, as functions of the current
# state: what the expert would do now, from wherever the robot is. A scripted
# operator uses them to judge a policy's motion mid-episode, and `rth-collect
# --expert reactive` demonstrates with them.
#
# Their tolerances are what the physics allows, not what a script can hit: the
# fingers grasp a cube up to 22 mm off its centre, so the expert starts down when
# within ALIGN of the spot and corrects x/y on the way down; it goes back up only
# when it is more than 2 * ALIGN off. A policy that sees a 96-pixel frame cannot
# place the hand to the millimetre, and a 6 mm rule made it bob up and down.
TOL = 0.004
ALIGN = 0.012
# A policy's gripper actions are action-bin centres, half a bin off the expert's
# -1 / 0 / +1, so a grip it holds creeps by about 0.004 a step. The expert takes a
# grip within GRIP_TOL of an end as at that end: otherwise, judging a policy's
# states, it would stop to "open gripper" or "close gripper" at every step. The
# expert's own grips are exactly -1, 0 and +1, so its demonstrations are the same.
GRIP_TOL = 0.05


def _open(env: TabletopEnv) -> bool:
    return env.grip <= -1 + GRIP_TOL


def _closed(env: TabletopEnv) -> bool:
    return env.grip >= 1 - GRIP_TOL


def _move(env: TabletopEnv, target, grip: float = HOLD, speed: float = 1.0) -> np.ndarray:
    limit = speed * ACTION_HIGH[1:4]
    step = even_step(np.asarray(target, dtype=np.float64) - env.hand_pos, limit)
    return np.array([0, *step, 0, 0, 0, grip])


def _terminate() -> np.ndarray:
    return np.array([1, 0, 0, 0, 0, 0, 0, HOLD])


def _grip_only(grip: float) -> np.ndarray:
    return np.array([0, 0, 0, 0, 0, 0, 0, grip])


def _holding(env: TabletopEnv, name: str) -> bool:
    between_fingers = env.gripper_pos() - [0, 0, 0.04]
    return env.grip > 0.5 and bool(np.linalg.norm(env.object_pos(name) - between_fingers) < 0.03)


def _descend_onto(env: TabletopEnv, xy, above: float, low: float, grip: float = HOLD):
    """The move that brings the hand down onto `xy` from height `above` to `low`,
    or None once it is there. High up it first lines up within ALIGN; on the way
    down it keeps correcting x/y, unless it is off by more than 2 * ALIGN."""
    hand = env.hand_pos
    off = float(np.linalg.norm(hand[:2] - xy))
    if hand[2] <= low + TOL and off <= ALIGN:
        return None
    high = hand[2] >= above - TOL
    if (high and off <= ALIGN) or (not high and off <= 2 * ALIGN):
        return _move(env, [xy[0], xy[1], low], grip=grip)
    if high:
        return _move(env, [xy[0], xy[1], above], grip=grip)
    return _move(env, [hand[0], hand[1], above], grip=grip)


def _reactive_pick_and_carry(env: TabletopEnv, name: str, dest_xy=None) -> np.ndarray:
    p = env.object_pos(name)
    hand = env.hand_pos
    if _holding(env, name):
        if dest_xy is None:
            return _terminate() if hand[2] >= 0.15 - TOL else _move(env, [hand[0], hand[1], 0.15])
        move = _descend_onto(env, dest_xy, above=0.15, low=GRASP_Z + 0.01)
        return _grip_only(OPEN) if move is None else move
    if dest_xy is not None and np.linalg.norm(p[:2] - dest_xy) < 0.03 and p[2] < 0.05:
        # Released at the destination: open fully, back off upward, stop.
        if not _open(env):
            return _grip_only(OPEN)
        return _terminate() if hand[2] >= 0.15 - TOL else _move(env, [hand[0], hand[1], 0.15])
    if _closed(env) and hand[2] < 0.12 - TOL:
        return _move(env, [hand[0], hand[1], 0.12], grip=OPEN)  # closed on nothing: back up, reopen
    grip = HOLD if _open(env) else OPEN
    move = _descend_onto(env, p[:2], above=0.12, low=GRASP_Z, grip=grip)
    return _grip_only(CLOSE) if move is None else move


def _reactive_push_left(env: TabletopEnv, target: float = 0.11) -> np.ndarray:
    start = env.start["red_cube"]
    p = env.object_pos("red_cube")
    hand = env.hand_pos
    if p[1] - start[1] >= target:
        return _terminate() if hand[2] >= 0.12 - TOL else _move(env, [hand[0], hand[1], 0.12])
    if not _closed(env):
        return _grip_only(CLOSE)
    if hand[2] < 0.09 and abs(hand[0] - p[0]) < ALIGN and p[1] - 0.08 < hand[1] < p[1]:
        return _move(env, [p[0], start[1] + target + 0.025, PUSH_Z], speed=0.3)
    if hand[2] < 0.12 - TOL and np.linalg.norm(hand[:2] - p[:2]) < 0.045:
        return _move(env, [hand[0], hand[1], 0.12])  # too close to the cube to come down: up first
    move = _descend_onto(env, [p[0], p[1] - 0.06], above=0.12, low=PUSH_Z)
    if move is None:  # behind the cube and down: start the stroke
        return _move(env, [p[0], start[1] + target + 0.025, PUSH_Z], speed=0.3)
    return move


def _reactive_knock(env: TabletopEnv) -> np.ndarray:
    if env.object_up("blue_cylinder")[2] < 0.5:
        return _terminate()
    if not _closed(env):
        return _grip_only(CLOSE)
    p = env.object_pos("blue_cylinder")
    hand = env.hand_pos
    if hand[2] <= KNOCK_Z + TOL and abs(hand[1] - p[1]) < ALIGN and p[0] - 0.09 < hand[0] < p[0] + 0.08 - TOL:
        return _move(env, [p[0] + 0.08, p[1], KNOCK_Z])
    if hand[0] >= p[0] + 0.08 - TOL and hand[2] <= KNOCK_Z + TOL:
        return _grip_only(HOLD)  # the stroke is done: wait for the cylinder to fall
    move = _descend_onto(env, [p[0] - 0.07, p[1]], above=0.15, low=KNOCK_Z)
    return _move(env, [p[0] + 0.08, p[1], KNOCK_Z]) if move is None else move


def expert_action_now(env: TabletopEnv) -> np.ndarray:
    """The action the task's expert would take from the env's current state."""
    kind = TASKS[env.task]
    if kind == "pick":
        return _reactive_pick_and_carry(env, "red_cube")
    if kind == "place":
        return _reactive_pick_and_carry(env, "red_cube", dest_xy=np.array([0.15, -0.15]))
    if kind == "near":
        b, g = env.start["blue_cube"], env.start["green_cube"]
        away = (g[:2] - b[:2]) / max(np.linalg.norm(g[:2] - b[:2]), 1e-6)
        return _reactive_pick_and_carry(env, "green_cube", dest_xy=env.object_pos("blue_cube")[:2] + 0.06 * away)
    if kind == "push_left":
        return _reactive_push_left(env)
    if kind == "knock":
        return _reactive_knock(env)
    raise AssertionError(kind)


@dataclass(frozen=True)
class Perturbation:
    """DART-style noise on the executed actions of a demonstration: on a random
    `prob` share of steps, the hand's x/y/z move gets Gaussian noise of `scale`
    times the speed limit. The recorded action stays the expert's own, so the
    data shows how to recover from where an imperfect policy ends up."""

    scale: float = 0.0
    prob: float = 0.0

    def __post_init__(self):
        if not (self.scale >= 0 and np.isfinite(self.scale)):
            raise ValueError(f"perturbation scale must be a finite number >= 0, got {self.scale}")
        if not 0 <= self.prob <= 1:
            raise ValueError(f"perturbation prob must be within 0..1, got {self.prob}")

    def apply(self, action: np.ndarray, rng: np.random.Generator, speed_limit: np.ndarray = ACTION_HIGH[1:4]) -> np.ndarray:
        """`action` as executed; `speed_limit` holds the x, y, z action bounds."""
        if self.scale == 0 or self.prob == 0 or action[0] >= 0.5 or rng.random() >= self.prob:
            return action
        executed = action.copy()
        executed[1:4] += rng.normal(0.0, self.scale, 3) * speed_limit
        return executed


def run_reactive_expert(
    env, task: str, seed: int, max_steps: int = 80, perturbation: Perturbation = Perturbation(), speed_limit: np.ndarray = ACTION_HIGH[1:4]
) -> ExpertEpisode:
    """One episode driven by the simulator's reactive expert (`env.expert_action()`:
    `expert_action_now` on the tabletop, Meta-World's scripted policy there),
    optionally perturbed (the noise is seeded by the episode's seed, so a
    dataset is reproducible)."""
    rng = np.random.default_rng([seed, 0x5EED])
    ep = ExpertEpisode(task, seed, False, [], [env.reset(task, seed)], [])
    while len(ep.actions) < max_steps:
        a = env.expert_action()
        ep.observe(env)
        ep.actions.append(a)
        ep.frames.append(env.step(perturbation.apply(a, rng, speed_limit)))
        if a[0] >= 0.5:
            break
    ep.success = env.success()
    return ep
