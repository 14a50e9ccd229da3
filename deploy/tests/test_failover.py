"""Session affinity and failover with real parts: two rth-server replicas behind
Debian's nginx with deploy/nginx/rth.conf, on 127.0.0.1. Each session stays on one
replica; after `kill -9` of one, its sessions continue on the other from the state
their client sends back, corrections included."""

from __future__ import annotations

import os
import re
import shutil
import signal
import ssl
import subprocess
import time
import urllib.request
from pathlib import Path

import grpc
import numpy as np
import pytest
import websockets.sync.client

from rth_client.client import RthClient, TlsFiles, pb
from rth_client.sim import HOME_STATE, TabletopEnv
from rth_client.testing import free_ports, running_server, tls_server_args, write_test_pki

DEPLOY = Path(__file__).resolve().parents[1]
TASK = "pick the red cube"
# Consistent hashing over replicas on random ports can give one replica far more of
# the ring than the other: with 8 sessions all once landed on one replica. 32 all
# land on one with probability 2 · 0.8^32 < 0.1 % even at an 80/20 split.
SESSIONS = [f"robot-{i}" for i in range(32)]
CORRECTION = "move arm up"


def nginx_binary() -> str:
    found = shutil.which("nginx") or next((p for p in ("/usr/sbin/nginx",) if os.path.exists(p)), None)
    if found is None:
        pytest.fail("nginx is missing: ./test.sh installs Debian's nginx package")
    return found


def port(address: str) -> int:
    return int(address.rsplit(":", 1)[1])


