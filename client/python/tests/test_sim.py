"""The simulator's conventions and the scripted experts."""

import numpy as np
import pytest

from rth_client.experts import even_step, run_expert
from rth_client.sim import ACTION_NAMES, TASKS, TabletopEnv


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv(image_size=96)
    yield e
    e.close()


def act(**values):
    a = np.zeros(len(ACTION_NAMES))
    for name, v in values.items():
        a[ACTION_NAMES.index(name)] = v
    return a


def test_frames_are_rgb_at_the_model_size(env):
    frame = env.reset("pick the red cube", seed=0)
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 5, "the frame shows a scene, not a blank image"


def test_move_arm_left_moves_the_gripper_to_plus_y(env):
    first = env.reset("pick the red cube", seed=1)
    start = env.gripper_pos()
    for _ in range(3):
        frame = env.step(act(y=0.05))
    moved = env.gripper_pos() - start
    assert moved[1] > 0.12 and abs(moved[0]) < 0.01 and abs(moved[2]) < 0.01
    assert np.abs(frame.astype(int) - first.astype(int)).sum() > 0, "the rendered gripper moved"


def test_forward_up_and_close_follow_the_labeler_signs(env):
    env.reset("pick the red cube", seed=2)
    start = env.gripper_pos()
    env.step(act(x=0.04, z=0.03))
    moved = env.gripper_pos() - start
    assert moved[0] > 0.03 and moved[2] > 0.02
    left = env.model.joint("finger_left").qposadr[0]
    env.step(act(gripper=-1))
    opened = env.data.qpos[left]
    env.step(act(gripper=1))
    half = env.data.qpos[left]
    assert half > opened + 0.005, "+gripper closes"
    env.step(act(gripper=0))
    env.step(act(gripper=0))
    held = env.data.qpos[left]
    assert abs(held - half) < 0.004, "0 holds the fingers where they are"
    env.step(act(gripper=1))
    assert env.data.qpos[left] > held + 0.005, "a second +1 closes fully"


def test_bad_actions_and_tasks_are_rejected(env):
    env.reset("pick the red cube", seed=0)
    with pytest.raises(ValueError, match="8 finite"):
        env.step([0.0] * 7)
    with pytest.raises(ValueError, match="8 finite"):
        env.step([np.nan] * 8)
    with pytest.raises(ValueError, match="unknown task"):
        env.reset("dance", seed=0)


def test_the_state_an_action_commands_is_known_before_it_executes(env):
    env.reset("pick the red cube", seed=0)
    # A small move, one past the speed limit (clipped), and the gripper saturating.
    for action in (act(x=0.02, y=-0.03, z=0.01, yaw=0.1, gripper=1), act(x=5.0, gripper=1), act(z=-0.05, gripper=-1)):
        forecast = env.proprio_after(action)
        env.step(action)
        assert np.array_equal(forecast, env.proprio())
    with pytest.raises(ValueError, match="8 finite"):
        env.proprio_after([0.0] * 7)


def test_resets_are_reproducible_from_the_seed(env):
    env.reset("pick the red cube", seed=5)
    a = env.object_pos("green_cube")
    env.reset("pick the red cube", seed=5)
    assert np.allclose(a, env.object_pos("green_cube"))
    env.reset("pick the red cube", seed=6)
    assert not np.allclose(a, env.object_pos("green_cube"))


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_scripted_expert_succeeds_on_fixed_seeds(env, task):
    for seed in (100, 101, 102):
        ep = run_expert(env, task, seed)
        assert ep.success, f"{task!r} failed on seed {seed}"
        assert ep.actions[-1][0] == 1, "episodes end with terminate"
        assert len(ep.frames) == len(ep.actions) + 1 == len(ep.states) + 1


def test_a_no_op_episode_does_not_succeed(env):
    for task in TASKS:
        env.reset(task, seed=3)
        for _ in range(3):
            env.step(act())
        assert not env.success(), task


def _red_columns(img):
    red = (img[..., 0].astype(int) - img[..., 1].astype(int)) > 80
    return np.nonzero(red)[1]


def test_the_wrist_camera_looks_down_between_the_fingers(env):
    from rth_client.experts import _toward

    env.reset("pick the red cube", seed=3)
    p = env.object_pos("red_cube")
    for a in _toward(env, [p[0], p[1], 0.12]):
        env.step(a)
    wrist = env.render("wrist")
    assert wrist.shape == (env.image_size, env.image_size, 3)
    centre = wrist[36:60, 36:60].astype(int)
    assert (centre[..., 0] - centre[..., 1]).mean() > 80, "the red cube is below the hand, in the image centre"
    before = _red_columns(wrist).mean()
    env.step(act(y=0.02))  # move arm left: the cube shifts toward the image's right
    assert _red_columns(env.render("wrist")).mean() > before + 3


