"""Closed-loop evaluation (`rth-eval`) and the scripted operator against the real server."""

import json
import subprocess
import sys
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rth_client.binaries import repo_root
from rth_client.evaluate import main, merge_reports, read_report, wilson_interval
from rth_client.operator import ScriptedOperator
from rth_client.run import run_episode
from rth_client.session import StreamingSession
from rth_client.sim import TabletopEnv
from rth_client.stubs import load
from rth_client.testing import running_server

pb, _ = load()


def test_wilson_interval_matches_known_values():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    lo, hi = wilson_interval(50, 50)
    assert abs(lo - 0.9287) < 1e-3 and abs(hi - 1.0) < 1e-12
    assert wilson_interval(0, 0) == (0.0, 1.0)


def evaluation_part(seeds, label="rth (async)"):
    """A report as rth-eval writes it, of one task, episode k on seeds[k]: even seeds succeed."""
    episodes = [
        {"task": "reach the goal", "seed": s, "success": s % 2 == 0, "steps": 40 + s if s % 2 == 0 else 500, "terminated": s % 2 == 0,
         "client_ms": [float(s)], "interventions": None, "corrected_steps": None, "reach_cm": float(s)}
        for s in seeds
    ]
    base = {"label": label, "checkpoint": "rth", "trained": True, "environment": "metaworld", "mode": "async", "overlap": False, "seed": seeds[0]}
    return {**base, "summary": [{"task": "reach the goal", "episodes": len(seeds)}], "episodes": episodes}


def test_parts_of_one_evaluation_merge_into_its_summary():
    merged = merge_reports([evaluation_part([2, 3]), evaluation_part([0, 1])])
    [row] = merged["summary"]
    assert (row["episodes"], row["successes"], row["terminated"], row["steps"]) == (4, 2, 2, 4)
    assert row["mean_steps_to_success"] == 41.0  # seeds 0 and 2 won, in 40 and 42 steps
    assert row["reach_cm_median"] == 1.5 and row["latency_p50_ms"] == 1.5
    assert row["wilson95"] == list(wilson_interval(2, 4))
    assert merged["seed"] == 0 and len(merged["episodes"]) == 4


def test_merging_refuses_other_runs_and_repeated_seeds():
    with pytest.raises(ValueError, match="'label' differ"):
        merge_reports([evaluation_part([0]), evaluation_part([1], label="flat")])
    with pytest.raises(ValueError, match="seed 1 is in more than one report"):
        merge_reports([evaluation_part([0, 1]), evaluation_part([1, 2])])


