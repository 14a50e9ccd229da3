"""The MuJoCo tabletop as a Gymnasium environment, `rth/Tabletop-v0`
(registered when `rth_client` is imported):

    import gymnasium, rth_client
    env = gymnasium.make("rth/Tabletop-v0", task="pick the red cube", render_mode="rgb_array")
    obs, info = env.reset(seed=3)          # seed 3 is the same episode as `rth-run --seed 3`

It wraps the same `TabletopEnv` that `rth-run`, `rth-eval`, `rth-collect` and
the load test drive, so its episodes, frames and success checks are theirs.
Observations: `image` (the front camera, uint8 HWC) and `state` (hand x, y, z
in m, hand yaw in rad, gripper closedness -1 open .. +1 closed). Actions: the
server's 8 values, `[terminate, x, y, z, roll, pitch, yaw, gripper]`, clipped
to their bounds. Reward 1 on a step that ends in success, else 0.
`terminated` when the task's success check holds, or when the action asks to
terminate (the policy ended the episode; `info["is_success"]` says whether it
had succeeded); `truncated` at `max_episode_steps`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .sim import ACTION_HIGH, ACTION_LOW, CONTROL_HZ, TASKS, WORKSPACE_HIGH, WORKSPACE_LOW, TabletopEnv

MAX_EPISODE_STEPS = 80


class TabletopGymEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "pick the red cube",
        render_mode: str | None = None,
        image_size: int = 96,
        max_episode_steps: int = MAX_EPISODE_STEPS,
    ):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; tasks: {sorted(TASKS)}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be at least 1, got {max_episode_steps}")
        self.task = task
        self.render_mode = render_mode
        self.max_episode_steps = max_episode_steps
        self.sim = TabletopEnv(image_size=image_size)
        # Yaw adds up at most ACTION_HIGH[6] a step.
        max_yaw = max_episode_steps * ACTION_HIGH[6]
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                "state": spaces.Box(
                    low=np.array([*WORKSPACE_LOW, -max_yaw, -1.0]),
                    high=np.array([*WORKSPACE_HIGH, max_yaw, 1.0]),
                    dtype=np.float64,
                ),
            }
        )
        self.action_space = spaces.Box(ACTION_LOW.astype(np.float32), ACTION_HIGH.astype(np.float32), dtype=np.float32)
        self._frame = None

    def _observation(self) -> dict:
        return {"image": self._frame, "state": self.sim.proprio()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        task = options.get("task", self.task)
        if task not in TASKS:
            raise ValueError(f"options['task']: unknown task {task!r}; tasks: {sorted(TASKS)}")
        self.task = task
        # An explicit seed is the simulator's episode seed, as in rth-run --seed.
        episode_seed = seed if seed is not None else int(self.np_random.integers(2**31))
        self._frame = self.sim.reset(task, episode_seed)
        return self._observation(), {"task": task, "seed": episode_seed}

    def step(self, action):
        if self._frame is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != ACTION_LOW.shape or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 8 finite values, got {action!r}")
        a = np.clip(a, ACTION_LOW, ACTION_HIGH)
        self._frame = self.sim.step(a)
        success = bool(self.sim.success())
        asked_to_stop = bool(a[0] >= 0.5)
        terminated = success or asked_to_stop
        truncated = not terminated and self.sim.steps >= self.max_episode_steps
        info = {"is_success": success, "terminate_requested": asked_to_stop, "task": self.task}
        return self._observation(), float(success), terminated, truncated, info

    def render(self):
        if self.render_mode == "rgb_array":
            return self.sim.render()
        return None

    def close(self):
        self.sim.close()
