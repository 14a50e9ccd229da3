"""A MuJoCo tabletop for rth: a floating two-finger gripper driven by
end-effector deltas, colored objects, language tasks with success checks.

Conventions (shared with the rth-models action space and labeler):
  x forward (away from the robot base), y left, z up, in meters;
  action = [terminate, x, y, z, roll, pitch, yaw, gripper] per 10 Hz step;
  x, y, z are position deltas clipped to +-0.05; roll, pitch, yaw rotation
  deltas clipped to +-0.25 rad (+yaw = clockwise seen from above, as the
  labeler's "rotate arm clockwise"); gripper in [-1, 1] is a rate like the
  other dimensions: +1 closes (fully closed after two steps), -1 opens, 0 holds
  the fingers where they are, so "close gripper" labels only closing steps.
Only yaw is applied to the floating gripper; roll and pitch are accepted and
ignored (the gripper stays vertical).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

ACTION_NAMES = ["terminate", "x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ACTION_LOW = np.array([0, -0.05, -0.05, -0.05, -0.25, -0.25, -0.25, -1.0])
ACTION_HIGH = np.array([1, 0.05, 0.05, 0.05, 0.25, 0.25, 0.25, 1.0])
CONTROL_HZ = 10
GRIP_RATE = 1.0  # change of the closedness command (-1 open .. +1 closed) per unit gripper action
TIMESTEP = 0.002
SUBSTEPS = int(1 / (CONTROL_HZ * TIMESTEP))
HOME = np.array([0.0, 0.0, 0.25])
# The robot state (`TabletopEnv.proprio()`, dataset.STATE_NAMES) right after reset():
# the hand at home, unrotated, gripper open.
HOME_STATE = np.array([*HOME, 0.0, -1.0])
WORKSPACE_LOW = np.array([-0.3, -0.3, 0.02])
WORKSPACE_HIGH = np.array([0.3, 0.3, 0.4])

OBJECTS = {
    "red_cube": ("box", "0.02 0.02 0.02", "0.85 0.1 0.1 1"),
    "green_cube": ("box", "0.02 0.02 0.02", "0.1 0.7 0.1 1"),
    "blue_cube": ("box", "0.02 0.02 0.02", "0.1 0.2 0.85 1"),
    "blue_cylinder": ("cylinder", "0.018 0.045", "0.2 0.3 0.9 1"),
}
# What `TabletopEnv.object_positions()` returns, in order: every object's centre.
OBJECT_POSITION_NAMES = [f"{name}_{axis}" for name in OBJECTS for axis in "xyz"]


def scene_xml(image_size: int) -> str:
    bodies = []
    for name, (shape, size, rgba) in OBJECTS.items():
        z = 0.046 if shape == "cylinder" else 0.021
        bodies.append(
            f'<body name="{name}" pos="0 0 {z}"><freejoint name="{name}"/>'
            f'<geom name="{name}" type="{shape}" size="{size}" rgba="{rgba}" mass="0.05" '
            f'friction="1.2 0.01 0.001" condim="4" solref="0.004 1"/></body>'
        )
    return f"""
