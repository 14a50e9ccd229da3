"""Meta-World's MT10 tasks for rth: the benchmark's own environments and
scripted experts (PyPI `metaworld` 3.1.1, `pip install rth-client[metaworld]`),
behind the interface of `rth_client.sim.TabletopEnv`, so `rth-collect`,
`rth-run`, `rth-eval` and Gymnasium drive either.

Conventions (shared with `rth-models`' `metaworld` action space and labeler):
  x forward (away from the robot's base: Meta-World's +y), y left (its -x),
  z up, in Meta-World's units: ±1 moves the hand 1 cm a step, as its own
  actions do;
  action = [terminate, x, y, z, gripper], each within [-1, 1] (terminate
  [0, 1]); gripper is a rate like the tabletop's, +1 closing: the effort
  Meta-World is sent (-1 open .. +1 closed) changes by twice it each step, so
  +1 closes fully in one step, and holds at 0; "close gripper" labels only the
  steps that close. An episode starts open (effort -1).
The robot sees what a real one has: one frame of the `corner4` camera (turned
upright) and its state, hand x, y, z in rth's axes (m, in Meta-World's world
frame) and the fingers' opening (0 closed .. 1 open, Meta-World's own
measure), never the simulator's object positions. The benchmark's `success`
flag decides an episode: it succeeded if the flag was raised at any step
within Meta-World's 500-step limit, as its own evaluation counts.

Seeds: episode seed s draws the task's object and goal positions from
Meta-World's own random reset space with `numpy` seeded by s, so a seed is
the same episode everywhere.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

# instruction -> (Meta-World environment, its scripted expert's class)
MT10 = {
    "reach the goal": ("reach-v3", "SawyerReachV3Policy"),
    "push the puck to the goal": ("push-v3", "SawyerPushV3Policy"),
    "pick up the puck and place it at the goal": ("pick-place-v3", "SawyerPickPlaceV3Policy"),
    "open the door": ("door-open-v3", "SawyerDoorOpenV3Policy"),
    "open the drawer": ("drawer-open-v3", "SawyerDrawerOpenV3Policy"),
    "close the drawer": ("drawer-close-v3", "SawyerDrawerCloseV3Policy"),
    "press the button down": ("button-press-topdown-v3", "SawyerButtonPressTopdownV3Policy"),
    "insert the peg into the hole": ("peg-insert-side-v3", "SawyerPegInsertionSideV3Policy"),
    "open the window": ("window-open-v3", "SawyerWindowOpenV3Policy"),
    "close the window": ("window-close-v3", "SawyerWindowCloseV3Policy"),
}
# instruction -> a short name for episode ids (the environment without "-v3")
TASKS = {instruction: env_name.removesuffix("-v3") for instruction, (env_name, _) in MT10.items()}

ACTION_NAMES = ["terminate", "x", "y", "z", "gripper"]
ACTION_LOW = np.array([0.0, -1.0, -1.0, -1.0, -1.0])
ACTION_HIGH = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
# The bounds of Meta-World's observation (its _HAND_SPACE, x y z) in rth's axes.
STATE_LOW = np.array([0.348, -0.525, -0.0525, 0.0])
STATE_HIGH = np.array([1.025, 0.525, 0.7, 1.0])
# Chosen by measurement (client/python/README.md): of Meta-World's fixed
# cameras it shows the most of every MT10 object at 96 px, the goal marker too.
CAMERA = "corner4"
MAX_STEPS = 500  # Meta-World's max_path_length
CONTROL_HZ = 80  # frame_skip 5 x timestep 2.5 ms
OPEN_EFFORT = -1.0
EFFORT_PER_GRIPPER_UNIT = 2.0  # a gripper action of +1 swings the effort from -1 to +1


def _import_metaworld():
    try:
        import metaworld  # noqa: F401
        from metaworld import policies
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError as e:
        raise ImportError(
            f"Meta-World is not installed ({e}); install it with `pip install 'rth-client[metaworld]'` "
            "in an environment of its own (it pins mujoco 3.3.0; the tabletop's figures use mujoco 3.17)"
        ) from None
    return ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE, policies


def to_metaworld(action: np.ndarray, effort: float) -> tuple[np.ndarray, float]:
    """rth's [terminate, x, y, z, gripper rate] and the effort so far -> Meta-World's
    [x, y, z, effort] and the new effort."""
    effort = float(np.clip(effort + EFFORT_PER_GRIPPER_UNIT * action[4], -1.0, 1.0))
    return np.array([-action[2], action[1], action[3], effort]), effort


def from_metaworld(action: np.ndarray, effort: float) -> np.ndarray:
    """Meta-World's [x, y, z, effort] (an expert's, clipped to its bounds as the
    benchmark clips it) -> rth's action, given the effort being sent now."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return np.array([0.0, a[1], -a[0], a[2], (a[3] - effort) / EFFORT_PER_GRIPPER_UNIT])


