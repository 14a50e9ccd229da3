"""The tabletop as the Gymnasium environment rth/Tabletop-v0."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rth_client  # noqa: F401  (registers rth/Tabletop-v0)
from rth_client.experts import expert_action_now
from rth_client.sim import TabletopEnv


@pytest.fixture
def env():
    e = gymnasium.make("rth/Tabletop-v0", task="pick the red cube", render_mode="rgb_array")
    yield e
    e.close()


def test_gymnasiums_env_checker_passes(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_a_seed_is_the_same_episode_as_the_simulators(env):
    obs, info = env.reset(seed=3)
    assert info == {"task": "pick the red cube", "seed": 3}
    sim = TabletopEnv()
    assert np.array_equal(obs["image"], sim.reset("pick the red cube", 3))
    assert np.array_equal(obs["state"], sim.proprio())
    assert np.array_equal(env.render(), obs["image"])
    sim.close()


def test_the_expert_succeeds_and_success_terminates(env):
    env.reset(seed=0)
    sim = env.unwrapped.sim
    for _ in range(80):
        obs, reward, terminated, truncated, info = env.step(expert_action_now(sim))
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["is_success"] and reward == 1.0


def test_the_step_limit_truncates_and_terminate_ends_the_episode():
    env = gymnasium.make("rth/Tabletop-v0", task="knock the blue cylinder over", max_episode_steps=3)
    env.reset(seed=1)
    results = [env.step(np.zeros(8)) for _ in range(3)]
    assert [r[3] for r in results] == [False, False, True] and not any(r[2] for r in results)
    env.reset(seed=1, options={"task": "push the red cube left"})
    _, reward, terminated, truncated, info = env.step(np.array([1, 0, 0, 0, 0, 0, 0, 0]))
    assert terminated and not truncated and info["terminate_requested"] and not info["is_success"]
    assert reward == 0.0 and info["task"] == "push the red cube left"
    env.close()


def test_bad_arguments_name_what_is_wrong():
    with pytest.raises(ValueError, match="unknown task"):
        gymnasium.make("rth/Tabletop-v0", task="juggle")
    env = gymnasium.make("rth/Tabletop-v0")
    with pytest.raises(ValueError, match="options\\['task'\\]"):
        env.reset(options={"task": "juggle"})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="8 finite values"):
        env.step(np.zeros(3))
    env.close()
