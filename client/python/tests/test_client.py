"""The Python client against the real rth server on 127.0.0.1, driving the simulator."""

import numpy as np
import pytest

from rth_client.sim import ACTION_NAMES, TabletopEnv

def test_an_episode_runs_end_to_end_with_well_formed_actions(server):
    info = server.model_info()
    assert info.trained is False
    assert [d.name for d in info.action_space] == ACTION_NAMES
    env = TabletopEnv(image_size=info.image_size)
    frame = env.reset("pick the red cube", seed=0)
    previous = None
    for t in range(6):
        r = server.step(frame, "pick the red cube", session_id="py-episode", episode_id="e0")
        assert r.step_index == t
        assert r.names == ACTION_NAMES and r.action.shape == (8,) and np.all(np.isfinite(r.action))
        assert all(0 <= b < 256 for b in r.action_tokens)
        if previous is not None:
            assert r.motion_used == previous, "async: the motion used is the one predicted a step before"
        previous = r.predicted_motion
        frame = env.step(r.action)
    env.close()


def test_corrections_and_labels(server):
    frame = TabletopEnv().reset("pick the red cube", seed=1)
    server.step(frame, "pick the red cube", session_id="py-op")
    state = server.set_correction("py-op", "move arm left", expire_after_steps=1)
    assert state.active and state.motion == "move arm left"
    r = server.step(frame, "pick the red cube", session_id="py-op")
    assert r.correction_active and r.motion_used == "move arm left"
    assert server.label([[0, 0.04, 0, 0, 0, 0, 0, 0.5]]) == ["move arm forward and close gripper"]
    with pytest.raises(ValueError, match="HxWx3"):
        server.step(np.zeros((4, 4)), "pick", session_id="py-op")
