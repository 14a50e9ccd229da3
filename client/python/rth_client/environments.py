"""The simulators a user picks with `--env`: rth's MuJoCo tabletop
(`rth_client.sim`) and Meta-World's MT10 (`rth_client.metaworld_env`). Each
is known by the action space its checkpoints serve, so a client talking to a
server finds the right one by itself; `--env` only has to agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from . import metaworld_env, sim


@dataclass(frozen=True)
class Environment:
    name: str
    title: str
    # instruction -> a short name for episode ids
    tasks: dict[str, str]
    action_names: list[str]
    state_names: list[str]
    fps: int
    # The episode limit rth-eval and rth-collect default to.
    max_steps: int
    # expert name -> what it is, as a dataset's info.json says; the first is the default.
    experts: dict[str, str]
    action_low: np.ndarray
    action_high: np.ndarray
    _make: Callable[[int], Any]
    # What the simulator's object_positions() returns, named; empty where it has none.
    object_position_names: list[str] = field(default_factory=list)

    @property
    def speed_limit(self) -> np.ndarray:
        """The x, y, z action bounds, which perturbations are measured in."""
        return self.action_high[1:4]

    def make(self, image_size: int = 96):
        """A simulator of this environment with `image_size` square frames: it
        has reset(task, seed), step(action), proprio(), success(),
        reach_distance(), expert_action(), render() and close(); where its
        `commands_state` is set, proprio() is the commanded pose and
        proprio_after(action) the one an action commands."""
        return self._make(image_size)

    def check_task(self, task: str, field: str = "task") -> None:
        if task not in self.tasks:
            raise ValueError(f"{field}: unknown task {task!r} (not a {self.title} task); tasks: {sorted(self.tasks)}")


TABLETOP = Environment(
    name="tabletop",
    title="tabletop",
    tasks=sim.TASKS,
    action_names=sim.ACTION_NAMES,
    state_names=["hand_x", "hand_y", "hand_z", "hand_yaw", "gripper"],
    fps=sim.CONTROL_HZ,
    max_steps=80,
    experts={
        "scripted": "scripted experts (rth_client.experts)",
        "reactive": "reactive experts (rth_client.experts.expert_action_now)",
    },
    action_low=sim.ACTION_LOW,
    action_high=sim.ACTION_HIGH,
    _make=lambda size: sim.TabletopEnv(image_size=size),
    object_position_names=sim.OBJECT_POSITION_NAMES,
)

METAWORLD = Environment(
    name="metaworld",
    title="Meta-World MT10",
    tasks=metaworld_env.TASKS,
    action_names=metaworld_env.ACTION_NAMES,
    state_names=metaworld_env.STATE_NAMES,
    fps=metaworld_env.CONTROL_HZ,
    max_steps=metaworld_env.MAX_STEPS,
    experts={"reactive": "Meta-World's scripted policies (metaworld.policies, metaworld 3.1.1)"},
    action_low=metaworld_env.ACTION_LOW,
    action_high=metaworld_env.ACTION_HIGH,
    _make=lambda size: metaworld_env.MetaWorldEnv(image_size=size),
)

ENVIRONMENTS = {e.name: e for e in (TABLETOP, METAWORLD)}


def for_action_names(action_names: list[str], wanted: str | None = None) -> Environment:
    """The environment whose action space is `action_names` (a checkpoint's);
    `wanted` (an `--env` value) must be that one."""
    found = next((e for e in ENVIRONMENTS.values() if e.action_names == list(action_names)), None)
    if wanted is not None:
        env = ENVIRONMENTS.get(wanted)
        if env is None:
            raise ValueError(f"--env: unknown environment {wanted!r}; known: {sorted(ENVIRONMENTS)}")
        if env is not found:
            raise ValueError(f"--env {wanted}: the checkpoint's action space {list(action_names)} is not {env.title}'s {env.action_names}")
        return env
    if found is None:
        raise ValueError(f"the checkpoint's action space {list(action_names)} is none of the simulators' ({', '.join(f'{e.name}: {e.action_names}' for e in ENVIRONMENTS.values())})")
    return found


def add_env_args(ap, task_help: str) -> None:
    """--env and a repeatable --task, as rth-collect and rth-eval take them."""
    ap.add_argument("--env", choices=sorted(ENVIRONMENTS), help="the simulator (default: the one whose action space the checkpoint has)")
    ap.add_argument("--task", action="append", dest="tasks", metavar="TASK", help=task_help)


def resolve(action_names: list[str], wanted: str | None, tasks: list[str] | None) -> tuple[Environment, list[str]]:
    """The environment for a checkpoint's action space and `--env`, and the
    `--task`s checked against it (default: all its tasks). Raises UsageError."""
    from .cli import UsageError

    try:
        env = for_action_names(action_names, wanted)
        for t in tasks or []:
            env.check_task(t, "--task")
    except ValueError as e:
        raise UsageError(str(e)) from None
    return env, tasks or list(env.tasks)