def terminate_action() -> np.ndarray:
    return np.array([1.0, 0.0, 0.0, 0.0, 0.0])


class MetaWorldEnv:
    """One MT10 episode at a time: `reset(task, seed)`, then `step(action)`."""

    # Meta-World's success is a flag that, once raised, decides the episode:
    # `rth_client.run.run_episode` ends the episode there, as its evaluation does.
    ends_on_success = True
    # The state is the measured hand, which trails its mocap target: there is
    # no exact state to forecast an action's end with.
    commands_state = False

    def __init__(self, image_size: int = 96):
        self.image_size = image_size
        self._classes, self._policies = _import_metaworld()
        self._envs: dict[str, object] = {}
        self._renderers: dict[str, object] = {}
        self.task = None
        self.steps = 0
        self.effort = OPEN_EFFORT
        self._obs = None
        self._succeeded = False

    @property
    def env(self):
        """The Meta-World environment of the current task."""
        return self._envs[MT10[self.task][0]]

    # -- state -----------------------------------------------------------
    def proprio(self) -> np.ndarray:
        hand = self._obs[:3]
        return np.array([hand[1], -hand[0], hand[2], self._obs[3]])

    def reach_distance(self) -> float:
        """Fingers to the task's object (the goal marker for reach), in metres."""
        env = self.env
        target = env._target_pos if MT10[self.task][0] == "reach-v3" else env._get_pos_objects()[:3]
        return float(np.linalg.norm(env.tcp_center - target))

    # -- episode ----------------------------------------------------------
    def reset(self, task: str, seed: int) -> np.ndarray:
        if task not in MT10:
            raise ValueError(f"unknown task {task!r}; tasks: {sorted(MT10)}")
        name = MT10[task][0]
        if name not in self._envs:
            self._envs[name] = self._classes[f"{name}-goal-observable"]()
        env = self._envs[name]
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.seed(seed)
        self._obs, _ = env.reset()
        self.task = task
        self.steps = 0
        self.effort = OPEN_EFFORT
        self._succeeded = False
        self._expert = getattr(self._policies, MT10[task][1])()
        return self.render()

    def step(self, action) -> np.ndarray:
        """Applies one action (see module doc) and returns the next frame."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (len(ACTION_NAMES),) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be {len(ACTION_NAMES)} finite values {ACTION_NAMES}, got {action!r}")
        if self.steps >= MAX_STEPS:
            raise RuntimeError(f"the episode is over: Meta-World allows {MAX_STEPS} steps")
        a = np.clip(a, ACTION_LOW, ACTION_HIGH)
        mw_action, self.effort = to_metaworld(a, self.effort)
        self._obs, _, _, _, info = self.env.step(mw_action.astype(np.float32))
        self._succeeded |= bool(info["success"])
        self.steps += 1
        return self.render()

    def expert_action(self) -> np.ndarray:
        """What the task's scripted expert does now, as an rth action (it reads the
        simulator's full observation, which the policy never sees); terminate
        once the benchmark's success flag is up."""
        if self._succeeded:
            return terminate_action()
        return from_metaworld(self._expert.get_action(self._obs), self.effort)

    def render(self, camera: str = CAMERA) -> np.ndarray:
        """An RGB frame of a Meta-World camera, image_size square, upright."""
        import mujoco

        env = self.env
        renderer = self._renderers.get(self.task)
        if renderer is None:
            renderer = self._renderers[self.task] = mujoco.Renderer(env.model, self.image_size, self.image_size)
            # Shadows, reflections and the skybox cost 7x the rendering time on a
            # CPU (12 against 88 frames/s at 96 px, software EGL) and show nothing
            # the task needs.
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
                renderer.scene.flags[flag] = 0
        renderer.update_scene(env.data, camera=camera)
        # Meta-World's corner cameras look at the table upside down.
        return renderer.render()[::-1, ::-1].copy()

    def success(self) -> bool:
        """Whether the benchmark's success flag was raised in this episode."""
        return self._succeeded

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
        for env in self._envs.values():
            env.close()
        self._envs.clear()
