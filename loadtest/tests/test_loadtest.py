"""The load test against the real server on 127.0.0.1, in a tiny configuration."""

import json

import pytest

from rth_client.client import TlsFiles
from rth_client.testing import free_port, running_server, tls_server_args, write_test_pki
from rth_loadtest.main import RobotConfig, is_loopback, main, parse_robots, run_fleet, summarize, table, verdict


def test_a_tiny_run_writes_its_report(server, tmp_path, capsys):
    out = tmp_path / "report"
    code = main(["--server", server.target, "--robots", "1,2", "--duration", "2", "--max-steps", "5", "--hz", "20", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["checkpoint"] == {"name": "rth-tabletop", "trained": True}
    assert report["config"]["overlap"] is True and report["config"]["forecast_state"] is True
    by_k = {r["robots"]: r for r in report["results"]}
    assert set(by_k) == {1, 2}
    for k, r in by_k.items():
        assert r["steps"] > 0 and r["errors"] == {} and r["episodes"] >= k
        assert 0 < r["client_latency_ms"]["p50"] <= r["client_latency_ms"]["p95"] <= r["client_latency_ms"]["p99"]
        # An async step's action decodes alone unless robots overlap (action first).
        assert r["batch_size"]["max"] >= 1, "every step ran in a decode batch"
        assert sum(r["batch_size"]["histogram"].values()) == r["steps"]
        assert len(report["steps"][str(k)]["rows"]) == r["steps"]
    assert (out / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| 2 |" in (out / "report.md").read_text() and "overlap on, state forecast" in (out / "report.md").read_text()
    assert "UNTRAINED" not in capsys.readouterr().out


def test_an_unreachable_server_is_counted_as_errors_not_a_hang():
    cfg = RobotConfig(0, f"127.0.0.1:{free_port()}", ["pick the red cube"], 1.0, 0, 3, 0.0, "async", True, False, 0, 1.0)
    summary = summarize(run_fleet(2, cfg))
    assert summary["steps"] == 0
    assert summary["errors"] == {"UNAVAILABLE": 2}


def test_robots_reach_a_tls_server_with_a_token(tmp_path, capsys):
    pki = write_test_pki(tmp_path)
    tokens = tmp_path / "tokens"
    tokens.write_text("fleet-secret\n")
    # As in conftest: a slow machine must not turn this into an admission test.
    args = (*tls_server_args(pki), "--auth-tokens-file", str(tokens), "--max-queue-wait-ms", "30000")
    with running_server(tmp_path, args, tls=TlsFiles(pki / "ca.pem"), token="fleet-secret") as server:
        out = tmp_path / "report"
        flags = ["--server", server.target, "--tls-ca", str(pki / "ca.pem"), "--token", "fleet-secret"]
        code = main([*flags, "--robots", "2", "--duration", "2", "--max-steps", "3", "--hz", "20", "--no-forecast-state", "--out", str(out)])
        assert code == 0
        report = json.loads((out / "report.json").read_text())
        assert report["config"]["forecast_state"] is False and "state forecast" not in (out / "report.md").read_text()
        assert report["results"][0]["steps"] > 0 and report["results"][0]["errors"] == {}
        assert report["config"]["tls"] is True and "fleet-secret" not in (out / "report.json").read_text()

    # Plaintext to the TLS port: grpc redials after the server's GOAWAY until the
    # deadline; the run ends with one line that says so, it does not hang.
    with running_server(tmp_path, tls_server_args(pki), tls=TlsFiles(pki / "ca.pem")) as server:
        code = main(["--server", server.target, "--robots", "1", "--duration", "1", "--step-timeout", "2", "--out", str(tmp_path / "plain")])
        err = capsys.readouterr().err
        assert code == 2 and ("cannot reach the rth server" in err or "did not answer in time" in err), err


def test_arguments_are_validated():
    assert is_loopback("127.0.0.1:50051") and is_loopback("localhost:1") and is_loopback("[::1]:5")
    assert not is_loopback("10.0.0.2:50051") and not is_loopback("example.com:50051")
    assert parse_robots("1,4,16") == [1, 4, 16]
    with pytest.raises(Exception, match="--robots"):
        parse_robots("0")
    with pytest.raises(SystemExit):
        main(["--server", "10.1.2.3:50051"])


def fake_run(robots: int, steps: int, wall_s: float) -> dict:
    rows = [[i / 10, 5.0, 1.0, 3.0, 2] for i in range(steps)]
    return {"robots": robots, "wall_s": wall_s, "steps": rows, "episodes": [], "errors": {}}


def test_a_fleet_below_its_target_rate_is_reported_as_behind():
    kept = summarize(fake_run(1, 100, 10.0), hz=10)  # 10 of 10 steps/s
    behind = summarize(fake_run(16, 599, 10.0), hz=10)  # 59.9 of 160
    assert kept["kept_up"] is True and kept["target_steps_per_s"] == 10
    assert behind["kept_up"] is False and behind["target_steps_per_s"] == 160
    md = table([kept, behind])
    assert "| 59.9 of 160 (37 %) **fell behind** |" in md and "| 10.0 of 10 (100 %) |" in md
    assert "Overloaded" in verdict([kept, behind]) and "K=16 (59.9 of 160 steps/s)" in verdict([kept, behind])
    assert "Every robot count" in verdict([kept])
    assert "no target" in verdict([summarize(fake_run(1, 5, 1.0), hz=0)]).lower()
