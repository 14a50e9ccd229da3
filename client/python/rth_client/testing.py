"""Start the real rth-server binary on 127.0.0.1 for tests and local tools."""

from __future__ import annotations

import socket
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

from .binaries import find_binary


def free_ports(count: int) -> list[int]:
    """`count` distinct loopback ports that were free a moment ago: all are held
    open together while chosen, so two of them are never the same port."""
    sockets = [socket.socket() for _ in range(count)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def free_port() -> int:
    return free_ports(1)[0]


# A chosen port can be taken (by another process's outgoing connection) before the
# server binds it; the server then exits naming the listener it could not bind.
START_ATTEMPTS = 3


def server_binary() -> Path:
    """$RTH_SERVER_BIN, else the checkout's debug build (what test.sh builds)."""
    return find_binary("rth-server", "RTH_SERVER_BIN", profiles=("debug",), search_path=False)


def write_test_pki(directory: Path) -> Path:
    """A CA (ca.pem), a server certificate for 127.0.0.1, localhost and rth-server
    (the name deploy/nginx/rth-tls.conf checks replicas against; server.pem,
    server.key) and a client certificate (client.pem, client.key) from `trustme`,
    as PEM files in `directory`, for TLS tests; returns `directory`."""
    import trustme

    d = Path(directory)
    ca = trustme.CA()
    server = ca.issue_cert("127.0.0.1", "localhost", "rth-server")
    client = ca.issue_cert("robot-7")
    ca.cert_pem.write_to_path(d / "ca.pem")
    for name, cert in (("server", server), ("client", client)):
        cert.private_key_pem.write_to_path(d / f"{name}.key")
        (d / f"{name}.pem").write_bytes(b"".join(p.bytes() for p in cert.cert_chain_pems))
    return d


def tls_server_args(pki: Path, client_ca: bool = False) -> tuple[str, ...]:
    """rth-server flags for TLS with the certificates of `write_test_pki`."""
    args = ("--tls-cert", str(Path(pki) / "server.pem"), "--tls-key", str(Path(pki) / "server.key"))
    return args + (("--tls-client-ca", str(Path(pki) / "ca.pem")) if client_ca else ())


@contextmanager
def running_server(workdir: Path, extra_args: tuple[str, ...] = (), ready_timeout: float = 60.0, token: str | None = None, tls=None):
    """Yields an RthClient connected to a fresh server (with `token`, for a server
    started with --auth-tokens; over TLS with `tls`, a `TlsFiles`, for one started
    with --tls-cert); `client.http_url` is its HTTP address, `client.process` the
    server's Popen.
    The server's log goes to workdir/server.log; corrections to workdir/corrections.rthc."""
    from .client import RthClient

    for attempt in range(1, START_ATTEMPTS + 1):
        grpc_port, http_port = free_ports(2)
        log = open(Path(workdir) / "server.log", "wb")
        args = [str(server_binary()), "--grpc-addr", f"127.0.0.1:{grpc_port}", "--http-addr", f"127.0.0.1:{http_port}"]
        args += ["--corrections", str(Path(workdir) / "corrections.rthc"), *extra_args]
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
        client = RthClient(f"127.0.0.1:{grpc_port}", token=token, tls=tls)
        client.http_url = f"{'https' if tls else 'http'}://127.0.0.1:{http_port}"
        client.process = proc
        try:
            _wait_until_serving(client, proc, Path(workdir) / "server.log", ready_timeout)
        except PortTaken:
            _stop(client, proc, log)
            if attempt == START_ATTEMPTS:
                raise RuntimeError(f"rth-server could not bind its ports {START_ATTEMPTS} times; see {workdir}/server.log")
            continue
        except BaseException:
            _stop(client, proc, log)
            raise
        break
    try:
        yield client
    finally:
        _stop(client, proc, log)


class PortTaken(Exception):
    """The server exited because a port chosen for it was taken meanwhile."""


def _wait_until_serving(client, proc: subprocess.Popen, log_path: Path, ready_timeout: float) -> None:
    deadline = time.time() + ready_timeout
    while True:
        try:
            client.model_info()
            return
        except Exception:
            if proc.poll() is not None:
                if "Address already in use" in log_path.read_text(errors="replace"):
                    raise PortTaken() from None
                raise RuntimeError(f"rth-server exited with {proc.returncode}; see {log_path}")
            if time.time() > deadline:
                raise
            time.sleep(0.2)


def _stop(client, proc: subprocess.Popen, log) -> None:
    client.close()
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()
