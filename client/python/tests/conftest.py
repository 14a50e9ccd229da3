"""Shared fixtures: the real rth-server binary on 127.0.0.1."""

import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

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
    client.http_url = f"http://127.0.0.1:{http_port}"
    yield client
    client.close()
    proc.terminate()
    proc.wait(timeout=10)


@pytest.fixture(scope="session")
def rth_models_bin() -> Path:
    binary = Path(os.environ.get("RTH_MODELS_BIN", REPO / "target" / "debug" / "rth-models"))
    if not binary.is_file():
        pytest.fail(f"{binary} is missing: build it with `cargo build --workspace --bins` (test.sh does)")
    return binary
