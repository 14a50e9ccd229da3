"""Opens many `wss://` connections to a TLS rth-server with websockets' sync
client (what openpi-client uses) and counts the ones that fail, alternating
between the openpi port and the HTTP port's /v1/openpi. Bounded, loopback only.

    .venv-openpi/bin/python client/python/tests-openpi/wss_connect_stress.py [--connects 1000]

The sync client reads the socket on a background thread while the caller
writes; a TLS 1.3 session ticket arriving as it writes its request raced
inside OpenSSL: handshake timeouts, or a run that ends in glibc's "corrupted"
heap message. This is how README's figures for the server sending no tickets
were measured; set RTH_SERVER_BIN to compare two server builds.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import websockets.sync.client

from rth_client.client import TlsFiles
from rth_client.testing import free_port, running_server, tls_server_args, write_test_pki


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connects", type=int, default=1000, help="connections to open (default 1000)")
    parser.add_argument("--timeout", type=float, default=2.0, help="seconds each open may take (default 2)")
    args = parser.parse_args()
    workdir = Path(tempfile.mkdtemp(prefix="rth-wss-stress-"))
    pki = write_test_pki(workdir)
    os.environ["SSL_CERT_FILE"] = str(pki / "ca.pem")
    port = free_port()
    server_args = (*tls_server_args(pki), "--openpi-addr", f"127.0.0.1:{port}")
    failed = 0
    with running_server(workdir, server_args, tls=TlsFiles(pki / "ca.pem")) as client:
        urls = [f"wss://127.0.0.1:{port}", client.http_url.replace("https://", "wss://") + "/v1/openpi"]
        started = time.time()
        for i in range(args.connects):
            try:
                with websockets.sync.client.connect(urls[i % 2], compression=None, max_size=None, open_timeout=args.timeout) as ws:
                    ws.recv(timeout=args.timeout)  # the server's metadata
            except Exception as e:  # every failure counts; say which
                failed += 1
                print(f"connect {i}: {type(e).__name__}: {e}", flush=True)
            if (i + 1) % 100 == 0:
                print(f"{i + 1} of {args.connects} connects, {failed} failed", flush=True)
    print(f"{failed} of {args.connects} connects failed in {time.time() - started:.1f} s")


if __name__ == "__main__":
    main()