<mujoco model="rth_tabletop">
  <option timestep="{TIMESTEP}" gravity="0 0 -9.81" cone="elliptic" impratio="10"/>
  <visual><global offwidth="{max(image_size, 64)}" offheight="{max(image_size, 64)}"/>
    <quality shadowsize="0"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="64" height="64" rgb1=".55 .5 .45" rgb2=".5 .45 .4"/>
    <material name="table" texture="grid" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" castshadow="false"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" material="table"/>
    <geom name="plate" type="cylinder" size="0.05 0.002" pos="0.15 -0.15 0.002" rgba="0.95 0.95 0.9 1" contype="0" conaffinity="0"/>
    <!-- Framed on the workspace, so a 96-pixel frame shows the fingers and a
         cube 8-10 pixels wide: a far camera left them 3-4 pixels, too few to
         see whether the hand is over the cube or has closed on it. -->
    <camera name="front" pos="0.344 -0.02 0.551" xyaxes="0 1 0 -0.819 0 0.574" fovy="45"/>
    <body name="target" mocap="true" pos="0 0 0.25"/>
    <body name="hand" pos="0 0 0.25">
      <freejoint name="hand"/>
      <geom type="box" size="0.02 0.045 0.01" rgba="0.3 0.3 0.3 1" contype="0" conaffinity="0" mass="0.3"/>
      <!-- Looks straight down between the fingers; image up is +x (forward). -->
      <camera name="wrist" pos="0 0 -0.012" xyaxes="0 -1 0 1 0 0" fovy="75"/>
      <body name="finger_left" pos="0 0.03 -0.04">
        <joint name="finger_left" type="slide" axis="0 -1 0" range="0 0.03" damping="5"/>
        <geom type="box" size="0.008 0.005 0.016" rgba="0.2 0.2 0.2 1" friction="2 0.01 0.001" condim="4" mass="0.02" solref="0.004 1"/>
      </body>
      <body name="finger_right" pos="0 -0.03 -0.04">
        <joint name="finger_right" type="slide" axis="0 1 0" range="0 0.03" damping="5"/>
        <geom type="box" size="0.008 0.005 0.016" rgba="0.2 0.2 0.2 1" friction="2 0.01 0.001" condim="4" mass="0.02" solref="0.004 1"/>
      </body>
    </body>
    {"".join(bodies)}
  </worldbody>
  <equality>
    <!-- The hand follows the mocap target through a stiff weld, so it has real
         velocities and friction can carry what the fingers hold. -->
    <weld body1="target" body2="hand" solref="0.005 1"/>
  </equality>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="300" ctrlrange="0 0.03"/>
    <position name="finger_right" joint="finger_right" kp="300" ctrlrange="0 0.03"/>
  </actuator>
