"""The scripted operators: their intervention rule on recorded watch events
(no timing), and both operators against the real server, whose recording is
read back with `rth-models corrections`."""

import json
import subprocess

import numpy as np
import pytest

from rth_client.operator import Decision, InterventionRule, TeleopOperator
from rth_client.run import main as rth_run
from rth_client.run import run_episode
from rth_client.sim import TabletopEnv
from rth_client.stubs import load
from rth_client.testing import running_server

pb, _ = load()


def event(step: int, predicted: str) -> "pb.SessionEvent":
    return pb.SessionEvent(session_id="r", episode_id="e", step_index=step, predicted_motion=predicted)


def test_the_rule_takes_over_after_patience_reasks_and_hands_back():
    fwd, left, up = "move arm forward", "move arm left", "move arm up"
    # (what the watch stream showed the policy predict, what the expert does, what the operator does)
    script = [
        (fwd, fwd, None),
        (fwd, left, None),  # one disagreement: patience is 2
        (fwd, left, Decision("take", left)),
        (fwd, left, None),  # still corrected: nothing to send
        (fwd, left, None),
        (fwd, left, Decision("take", left)),  # re-asked before the 3-step expiry
        (fwd, up, Decision("take", up)),  # the expert's motion changed
        (up, up, Decision("release")),  # the policy agrees again
        (fwd, left, None),
        (fwd, left, Decision("take", left)),
    ]
    rule = InterventionRule(patience=2, expire_steps=3)
    for step, (predicted, expert, expected) in enumerate(script):
        assert rule.decide(event(step, predicted).predicted_motion, expert) == expected, f"step {step}"
    assert (rule.interventions, rule.corrections, rule.active) == (2, 4, True)


def test_patience_one_takes_over_at_the_first_disagreement():
    rule = InterventionRule(patience=1, expire_steps=1)
    assert rule.decide("stop", "close gripper") == Decision("take", "close gripper")
    assert rule.decide("stop", "close gripper") == Decision("take", "close gripper"), "re-asked every step"
    with pytest.raises(ValueError, match="patience"):
        InterventionRule(patience=0)


def recording_summary(rth_models_bin, path) -> dict:
    out = subprocess.run([str(rth_models_bin), "corrections", str(path)], check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def test_the_teleoperator_drives_with_the_expert_and_the_server_records_it(tmp_path, rth_models_bin):
    with running_server(tmp_path) as server:
        env = TabletopEnv()
        operator = TeleopOperator(server, patience=1, expire_steps=3)
        executed = []
        try:
            report = run_episode(
                server, env, "pick the red cube", 3, "tele", "tele-ep", mode="flat", max_steps=8, honor_terminate=False,
                on_step=lambda frame, result: executed.append(operator.rule.active), operator=operator,
            )
        finally:
            env.close()
        assert report.interventions >= 1 and report.corrected_steps >= 1
        summary = recording_summary(rth_models_bin, tmp_path / "corrections.rthc")
    assert summary["teleop_steps"] == report.corrected_steps and summary["language_steps"] == 0
    assert summary["successful_episodes"] + summary["failed_episodes"] == 1
    assert summary["successful_steps"] == (report.corrected_steps if report.success else 0)


def test_rth_run_with_the_scripted_operator_records_corrections_and_outcomes(tmp_path, rth_models_bin, capsys):
    with running_server(tmp_path) as server:
        out = tmp_path / "run.json"
        code = rth_run(["--server", server.target, "--episodes", "2", "--max-steps", "6", "--hz", "0", "--operator", "scripted", "--patience", "1", "--json", str(out)])
        assert code == 0
        episodes = json.loads(out.read_text())
        summary = recording_summary(rth_models_bin, tmp_path / "corrections.rthc")
    assert "interventions" in capsys.readouterr().out
    assert summary["successful_episodes"] + summary["failed_episodes"] == 2
    assert summary["language_steps"] == sum(e["corrected_steps"] for e in episodes)
    assert summary["successful_steps"] == sum(e["corrected_steps"] for e in episodes if e["success"])


def test_language_corrections_need_motions(server, capsys):
    with pytest.raises(SystemExit):
        rth_run(["--server", server.target, "--mode", "flat", "--operator", "scripted"])
    assert "use --operator teleop" in capsys.readouterr().err


def test_an_operator_action_out_of_range_is_refused_by_name(server):
    import grpc

    env = TabletopEnv()
    frame = env.reset("pick the red cube", 0)
    with pytest.raises(grpc.RpcError) as err:
        server.step(frame, "pick the red cube", "bad-op", mode="flat", state=env.proprio(), operator_action=np.full(8, 5.0))
    env.close()
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "operator_action" in err.value.details()
