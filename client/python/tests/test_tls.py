"""TLS end to end: a server started with --tls-cert/--tls-key (and --tls-client-ca),
certificates from `trustme`, reached by the Python client, `rth-run`, the real grpcurl
and curl as the README shows them; plaintext to the TLS ports fails clearly."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import grpc
import pytest

from rth_client.client import RthClient, TlsFiles
from rth_client.run import main as rth_run
from rth_client.sim import HOME_STATE, TabletopEnv
from rth_client.testing import running_server, tls_server_args, write_test_pki

FRAME_PNG = Path(__file__).resolve().parents[3] / "models" / "tests" / "fixtures" / "sim-pick-seed0.png"
GRPCURL = shutil.which("grpcurl", path=str(Path(sys.executable).parent)) or shutil.which("grpcurl")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return write_test_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def server(tmp_path_factory, pki):
    with running_server(tmp_path_factory.mktemp("tls"), tls_server_args(pki), tls=TlsFiles(pki / "ca.pem")) as client:
        yield client


def grpc_port(server) -> str:
    return server.target.rsplit(":", 1)[1]


def test_the_python_client_steps_over_tls(server):
    env = TabletopEnv()
    frame = env.reset("pick the red cube", 0)
    r = server.step(frame, "pick the red cube", session_id="tls-py", state=HOME_STATE)
    assert len(r.action) == 8 and r.step_index == 0
    env.close()


def test_rth_run_takes_the_tls_flags(server, pki, tmp_path):
    out = tmp_path / "run.json"
    code = rth_run(["--server", server.target, "--tls-ca", str(pki / "ca.pem"), "--episodes", "1", "--max-steps", "3", "--hz", "0", "--json", str(out)])
    assert code == 0
    assert json.loads(out.read_text())[0]["steps"] >= 1


@pytest.mark.skipif(GRPCURL is None or shutil.which("curl") is None, reason="grpcurl and curl come with ./test.sh")
def test_grpcurl_and_curl_as_the_readme_shows(server, pki):
    import base64

    frame = base64.b64encode(FRAME_PNG.read_bytes()).decode()
    body = json.dumps({"session_id": "tls-cli", "task": "pick the red cube", "state": list(HOME_STATE), "frame": {"encoded": frame}})
    out = subprocess.run([GRPCURL, "-cacert", str(pki / "ca.pem"), "-d", body, f"127.0.0.1:{grpc_port(server)}", "rth.v1.Policy/Step"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert len(json.loads(out.stdout)["action"]) == 8
    out = subprocess.run(["curl", "-s", "--cacert", str(pki / "ca.pem"), f"{server.http_url}/v1/model"], capture_output=True, text=True, timeout=30)
    assert json.loads(out.stdout)["trained"] is True
    # Plaintext to the TLS ports: curl gets a 400 that says so; grpcurl -plaintext fails.
    plain = server.http_url.replace("https://", "http://")
    out = subprocess.run(["curl", "-s", "-w", "\n%{http_code}", f"{plain}/healthz"], capture_output=True, text=True, timeout=30)
    assert out.stdout.endswith("400") and "speaks TLS" in out.stdout
    # grpc-go redials after the GOAWAY until its connect timeout; bound it.
    plaintext = [GRPCURL, "-plaintext", "-connect-timeout", "3", "-max-time", "5", f"127.0.0.1:{grpc_port(server)}", "list"]
    out = subprocess.run(plaintext, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0


def test_the_rust_cli_connects_over_tls(server, pki):
    from rth_client.binaries import find_binary

    cli = find_binary("rth-client", "RTH_CLIENT_BIN", profiles=("debug",), search_path=False)
    out = subprocess.run([str(cli), "--server", f"https://127.0.0.1:{grpc_port(server)}", "--tls-ca", str(pki / "ca.pem"), "model"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["trained"] is True


def test_a_plaintext_client_is_refused(server):
    # The server answers the plaintext preface with a GOAWAY that says "this port
    # speaks TLS" (grpc logs it); the channel keeps reconnecting until the deadline.
    plain = RthClient(server.target, timeout=2)
    with pytest.raises(grpc.RpcError) as err:
        plain.model_info()
    assert err.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    plain.close()


def test_client_certificates_are_required_with_a_client_ca(tmp_path, pki):
    with_cert = TlsFiles(pki / "ca.pem", cert=pki / "client.pem", key=pki / "client.key")
    with running_server(tmp_path, tls_server_args(pki, client_ca=True), tls=with_cert) as client:
        assert client.model_info().trained
        anonymous = RthClient(client.target, timeout=5, tls=TlsFiles(pki / "ca.pem"))
        with pytest.raises(grpc.RpcError) as err:
            anonymous.model_info()
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        anonymous.close()