@pytest.mark.parametrize("task", sorted(TASKS))
def test_reactive_experts_do_the_task_from_the_current_state(env, task):
    from rth_client.experts import run_reactive_expert

    wins = sum(run_reactive_expert(env, task, seed).success for seed in range(5))
    assert wins >= 4, f"{task}: the reactive expert succeeded {wins}/5"


def test_a_perturbed_expert_records_its_own_actions_and_recovers(env):
    from rth_client.experts import Perturbation, expert_action_now, run_reactive_expert

    task = "pick the red cube"
    noise = Perturbation(scale=0.5, prob=0.2)
    clean = [run_reactive_expert(env, task, seed) for seed in range(5)]
    perturbed = [run_reactive_expert(env, task, seed, perturbation=noise) for seed in range(5)]
    assert sum(ep.success for ep in perturbed) >= 4, "the expert recovers from the noise it is given"
    assert sum(len(ep.actions) for ep in perturbed) > sum(len(ep.actions) for ep in clean), "recovering takes steps"
    noisy = perturbed[0]
    # What is recorded is the expert's clean action, never the noisy one executed.
    env.reset(task, 0)
    assert np.allclose(noisy.actions[0], expert_action_now(env))
    assert all(np.abs(a[1:4]).max() <= 0.05 + 1e-9 for a in noisy.actions)
    again = run_reactive_expert(env, task, 0, perturbation=noise)
    assert [a.tolist() for a in again.actions] == [a.tolist() for a in noisy.actions], "seeded by the episode"


@pytest.mark.parametrize("scale, prob", [(-1.0, 0.5), (float("nan"), 0.5), (0.5, 1.5)])
def test_a_perturbation_out_of_range_is_refused(scale, prob):
    from rth_client.experts import Perturbation

    with pytest.raises(ValueError, match="perturbation"):
        Perturbation(scale=scale, prob=prob)


def test_the_reactive_expert_recovers_from_a_detour(env):
    from rth_client.experts import expert_action_now

    env.reset("pick the red cube", seed=2)
    for _ in range(4):  # the wrong way first
        env.step(act(y=-0.05, z=0.03))
    for _ in range(80):
        a = expert_action_now(env)
        env.step(a)
        if a[0] >= 0.5:
            break
    assert env.success()


@pytest.mark.parametrize("task, grip", [("pick the red cube", -0.996), ("push the red cube left", 0.992), ("knock the blue cylinder over", 0.992)])
def test_the_reactive_expert_takes_a_crept_grip_as_open_or_closed(env, task, grip):
    # A policy's "hold" is half an action bin off 0, so the grip it holds creeps.
    from rth_client.experts import expert_action_now

    env.reset(task, seed=1)
    if grip > 0:
        env.step(act(gripper=1.0))  # from open (-1) to half closed (0)
    env.step(act(gripper=grip - env.grip))  # to just short of the end
    assert np.isclose(env.grip, grip)
    a = expert_action_now(env)
    assert a[7] == 0.0 and np.any(a[1:4] != 0), f"the expert moves the arm with the grip held, not {a}"


def test_even_steps_split_the_way_without_a_final_sliver():
    limit = np.array([0.05, 0.05, 0.05])
    delta = np.array([0.153, -0.02, 0.0])
    step = even_step(delta, limit)
    assert np.allclose(step * 4, delta) and np.all(np.abs(step) <= limit)
    assert np.allclose(even_step(np.array([0.01, 0, 0]), limit), [0.01, 0, 0])


# What the labeler calls a motion: some dimension at >= 20 % of its scale.
LABELER_SCALE = np.array([0.05, 0.05, 0.05, 0.25, 0.25, 0.25, 1.0])


@pytest.mark.parametrize("task", ["pick the red cube", "place the red cube on the plate"])
def test_expert_demonstrations_never_stop_in_mid_task(env, task):
    for seed in range(3):
        ep = run_expert(env, task, seed)
        slivers = [a for a in ep.actions[:-1] if not np.any(np.abs(a[1:]) / LABELER_SCALE >= 0.2)]
        assert ep.success and not slivers, (seed, slivers)