def nginx_config(work: Path, listen_grpc: int, listen_http: int, replicas, pki: Path | None) -> Path:
    """deploy/nginx as shipped (rth.conf, or rth-tls.conf with `pki`'s certificates),
    with loopback ports and paths of `work`, inside a minimal nginx.conf."""
    snippets = work / "rth"
    snippets.mkdir()
    for f in (DEPLOY / "nginx").glob("*.inc"):
        text = f.read_text()
        text = re.sub(r"server rth-(\d+):50051", lambda m: f"server 127.0.0.1:{port(replicas[int(m[1])].target)}", text)
        text = re.sub(r"server rth-(\d+):8080", lambda m: f"server 127.0.0.1:{port(replicas[int(m[1])].http_url)}", text)
        (snippets / f.name).write_text(text)
    conf = (DEPLOY / "nginx" / ("rth-tls.conf" if pki else "rth.conf")).read_text()
    conf = conf.replace("include rth/", f"include {snippets}/")
    conf = re.sub(r"listen 50051( ssl)? http2;", lambda m: f"listen 127.0.0.1:{listen_grpc}{m[1] or ''} http2;", conf)
    conf = re.sub(r"listen 8080( ssl)?;", lambda m: f"listen 127.0.0.1:{listen_http}{m[1] or ''};", conf)
    if pki:
        conf = conf.replace("/etc/rth/tls/nginx.", f"{pki}/server.").replace("/etc/rth/tls/ca.pem", f"{pki}/ca.pem")
    directives = "\n".join(line.split("#", 1)[0] for line in conf.splitlines())
    assert "/etc/" not in directives and "rth-0:" not in (snippets / "upstreams.inc").read_text()
    (work / "rth.conf").write_text(conf)
    temp = " ".join(f"{k}_temp_path {work / k};" for k in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
    user = "user root;" if os.geteuid() == 0 else ""
    main = f"""{user} daemon off; worker_processes 1; pid {work / 'nginx.pid'}; error_log {work / 'error.log'} info;
events {{ worker_connections 512; }}
http {{ access_log {work / 'access.log'}; {temp} include {work / 'rth.conf'}; }}
"""
    (work / "nginx.conf").write_text(main)
    return work / "nginx.conf"


def where(replicas, session_id: str) -> list[int]:
    """Indexes of the replicas that hold the session."""
    found = []
    for i, r in enumerate(replicas):
        if r.process.poll() is not None:
            continue
        try:
            r.stub.GetSession(pb.GetSessionRequest(session_id=session_id), timeout=5)
            found.append(i)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.NOT_FOUND:
                raise
    return found


@pytest.mark.parametrize("transport", ["plaintext", "tls"])
def test_sessions_stick_to_a_replica_and_fail_over_with_their_state(tmp_path, transport):
    """With "tls", clients reach nginx over TLS and nginx reaches the TLS replicas
    over TLS (rth-tls.conf: grpcs://, https://, their certificates checked)."""
    nginx = nginx_binary()
    env = TabletopEnv()
    frame = env.reset(TASK, 0)
    env.close()
    pki = write_test_pki(tmp_path) if transport == "tls" else None
    tls = TlsFiles(pki / "ca.pem") if pki else None
    server_args = tls_server_args(pki) if pki else ()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with running_server(tmp_path / "a", server_args, tls=tls) as a, running_server(tmp_path / "b", server_args, tls=tls) as b:
        replicas = [a, b]
        lb_grpc, lb_http = free_ports(2)
        config = nginx_config(tmp_path, lb_grpc, lb_http, replicas, pki)
        proxy = subprocess.Popen([nginx, "-c", str(config), "-e", str(tmp_path / "error.log")], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        robot = RthClient(f"127.0.0.1:{lb_grpc}", tls=tls)
        try:
            deadline = time.time() + 20
            while True:
                try:
                    robot.model_info()
                    break
                except grpc.RpcError:
                    if proxy.poll() is not None or time.time() > deadline:
                        pytest.fail(f"nginx did not come up: {(tmp_path / 'error.log').read_text()[-2000:]}")
                    time.sleep(0.2)
            # openpi clients' websockets pass through nginx: the server's msgpack
            # metadata map arrives first.
            scheme, context = ("wss", ssl.create_default_context(cafile=str(pki / "ca.pem"))) if pki else ("ws", None)
            with websockets.sync.client.connect(f"{scheme}://127.0.0.1:{lb_http}/v1/openpi", max_size=None, ssl=context) as ws:
                hello = ws.recv(timeout=10)
                assert isinstance(hello, bytes) and (0x80 <= hello[0] <= 0x8F or hello[0] == 0xDE)
            # The HTTP API through nginx, as a probe or curl would reach it.
            with urllib.request.urlopen(f"{'https' if pki else 'http'}://127.0.0.1:{lb_http}/readyz", timeout=10, context=context) as r:
                assert r.read() == b"ready\n"

            for round_ in range(3):
                for i, s in enumerate(SESSIONS):
                    # A sync step's reply carries the motion it predicted; an async
                    # one's comes before its next motion is decoded and carries none.
                    mode = "sync" if round_ == 2 and i % 2 == 0 else "async"
                    robot.step(frame, TASK, session_id=s, episode_id="e1", mode=mode, state=HOME_STATE)
            homes = {s: where(replicas, s) for s in SESSIONS}
            assert all(len(h) == 1 for h in homes.values()), f"each session lives on one replica: {homes}"
            assert {h[0] for h in homes.values()} == {0, 1}, f"the hash spreads sessions over both replicas: {homes}"
            victim = 0
            moved = [s for s in SESSIONS if homes[s] == [victim]]
            stayed = [s for s in SESSIONS if homes[s] != [victim]]
            corrected = moved[0]
            robot.set_correction(corrected, CORRECTION, expire_after_steps=10)
            # The robot learns of a correction from its next reply's state.
            assert robot.step(frame, TASK, session_id=corrected, episode_id="e1", state=HOME_STATE).correction_active
            last_motion = {s: robot.states[s].next_motion for s in SESSIONS}

            os.kill(replicas[victim].process.pid, signal.SIGKILL)
            replicas[victim].process.wait(timeout=10)

            failed, after = 0, {}
            for _ in range(3):
                for s in SESSIONS:
                    try:
                        after.setdefault(s, []).append(robot.step(frame, TASK, session_id=s, episode_id="e1", state=HOME_STATE))
                    except grpc.RpcError:
                        failed += 1
            print(f"\nfailover: {3 * len(SESSIONS) + 1} steps before the kill, {sum(map(len, after.values()))} after, "
                  f"{failed} failed, {len(moved)} sessions moved, {len(stayed)} stayed")
            assert failed == 0, "no step fails: none was in flight at the kill"
            for s in SESSIONS:
                start = 4 if s == corrected else 3
                assert [r.step_index for r in after[s]] == [start, start + 1, start + 2], f"{s}: the step index continues"
                assert where(replicas, s) == [1], f"{s} is served by the survivor"
            carried = [s for s in moved if s != corrected and last_motion[s]]
            replanned = [s for s in moved if s != corrected and not last_motion[s]]
            assert carried and replanned, f"both kinds of state moved: {last_motion}"
            for s in carried:
                assert after[s][0].motion_used == last_motion[s], f"{s}: the motion predicted before the kill is used"
            for s in replanned:
                assert after[s][0].timings["model_rounds"] == 2, f"{s}: no motion carried, so the survivor predicts it first"
                assert after[s][0].motion_used == after[s][0].predicted_motion != ""
            assert all(r.correction_active and r.motion_used == CORRECTION for r in after[corrected]), "the correction moved with its session"
            assert robot.states[corrected].correction.steps_left == 10 - 4
        finally:
            robot.close()
            proxy.terminate()
            proxy.wait(timeout=10)