</mujoco>"""


TASKS = {
    "pick the red cube": "pick",
    "push the red cube left": "push_left",
    "knock the blue cylinder over": "knock",
    "move the green cube near the blue cube": "near",
    "place the red cube on the plate": "place",
}


# The object each kind of task is about, and where the fingertips are.
TARGETS = {"pick": "red_cube", "place": "red_cube", "push_left": "red_cube", "near": "green_cube", "knock": "blue_cylinder"}
FINGERTIPS_BELOW_HAND = 0.04


def _yaw_quat(yaw: float) -> np.ndarray:
    # +yaw is clockwise seen from above, i.e. a negative rotation about +z.
    return np.array([np.cos(-yaw / 2), 0.0, 0.0, np.sin(-yaw / 2)])


class TabletopEnv:
    """One episode at a time: `reset(task, seed)`, then `step(action)` at 10 Hz."""

    # Success is judged on the final scene (a cube can be lifted and dropped), so
    # an episode runs until the policy says terminate or the steps run out.
    ends_on_success = False
    # The state is the commanded pose, so `proprio_after` knows it exactly.
    commands_state = True

    def __init__(self, image_size: int = 96):
        self.image_size = image_size
        self.model = mujoco.MjModel.from_xml_string(scene_xml(image_size))
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        self.task = None
        self.hand_pos = HOME.copy()
        self.hand_yaw = 0.0
        self.grip = 0.0
        self.steps = 0

    # -- state -----------------------------------------------------------
    def object_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def object_positions(self) -> np.ndarray:
        """Every object's centre, flattened as `OBJECT_POSITION_NAMES` names them:
        what a dataset records beside each frame, for training to supervise
        where the objects are (the policy itself never sees it)."""
        return np.concatenate([self.object_pos(name) for name in OBJECTS])

    def object_up(self, name: str) -> np.ndarray:
        """The object's local z axis in world coordinates."""
        return self.data.body(name).xmat.reshape(3, 3)[:, 2].copy()

    def gripper_pos(self) -> np.ndarray:
        return self.data.body("hand").xpos.copy()

    def proprio(self) -> np.ndarray:
        return np.concatenate([self.hand_pos, [self.hand_yaw, self.grip]])

    def proprio_after(self, action) -> np.ndarray:
        """The state `proprio()` will give once `action` has executed: the pose
        it commands, which a pipelined controller knows while the action runs."""
        target, target_yaw, grip = self._commanded_after(action)
        return np.concatenate([target, [target_yaw, grip]])

    def _commanded_after(self, action) -> tuple[np.ndarray, float, float]:
        """Hand position, yaw and grip that `action` commands from here."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (8,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 8 finite values {ACTION_NAMES}, got {action!r}")
        a = np.clip(a, ACTION_LOW, ACTION_HIGH)
        target = np.clip(self.hand_pos + a[1:4], WORKSPACE_LOW, WORKSPACE_HIGH)
        return target, self.hand_yaw + a[6], float(np.clip(self.grip + GRIP_RATE * a[7], -1, 1))

    def reach_distance(self) -> float:
        """Fingertips to the task's object (the cube to pick, push or carry, the
        cylinder to knock), in metres."""
        tips = self.gripper_pos() - [0.0, 0.0, FINGERTIPS_BELOW_HAND]
        return float(np.linalg.norm(tips - self.object_pos(TARGETS[TASKS[self.task]])))

    def expert_action(self) -> np.ndarray:
        """What the task's reactive expert does from here (`rth_client.experts`)."""
        from .experts import expert_action_now

        return expert_action_now(self)

    # -- episode ----------------------------------------------------------
    def reset(self, task: str, seed: int) -> np.ndarray:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; tasks: {sorted(TASKS)}")
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        hand = self.model.joint("hand").qposadr[0]
        self.data.qpos[hand : hand + 7] = [*HOME, 1, 0, 0, 0]
        placed: list[np.ndarray] = []
        for name in OBJECTS:
            while True:
                xy = rng.uniform([-0.12, -0.12], [0.12, 0.12])
                if all(np.linalg.norm(xy - p) > 0.07 for p in placed) and np.linalg.norm(xy - [0.15, -0.15]) > 0.07:
                    break
            placed.append(xy)
            joint = self.model.joint(name)
            adr = joint.qposadr[0]
            z = self.data.qpos[adr + 2]
            self.data.qpos[adr : adr + 7] = [xy[0], xy[1], z, 1, 0, 0, 0]
        self.task = task
        self.hand_pos = HOME.copy()
        self.hand_yaw = 0.0
        self.grip = -1.0
        self.steps = 0
        self._apply_hand(self.hand_pos, self.hand_yaw)
        self._apply_grip()
        mujoco.mj_forward(self.model, self.data)
        for _ in range(100):
            mujoco.mj_step(self.model, self.data)
        self.start = {name: self.object_pos(name) for name in OBJECTS}
        return self.render()

    def _apply_hand(self, pos, yaw):
        self.data.mocap_pos[0] = pos
        self.data.mocap_quat[0] = _yaw_quat(yaw)

    def _apply_grip(self):
        closed = (self.grip + 1) / 2  # 0 open .. 1 closed
        self.data.ctrl[:] = 0.03 * closed

    def step(self, action) -> np.ndarray:
        """Applies one action (see module doc) and returns the next frame."""
        start, start_yaw = self.hand_pos.copy(), self.hand_yaw
        target, target_yaw, self.grip = self._commanded_after(action)
        self._apply_grip()
        for i in range(1, SUBSTEPS + 1):
            f = i / SUBSTEPS
            self._apply_hand(start + f * (target - start), start_yaw + f * (target_yaw - start_yaw))
            mujoco.mj_step(self.model, self.data)
        self.hand_pos, self.hand_yaw = target, target_yaw
        self.steps += 1
        return self.render()

    def render(self, camera: str = "front") -> np.ndarray:
        """An RGB frame from the "front" or the "wrist" camera, image_size square."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    # -- success -----------------------------------------------------------
    def success(self) -> bool:
        kind = TASKS[self.task]
        if kind == "pick":
            return self.object_pos("red_cube")[2] > 0.08
        if kind == "push_left":
            moved = self.object_pos("red_cube") - self.start["red_cube"]
            return moved[1] > 0.08 and abs(moved[0]) < 0.05
        if kind == "knock":
            return self.object_up("blue_cylinder")[2] < 0.5
        if kind == "near":
            d = self.object_pos("green_cube")[:2] - self.object_pos("blue_cube")[:2]
            return np.linalg.norm(d) < 0.07 and self.object_pos("green_cube")[2] < 0.05
        if kind == "place":
            p = self.object_pos("red_cube")
            return np.linalg.norm(p[:2] - [0.15, -0.15]) < 0.04 and p[2] < 0.05
        raise AssertionError(kind)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
