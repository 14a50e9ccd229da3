"""The Python client against the real rth server on 127.0.0.1, driving the simulator."""

import os
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from rth_client.sim import ACTION_NAMES, TabletopEnv

REPO = Path(__file__).resolve().parents[3]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    binary = Path(os.environ.get("RTH_SERVER_BIN", REPO / "target" / "debug" / "rth-server"))
    if not binary.is_file():
        pytest.fail(f"{binary} is missing: build it with `cargo build -p rth-server` (test.sh does)")
    grpc_port, http_port = free_port(), free_port()
    corrections = tmp_path_factory.mktemp("rth") / "corrections.rthc"
    proc = subprocess.Popen(
        [str(binary), "--grpc-addr", f"127.0.0.1:{grpc_port}", "--http-addr", f"127.0.0.1:{http_port}", "--corrections", str(corrections)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    from rth_client.client import RthClient

    client = RthClient(f"127.0.0.1:{grpc_port}")
    deadline = time.time() + 60
    while True:
        try:
            client.model_info()
            break
        except Exception:
            if time.time() > deadline or proc.poll() is not None:
                proc.kill()
                raise
            time.sleep(0.2)
    yield client
    client.close()
    proc.terminate()
    proc.wait(timeout=10)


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