def test_rth_eval_writes_a_report(server, tmp_path, capsys):
    out = tmp_path / "eval.json"
    code = main(["--server", server.target, "--episodes", "2", "--task", "pick the red cube", "--max-steps", "4", "--json", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    (row,) = report["summary"]
    assert row["task"] == "pick the red cube" and row["episodes"] == 2
    assert row["successes"] == sum(e["success"] for e in report["episodes"])
    assert all(e["steps"] <= 4 for e in report["episodes"])
    assert row["latency_p50_ms"] <= row["latency_p99_ms"]
    assert report["trained"] is True
    assert report["mode"] == "async", "no --mode: the shipped checkpoint's default"
    reaches = sorted(e["reach_cm"] for e in report["episodes"])
    assert 0 < reaches[0] and reaches[-1] < 60
    assert row["reach_cm_median"] == pytest.approx((reaches[0] + reaches[1]) / 2)
    assert "| pick the red cube |" in capsys.readouterr().out


def test_without_mode_a_current_target_checkpoint_is_evaluated_sync(tmp_path):
    checkpoint = repo_root() / "models" / "checkpoints" / "rth-tabletop-motion-current"
    with running_server(tmp_path, ("--checkpoint", str(checkpoint))) as client:
        assert client.model_info().default_mode == pb.QUERYING_MODE_SYNC
        out = tmp_path / "eval.json"
        assert main(["--server", client.target, "--episodes", "1", "--task", "pick the red cube", "--max-steps", "3", "--json", str(out)]) == 0
        env = TabletopEnv(image_size=client.model_info().image_size)
        frame = env.reset("pick the red cube", 0)
        client.step(frame, "pick the red cube", "library-call", state=env.proprio())
        metrics = urllib.request.urlopen(f"{client.http_url}/metrics", timeout=10).read().decode()
    report = json.loads(out.read_text())
    assert report["mode"] == "sync" and "(sync" in report["label"]
    steps = {mode: sum(float(line.split()[-1]) for line in metrics.splitlines() if line.startswith(f'rth_step_duration_seconds_count{{mode="{mode}"}}')) for mode in ("sync", "async")}
    # The eval's steps, and the one library step that named no mode either.
    assert steps["sync"] == report["episodes"][0]["steps"] + 1 and steps["async"] == 0, steps


@pytest.mark.parametrize("forecast", [True, False])
def test_overlap_sends_each_frame_while_the_previous_action_executes(server, tmp_path, capsys, monkeypatch, forecast):
    sent, stepped = [], []
    submit, step = StreamingSession.submit, TabletopEnv.step

    def recording_submit(self, frame, state, *args, **kwargs):
        sent.append((frame.copy(), np.array(state)))
        return submit(self, frame, state, *args, **kwargs)

    def recording_step(self, action):
        frame = step(self, action)
        stepped.append((frame.copy(), self.proprio()))
        return frame

    monkeypatch.setattr(StreamingSession, "submit", recording_submit)
    monkeypatch.setattr(TabletopEnv, "step", recording_step)
    out = tmp_path / "eval.json"
    flags = [] if forecast else ["--no-forecast-state"]
    assert main(["--server", server.target, "--episodes", "1", "--task", "pick the red cube", "--max-steps", "4", "--overlap", *flags, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["overlap"] is True and report["forecast_state"] is forecast
    assert ("overlapped, state forecast" in capsys.readouterr().out) is forecast
    # The first frame goes twice (for the first action and, while it executes, the
    # second); then each frame is the one the action before the previous left.
    assert len(sent) == 4 and len(stepped) == report["episodes"][0]["steps"] == 4
    assert (sent[0][0] == sent[1][0]).all()
    for k in (2, 3):
        assert (sent[k][0] == stepped[k - 2][0]).all()
    # The state goes with its frame, or (forecast) is the one the executing action commands.
    for k in (1, 2, 3):
        state = stepped[k - 1][1] if forecast else (stepped[k - 2][1] if k >= 2 else sent[0][1])
        assert np.array_equal(sent[k][1], state)
    assert not np.array_equal(stepped[0][1], sent[0][1]), "the first action moved nothing, so the states cannot tell forecast from not"


def test_overlap_and_an_operator_are_refused_together(server):
    with pytest.raises(SystemExit) as exit:
        main(["--server", server.target, "--episodes", "1", "--overlap", "--operator", "scripted"])
    assert exit.value.code == 2


def test_a_compressed_report_reads_back_and_compares(server, tmp_path):
    out = tmp_path / "eval.json.gz"
    assert main(["--server", server.target, "--episodes", "1", "--task", "pick the red cube", "--max-steps", "3", "--json", str(out)]) == 0
    assert out.read_bytes()[:2] == b"\x1f\x8b"
    report = read_report(out)
    assert report["summary"][0]["episodes"] == 1
    compare = Path(__file__).resolve().parents[3] / "loadtest" / "compare-evals.py"
    table = subprocess.run([sys.executable, str(compare), f"rth={out}"], capture_output=True, text=True, check=True).stdout
    wins = report["summary"][0]["successes"]
    assert f"| rth | {wins} |" in table, table


def test_reach_is_the_closest_the_fingertips_come_to_the_task_object():
    from rth_client.evaluate import ReachTracker
    from rth_client.experts import expert_action_now

    env = TabletopEnv()
    env.reset("pick the red cube", 0)
    reach = ReachTracker(env)
    reach()
    start = reach.closest
    for _ in range(40):  # the expert goes down onto the cube
        a = expert_action_now(env)
        if a[7] > 0:
            break
        env.step(a)
        reach()
    env.close()
    assert start > 0.15 and reach.closest < 0.02


def test_the_scripted_operator_corrects_through_the_real_api(server):
    """Every correction the operator sends is the session's active correction right after it."""
    session = "py-operator"
    env = TabletopEnv()
    operator = ScriptedOperator(server, session, patience=1, expire_steps=3)
    seen = []

    def check(frame, result):
        sent = operator.review(env, result)
        info = server.stub.GetSession(pb.GetSessionRequest(session_id=session))
        if sent is not None:
            assert info.correction.active and info.correction.motion == sent
        seen.append((sent, info.correction.active))

    try:
        run_episode(server, env, "place the red cube on the plate", 1, session, "op-ep", max_steps=6, overlap=False, honor_terminate=False, on_step=check)
    finally:
        operator.close()
        env.close()
    assert len(seen) == 6
    assert operator.corrections == sum(s is not None for s, _ in seen)
    assert operator.interventions <= operator.corrections


def test_operator_arguments_are_checked(server):
    with pytest.raises(ValueError, match="patience"):
        ScriptedOperator(server, "x", patience=0)
