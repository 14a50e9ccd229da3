"""Shared fixtures: the real rth-server binary on 127.0.0.1."""

import os
from pathlib import Path

import pytest

from rth_client.binaries import repo_root
from rth_client.testing import running_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("rth")) as client:
        yield client


@pytest.fixture(scope="session")
def rth_models_bin() -> Path:
    binary = Path(os.environ.get("RTH_MODELS_BIN", repo_root() / "target" / "debug" / "rth-models"))
    if not binary.is_file():
        pytest.fail(f"{binary} is missing: build it with `cargo build --workspace --bins` (or run ./test.sh, whose cargo test builds it)")
    return binary
