"""The openpi websocket endpoint, driven by the real `openpi-client` from PyPI.

openpi-client pins numpy < 2, so these tests run in their own virtual
environment (.venv-openpi, made by test.sh) against the real rth-server on
127.0.0.1."""

from __future__ import annotations

import json
import urllib.request
from contextlib import contextmanager

import numpy as np
import pytest
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.runtime import environment as openpi_environment
from openpi_client.runtime import runtime as openpi_runtime
from openpi_client.runtime import subscriber as openpi_subscriber
from openpi_client.runtime.agents import policy_agent
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from rth_client.gym_env import TabletopGymEnv
from rth_client.sim import HOME_STATE, TabletopEnv
from rth_client.testing import free_port, running_server

TASK = "pick the red cube"


@pytest.fixture(scope="module")
def frame():
    env = TabletopEnv()
    yield env.reset(TASK, 0)
    env.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    with running_server(tmp_path_factory.mktemp("openpi"), ("--openpi-addr", f"127.0.0.1:{port}")) as client:
        client.openpi_port = port
        yield client


def http_json(server, method: str, path: str, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(server.http_url + path, data=data, method=method, headers={"content-type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def test_metadata_and_async_steps_through_websocket_client_policy(server, frame):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    meta = policy.get_server_metadata()
    assert meta["server"] == "rth" and meta["trained"] is True
    assert meta["action_dim"] == 8 and meta["action_horizon"] == 1
    assert meta["action_names"][0] == "terminate" and meta["image_keys"][0] == "observation/image"
    obs = {"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK}
    first = policy.infer(obs)
    second = policy.infer(obs)
    assert first["actions"].dtype == np.float32 and first["actions"].shape == (1, 8)
    assert np.all(first["actions"][0, 1:4] >= -0.05) and np.all(first["actions"][0, 1:4] <= 0.05)
    assert first["motion_used"] and first["predicted_motion"]
    # Async: each step acts on the motion the step before predicted.
    assert second["motion_used"] == first["predicted_motion"]
    assert (first["step_index"], second["step_index"]) == (0, 1)
    assert first["session_id"] == meta["session_id"] and first["server_timing"]["infer_ms"] > 0


def test_flat_mode_and_the_http_path(server, frame):
    host = server.http_url.replace("http://", "ws://") + "/v1/openpi"
    policy = WebsocketClientPolicy(host=host)
    out = policy.infer({"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK, "mode": "flat"})
    assert out["mode"] == "flat" and out["motion_used"] == "" and out["actions"].shape == (1, 8)
    # A CHW image (openpi's ALOHA layout) under another default key works too.
    out = policy.infer({"image": np.ascontiguousarray(frame.transpose(2, 0, 1)), "state": HOME_STATE, "prompt": TASK})
    assert out["mode"] == "async" and out["motion_used"]


def test_a_new_episode_id_starts_the_session_over(server, frame):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    obs = {"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK, "episode_id": "ep-a"}
    assert [policy.infer(obs)["step_index"] for _ in range(3)] == [0, 1, 2]
    obs["episode_id"] = "ep-b"
    assert policy.infer(obs)["step_index"] == 0


def test_corrections_apply_to_openpi_sessions(server, frame):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    session = policy.get_server_metadata()["session_id"]
    http_json(server, "PUT", f"/v1/sessions/{session}/correction", {"motion": "move arm left", "expire_after_steps": 1})
    out = policy.infer({"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK})
    assert out["correction_active"] is True and out["motion_used"] == "move arm left"
    assert http_json(server, "GET", f"/v1/sessions/{session}")["step_index"] == 1


class TabletopForOpenpi(openpi_environment.Environment):
    """The Gymnasium tabletop as an openpi runtime Environment."""

    def __init__(self, seed: int):
        self.env = TabletopGymEnv(task=TASK, max_episode_steps=30)
        self.seed = seed
        self.obs = None
        self.done = False

    def reset(self) -> None:
        self.obs, _ = self.env.reset(seed=self.seed)
        self.done = False

    def is_episode_complete(self) -> bool:
        return self.done

    def get_observation(self) -> dict:
        return {"observation/image": self.obs["image"], "observation/state": self.obs["state"], "prompt": TASK}

    def apply_action(self, action: dict) -> None:
        self.obs, _, terminated, truncated, _ = self.env.step(action["actions"][0])
        self.done = terminated or truncated


class StepCounter(openpi_subscriber.Subscriber):
    def __init__(self):
        self.steps = 0
        self.episodes = 0

    def on_episode_start(self) -> None:
        self.episodes += 1

    def on_step(self, observation: dict, action: dict) -> None:
        assert action["actions"].shape == (1, 8)
        self.steps += 1

    def on_episode_end(self) -> None:
        pass


def test_openpi_runtime_drives_the_tabletop_through_rth(server):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    env = TabletopForOpenpi(seed=7)
    counter = StepCounter()
    openpi_runtime.Runtime(env, policy_agent.PolicyAgent(policy), [counter], max_hz=0, num_episodes=1, max_episode_steps=30).run()
    assert counter.episodes == 1 and 1 <= counter.steps <= 30
    session = policy.get_server_metadata()["session_id"]
    assert http_json(server, "GET", f"/v1/sessions/{session}")["step_index"] == counter.steps
    env.env.close()


@contextmanager
def raw_connection(server):
    with websockets.sync.client.connect(f"ws://127.0.0.1:{server.openpi_port}", compression=None, max_size=None) as ws:
        msgpack_numpy.unpackb(ws.recv())  # the metadata
        yield ws


def test_bad_observations_get_a_text_error_and_the_connection_stays_usable(server, frame):
    with raw_connection(server) as ws:
        send_bad_observations(ws, frame)


def send_bad_observations(ws, frame):
    cases = [
        ({"observation/image": frame.astype(np.float32), "prompt": TASK}, "dtype <f4"),
        ({"observation/image": frame}, "prompt is missing"),
        ({"prompt": TASK}, "no image under observation/image"),
        ({"observation/image": frame[:, :, :2].copy(), "prompt": TASK}, "not an RGB image"),
        ({"observation/image": frame, "prompt": ""}, "task"),
    ]
    for obs, expected in cases:
        ws.send(msgpack_numpy.packb({"observation/state": HOME_STATE, **obs}))
        reply = ws.recv()
        assert isinstance(reply, str) and expected in reply, (expected, reply)
    ws.send(b"\xc1 not msgpack")
    assert "msgpack" in ws.recv()
    ws.send("a text frame")
    assert "binary" in ws.recv()
    ws.send(msgpack_numpy.packb({"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK}))
    reply = msgpack_numpy.unpackb(ws.recv())
    assert reply["actions"].shape == (1, 8)


def metric(server, name: str) -> float:
    metrics = urllib.request.urlopen(server.http_url + "/metrics", timeout=10).read().decode()
    return float(next(line for line in metrics.splitlines() if line.startswith(name + " ")).split()[-1])


def payload_too_large_count(server) -> float:
    return metric(server, 'rth_errors_total{code="payload_too_large"}')


def test_a_50_mb_frame_closes_the_connection_with_1009_and_the_server_goes_on(server, frame):
    before = payload_too_large_count(server)
    huge = np.zeros((4096, 4096, 3), np.uint8)  # 50 MB, over the 8 MiB default limit
    with raw_connection(server) as ws, pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
        # The server may close while the frame is still being sent.
        ws.send(msgpack_numpy.packb({"observation/image": huge, "prompt": TASK}))
        ws.recv()
    # The close frame usually arrives; on a loaded machine the connection can be
    # reset before the client reads it, but the server counts the refusal either way.
    if closed.value.rcvd is not None:
        assert closed.value.rcvd.code == 1009 and "bytes a message" in closed.value.rcvd.reason
    assert payload_too_large_count(server) == before + 1
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    assert policy.infer({"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK})["actions"].shape == (1, 8)
    assert metric(server, "rth_openpi_connections") >= 1


def test_api_keys_as_openpi_sends_them(tmp_path, frame):
    port = free_port()
    args = ("--openpi-addr", f"127.0.0.1:{port}", "--auth-tokens", "s3cret")
    with running_server(tmp_path, args, token="s3cret"):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            WebsocketClientPolicy(host="127.0.0.1", port=port)
        assert refused.value.response.status_code == 401
        policy = WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="s3cret")
        assert policy.infer({"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK})["actions"].shape == (1, 8)


def test_a_checkpoint_that_reads_the_robot_state_gets_observation_state(tmp_path, frame):
    import subprocess

    from rth_client.binaries import find_binary
    from rth_client.dataset import STATE_NAMES

    rth_models = find_binary("rth-models", "RTH_MODELS_BIN", profiles=("debug",), search_path=False)
    checkpoint = tmp_path / "reads-state"
    subprocess.run([str(rth_models), "init", "--out", str(checkpoint), "--state-names", ",".join(STATE_NAMES)], check=True, capture_output=True)
    port = free_port()
    with running_server(tmp_path, ("--checkpoint", str(checkpoint), "--openpi-addr", f"127.0.0.1:{port}")) as server:
        server.openpi_port = port
        policy = WebsocketClientPolicy(host="127.0.0.1", port=port)
        meta = policy.get_server_metadata()
        assert meta["state_names"] == STATE_NAMES and meta["state_keys"][0] == "observation/state"
        out = policy.infer({"observation/image": frame, "observation/state": np.array([0, 0, 0.25, 0, -1], np.float32), "prompt": TASK})
        assert out["actions"].shape == (1, 8)
        with raw_connection(server) as ws:
            for state, expected in [(None, 'state: is missing: the model reads the robot state (hand_x, hand_y, hand_z, hand_yaw, gripper); send it under "observation/state" as 5 numbers'), (np.zeros(3), "state: has 3 values"), (np.zeros(5, np.int64), "float32 or float64")]:
                obs = {"observation/image": frame, "prompt": TASK}
                if state is not None:
                    obs["observation/state"] = state
                ws.send(msgpack_numpy.packb(obs))
                reply = ws.recv()
                assert isinstance(reply, str) and expected in reply, (expected, reply)
