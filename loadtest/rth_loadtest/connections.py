"""Hostile connections against a fresh rth-server on 127.0.0.1: idle sockets past
the connection cap, slowloris headers, a stalled body, a trickled HTTP/2 preface.
Prints how the server answered each and how long it took to close them.

    rth-connection-probe [--connections 400] [--max-connections 256] [--timeout-secs 5]
"""

from __future__ import annotations

import argparse
import platform
import select
import socket
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field

from rth_client.testing import running_server

# Every scenario stops by itself after this long.
SCENARIO_LIMIT_S = 60.0


@dataclass
class Outcome:
    opened: int = 0
    answers: dict[str, int] = field(default_factory=dict)
    closed_after_s: list[float] = field(default_factory=list)
    still_open: int = 0


def probe(addr: tuple[str, int], count: int, first: bytes, trickle: bytes, opened: threading.Event) -> Outcome:
    """Opens `count` connections that send `first`, then one byte of `trickle`
    per second each, and watches what the server does with them. Sets
    `opened` once all are open."""
    out = Outcome()
    socks: dict[socket.socket, dict] = {}
    start = time.monotonic()
    for _ in range(count):
        s = socket.create_connection(addr, timeout=5)
        s.setblocking(False)
        if first:
            s.sendall(first)
        socks[s] = {"sent": 0, "reply": b""}
    out.opened = len(socks)
    opened.set()
    next_byte = start + 1.0
    while socks and time.monotonic() - start < SCENARIO_LIMIT_S:
        readable, _, _ = select.select(list(socks), [], [], 0.1)
        now = time.monotonic()
        for s in readable:
            try:
                data = s.recv(65536)
            except OSError:
                data = b""
            state = socks[s]
            if data:
                state["reply"] += data
                continue
            key = describe(state["reply"])
            out.answers[key] = out.answers.get(key, 0) + 1
            if not key.startswith(REFUSED):
                out.closed_after_s.append(now - start)
            s.close()
            del socks[s]
        if trickle and now >= next_byte:
            next_byte += 1.0
            for s, state in socks.items():
                if state["sent"] < len(trickle):
                    try:
                        s.send(trickle[state["sent"] : state["sent"] + 1])
                        state["sent"] += 1
                    except OSError:
                        pass
    out.still_open = len(socks)
    for s in socks:
        s.close()
    return out


REFUSED = "refused: "


def describe(reply: bytes) -> str:
    """What the server said before it closed: a status line, a GOAWAY, or nothing."""
    if reply.startswith(b"HTTP/"):
        status = reply.split(b"\r\n", 1)[0].decode(errors="replace")
        return (REFUSED if " 503 " in status else "") + status
    # An HTTP/2 SETTINGS frame (9 bytes of header, empty) followed by a GOAWAY (type 7).
    if len(reply) >= 18 and reply[3] == 4 and reply[12] == 7:
        return REFUSED + "HTTP/2 GOAWAY"
    return "HTTP/2 frames, then closed" if reply else "closed without a reply"


def healthz(url: str) -> tuple[str, float]:
    t = time.monotonic()
    try:
        with urllib.request.urlopen(f"{url}/healthz", timeout=10) as r:
            status = str(r.status)
    except urllib.error.HTTPError as e:
        status = str(e.code)
    except OSError as e:
        status = type(e).__name__
    return status, (time.monotonic() - t) * 1000


def percentile(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))] if values else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connections", type=int, default=400, help="hostile connections per scenario")
    ap.add_argument("--max-connections", type=int, default=256, help="the server's --max-connections")
    ap.add_argument("--timeout-secs", type=int, default=5, help="the server's first-request, header and body timeouts")
    args = ap.parse_args(argv)
    if not 1 <= args.connections <= 2000:
        ap.error("--connections must be within 1..2000")
    t = str(args.timeout_secs)
    flags = ("--max-connections", str(args.max_connections), "--first-request-timeout-secs", t,
             "--header-read-timeout-secs", t, "--body-read-timeout-secs", t, "--idle-timeout-secs", str(4 * args.timeout_secs))
    scenarios = [
        ("idle TCP (nothing sent)", "http", b"", b""),
        ("slowloris headers (1 B/s)", "http", b"GET /healthz HTTP/1.1\r\n", b"x-slow: " + b"a" * 100),
        ("stalled body (1 B/s of 1000)", "http",
         b"POST /v1/label HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 1000\r\n\r\n{", b"a" * 100),
        ("HTTP/2 preface trickled (1 B/s)", "grpc", b"", b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"),
    ]
    print(f"rth-server on 127.0.0.1, {' '.join(flags)}; {args.connections} connections per scenario; "
          f"{platform.processor() or platform.machine()}, {platform.system()}")
    print("| scenario | opened | server's answers | admitted ones closed after, p50 / max s | still open | /healthz while held | /healthz after |")
    print("|---|---:|---|---:|---:|---|---|")
    for name, listener, first, trickle in scenarios:
        with tempfile.TemporaryDirectory() as work, running_server(work, extra_args=flags) as client:
            http = client.http_url.removeprefix("http://").split(":")
            port = int(http[1]) if listener == "http" else int(client.target.rsplit(":", 1)[1])
            during: list[tuple[str, float]] = []
            outcome_box: list[Outcome] = []
            opened = threading.Event()
            worker = threading.Thread(target=lambda: outcome_box.append(probe(("127.0.0.1", port), args.connections, first, trickle, opened)))
            worker.start()
            opened.wait(SCENARIO_LIMIT_S)
            time.sleep(0.5)
            during.append(healthz(client.http_url))
            worker.join()
            after = healthz(client.http_url)
            o = outcome_box[0]
            answers = ", ".join(f"{n} × {k}" for k, n in sorted(o.answers.items(), key=lambda kv: -kv[1]))
            print(f"| {name} | {o.opened} | {answers} | {percentile(o.closed_after_s, 0.5):.1f} / {max(o.closed_after_s, default=float('nan')):.1f} "
                  f"| {o.still_open} | {during[0][0]} in {during[0][1]:.0f} ms | {after[0]} in {after[1]:.0f} ms |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
