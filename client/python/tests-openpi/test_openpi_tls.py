"""The openpi websocket endpoint over TLS (`wss://`), driven by the real
`openpi-client`, against an rth-server started with --tls-cert/--tls-key and
certificates from `trustme`. openpi-client takes no TLS options: it trusts what
Python's default SSL context trusts, so the test CA reaches it through
SSL_CERT_FILE, as it would on a robot."""

from __future__ import annotations

import numpy as np
import pytest
import websockets.exceptions
import websockets.sync.client
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from rth_client.client import TlsFiles
from rth_client.sim import HOME_STATE, TabletopEnv
from rth_client.testing import free_port, running_server, tls_server_args, write_test_pki

TASK = "pick the red cube"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return write_test_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def server(tmp_path_factory, pki):
    port = free_port()
    args = (*tls_server_args(pki), "--openpi-addr", f"127.0.0.1:{port}")
    with running_server(tmp_path_factory.mktemp("openpi-tls"), args, tls=TlsFiles(pki / "ca.pem")) as client:
        client.openpi_port = port
        yield client


@pytest.fixture(scope="module")
def frame():
    env = TabletopEnv()
    yield env.reset(TASK, 0)
    env.close()


def test_websocket_client_policy_steps_over_wss(server, pki, frame, monkeypatch):
    monkeypatch.setenv("SSL_CERT_FILE", str(pki / "ca.pem"))
    policy = WebsocketClientPolicy(host=f"wss://127.0.0.1:{server.openpi_port}")
    assert policy.get_server_metadata()["trained"] is True
    obs = {"observation/image": frame, "observation/state": HOME_STATE, "prompt": TASK}
    first, second = policy.infer(obs), policy.infer(obs)
    assert first["actions"].dtype == np.float32 and first["actions"].shape == (1, 8)
    assert second["motion_used"] == first["predicted_motion"]
    # The HTTP port's /v1/openpi route speaks wss too.
    http_policy = WebsocketClientPolicy(host=server.http_url.replace("https://", "wss://") + "/v1/openpi")
    assert http_policy.infer({**obs, "mode": "flat"})["mode"] == "flat"


def test_a_server_certificate_the_client_does_not_trust_is_refused(server, monkeypatch):
    monkeypatch.delenv("SSL_CERT_FILE", raising=False)
    with pytest.raises(Exception) as err:
        websockets.sync.client.connect(f"wss://127.0.0.1:{server.openpi_port}", open_timeout=10)
    assert "CERTIFICATE_VERIFY_FAILED" in str(err.value)


def test_plaintext_ws_to_the_tls_port_gets_a_400_that_says_so(server):
    with pytest.raises(websockets.exceptions.InvalidStatus) as err:
        websockets.sync.client.connect(f"ws://127.0.0.1:{server.openpi_port}", open_timeout=10)
    response = err.value.response
    assert response.status_code == 400 and b"speaks TLS" in response.body
