"""Shared fixtures: the real rth-server binary on 127.0.0.1."""

from pathlib import Path

import pytest

from rth_client.binaries import find_binary
from rth_client.testing import running_server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with running_server(tmp_path_factory.mktemp("rth")) as client:
        yield client


@pytest.fixture(scope="session")
def rth_models_bin() -> Path:
    try:
        return find_binary("rth-models", "RTH_MODELS_BIN", profiles=("debug",), search_path=False)
    except FileNotFoundError as e:
        pytest.fail(str(e))
