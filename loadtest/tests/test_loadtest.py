"""The load test against the real server on 127.0.0.1, in a tiny configuration."""

import json

import pytest

from rth_client.testing import free_port
from rth_loadtest.main import RobotConfig, is_loopback, main, parse_robots, run_fleet, summarize, table, verdict


def test_a_tiny_run_writes_its_report(server, tmp_path, capsys):
    out = tmp_path / "report"
    code = main(["--server", server.target, "--robots", "1,2", "--duration", "2", "--max-steps", "5", "--hz", "20", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "report.json").read_text())
    assert report["checkpoint"] == {"name": "rth-tabletop", "trained": True}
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
    assert "| 2 |" in (out / "report.md").read_text()
    assert "UNTRAINED" not in capsys.readouterr().out


def test_an_unreachable_server_is_counted_as_errors_not_a_hang():
    cfg = RobotConfig(0, f"127.0.0.1:{free_port()}", ["pick the red cube"], 1.0, 0, 3, 0.0, "async", True, False, 0, 1.0)
    summary = summarize(run_fleet(2, cfg))
    assert summary["steps"] == 0
    assert summary["errors"] == {"UNAVAILABLE": 2}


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
