"""openpi-client against rth-server serving a PaliGemma checkpoint: the tiny
random (UNTRAINED) fixture in models/tests/fixtures/paligemma-tiny, made by
transformers. The websocket protocol, modes and corrections are the same as
for the tabletop model; the model behind them is the PaliGemma backend."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from rth_client.testing import free_port, running_server

FIXTURE = Path(__file__).resolve().parents[3] / "models" / "tests" / "fixtures" / "paligemma-tiny"
TASK = "pick the red cube"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    args = ("--checkpoint", str(FIXTURE), "--openpi-addr", f"127.0.0.1:{port}")
    with running_server(tmp_path_factory.mktemp("openpi-paligemma"), args) as client:
        client.openpi_port = port
        yield client


@pytest.fixture(scope="module")
def frame():
    return np.asarray(Image.open(FIXTURE / "image0.png").convert("RGB"))


def test_paligemma_metadata_and_async_steps(server, frame):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    meta = policy.get_server_metadata()
    assert meta["server"] == "rth" and meta["trained"] is False
    assert meta["action_dim"] == 8
    # A pixels-only checkpoint lists no state keys: no state is sent.
    first = policy.infer({"observation/image": frame, "prompt": TASK})
    second = policy.infer({"observation/image": frame, "prompt": TASK})
    assert first["actions"].shape == (1, 8) and first["actions"].dtype == np.float32
    assert first["predicted_motion"] and second["motion_used"] == first["predicted_motion"]


def test_paligemma_sync_and_flat_modes(server, frame):
    policy = WebsocketClientPolicy(host="127.0.0.1", port=server.openpi_port)
    for mode in ("sync", "flat"):
        out = policy.infer({"observation/image": frame, "prompt": TASK, "mode": mode})
        assert out["mode"] == mode and out["actions"].shape == (1, 8)
        assert bool(out["motion_used"]) == (mode == "sync")
