"""The monitoring in deploy/ works against a real Prometheus (Debian's package):
the scrape config and alert rules load, and every panel expression of the
Grafana board returns data from a running rth-server."""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml

from rth_client.testing import free_port, running_server
from rth_client.sim import HOME_STATE

DEPLOY = Path(__file__).resolve().parents[1]
TASK = "pick the red cube"


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is missing: ./test.sh installs Debian's prometheus package")
    return path


def test_promtool_accepts_the_config_and_rules():
    promtool = tool("promtool")
    subprocess.run([promtool, "check", "config", str(DEPLOY / "prometheus" / "prometheus.yml")], check=True, capture_output=True)
    subprocess.run([promtool, "check", "rules", str(DEPLOY / "prometheus" / "rules.yml")], check=True, capture_output=True)


def test_hadolint_accepts_the_dockerfile():
    hadolint = Path(__file__).resolve().parents[2] / ".venv" / "bin" / "hadolint"
    if not hadolint.is_file():
        pytest.fail(f"{hadolint} is missing: ./test.sh installs deploy/requirements-test.txt")
    out = subprocess.run([str(hadolint), str(DEPLOY / "Dockerfile")], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def panel_queries() -> list[tuple[str, str]]:
    board = json.loads((DEPLOY / "grafana" / "rth.json").read_text())
    return [(p["title"], t["expr"]) for p in board["panels"] for t in p["targets"]]


def as_prometheus_query(expr: str) -> str:
    """What Grafana sends for "All" on both variables, over a short window."""
    return expr.replace("$job", ".+").replace("$instance", ".+").replace("$__rate_interval", "20s")


def query(base: str, path: str, **params) -> dict:
    url = f"{base}{path}?{urllib.parse.urlencode(params, doseq=True)}"
    with urllib.request.urlopen(url, timeout=5) as r:
        body = json.loads(r.read())
    assert body["status"] == "success", body
    return body["data"]


@contextlib.contextmanager
def prometheus_scraping(http: str, work: Path):
    """A real Prometheus on 127.0.0.1 scraping the rth HTTP address `http` every
    second with deploy/'s config and rules; yields (its base URL, its process)."""
    config = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    config["global"] = {"scrape_interval": "1s", "evaluation_interval": "1s"}
    config["scrape_configs"][0]["static_configs"] = [{"targets": [http]}]
    config["rule_files"] = [str(DEPLOY / "prometheus" / "rules.yml")]
    (work / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    log = open(work / "prometheus.log", "wb")
    proc = subprocess.Popen(
        [tool("prometheus"), f"--config.file={work / 'prometheus.yml'}", f"--storage.tsdb.path={work / 'tsdb'}",
         f"--web.listen-address=127.0.0.1:{port}"],
        stdout=log, stderr=subprocess.STDOUT,
    )
    try:
        yield f"http://127.0.0.1:{port}", proc
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        log.close()


def scrapes(base: str) -> int:
    try:
        up = query(base, "/api/v1/query", query='count_over_time(up{job="rth"}[1m])')["result"]
        return int(float(up[0]["value"][1])) if up else 0
    except OSError:
        return 0  # not listening yet


@pytest.fixture(scope="module")
def prometheus_on_rth(tmp_path_factory):
    """rth-server and Prometheus on 127.0.0.1, Prometheus scraping it every second
    with deploy/'s config and rules, after steps in every mode, a correction and an error."""
    work = tmp_path_factory.mktemp("prom")
    with running_server(work) as client, prometheus_scraping(client.http_url.removeprefix("http://"), work) as (base, proc):
        frame = np.zeros((96, 96, 3), np.uint8)
        deadline = time.time() + 60
        while scrapes(base) < 6:  # rate() needs samples before and after the steps
            if proc.poll() is not None or time.time() > deadline:
                pytest.fail(f"Prometheus did not scrape rth; see {work / 'prometheus.log'}")
            for mode in ["async", "sync", "flat"]:
                client.step(frame, TASK, session_id=f"s-{mode}", mode=mode, state=HOME_STATE)
            client.set_correction("s-async", "move arm forward", expire_after_steps=1)
            client.step(frame, TASK, session_id="s-async", state=HOME_STATE)
            try:
                client.step(frame, "", session_id="s-bad", state=HOME_STATE)  # an invalid_argument error
            except Exception:
                pass
            time.sleep(0.5)
        yield base


def test_prometheus_step_latency_quantiles_match_the_steps(tmp_path):
    """The step-duration buckets are fine enough that Prometheus's p50 and p99
    are within 10 % of the same steps' own durations (each reply's
    timings.total_ms, from the request's arrival to its reply). The client
    measures more: the gRPC transport, about 2 ms here for the Python client."""
    with running_server(tmp_path) as client, prometheus_scraping(client.http_url.removeprefix("http://"), tmp_path) as (base, proc):
        frame = np.zeros((96, 96, 3), np.uint8)
        steps = [client.step(frame, TASK, session_id="q-sync", mode="sync", state=HOME_STATE) for _ in range(200)]
        server_ms = sorted(r.timings["total_ms"] for r in steps)
        client_ms = sorted(r.client_ms for r in steps)
        seen = scrapes(base)
        deadline = time.time() + 60
        while scrapes(base) < seen + 2:  # a scrape after the last step
            assert proc.poll() is None and time.time() < deadline, f"Prometheus did not scrape rth; see {tmp_path / 'prometheus.log'}"
            time.sleep(0.5)
        for q in [0.5, 0.99]:
            expr = f'histogram_quantile({q}, sum by (le) (rth_step_duration_seconds_bucket{{mode="sync"}}))'
            result = query(base, "/api/v1/query", query=expr)["result"]
            from_prometheus = float(result[0]["value"][1]) * 1e3
            rank = round((len(steps) - 1) * q)
            print(f"p{round(q * 100)}: Prometheus {from_prometheus:.2f} ms, steps {server_ms[rank]:.2f} ms, client {client_ms[rank]:.2f} ms")
            assert abs(from_prometheus - server_ms[rank]) <= 0.1 * server_ms[rank], (
                f"p{round(q * 100)}: Prometheus {from_prometheus:.2f} ms, the steps themselves {server_ms[rank]:.2f} ms"
            )


@pytest.mark.parametrize("title, expr", panel_queries())
def test_every_dashboard_panel_returns_data(prometheus_on_rth, title, expr):
    result = query(prometheus_on_rth, "/api/v1/query", query=as_prometheus_query(expr))["result"]
    values = [float(r["value"][1]) for r in result]
    assert any(math.isfinite(v) for v in values), f"panel {title!r}: {expr} returned {result}"


def test_the_dashboard_variables_find_the_replica(prometheus_on_rth):
    jobs = query(prometheus_on_rth, "/api/v1/label/job/values", **{"match[]": "rth_ready"})
    assert jobs == ["rth"]


def test_the_alert_rules_evaluate(prometheus_on_rth):
    rules = [r for g in query(prometheus_on_rth, "/api/v1/rules")["groups"] for r in g["rules"]]
    assert {r["name"] for r in rules} == {"RthStepLatencyHigh", "RthRejectingSteps", "RthDeadlineDrops", "RthInternalErrors", "RthNotReady"}
    deadline = time.time() + 10
    while any(r.get("lastEvaluation", "").startswith("0001") for r in rules) and time.time() < deadline:
        time.sleep(0.5)
        rules = [r for g in query(prometheus_on_rth, "/api/v1/rules")["groups"] for r in g["rules"]]
    assert all(r["health"] == "ok" for r in rules), rules
    # Step latency depends on how busy this machine is: that rule may be pending
    # (its `for: 5m` has not passed) but must not fire.
    raised = [r["name"] for r in rules if r["state"] == "firing" or (r["state"] == "pending" and r["name"] != "RthStepLatencyHigh")]
    assert raised == [], f"a healthy replica raises no alert: {raised}"
