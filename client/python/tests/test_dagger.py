"""DAgger collection: the served policy drives, the expert's actions are recorded."""

import numpy as np
import pytest

from rth_client import dataset
from rth_client.dagger import PolicyInTheLoop
from rth_client.experts import run_reactive_expert
from rth_client.run import run_episode
from rth_client.sim import TabletopEnv

TASK = "place the red cube on the plate"


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv()
    yield e
    e.close()


def _dagger_against_the_policy_alone(server, env, task, seed, max_steps):
    """Runs the policy alone (rth-eval's loop) and a DAgger episode with no expert
    steps from the same scene; returns how the DAgger episode went on from the
    first step either run could end at."""
    seen = []  # each frame, the expert's action there, whether the policy terminated
    run_episode(
        server, env, task, seed, f"dagger-reference-{task.replace(' ', '-')}-{seed}", f"ref-{seed}", mode="async", max_steps=max_steps, overlap=False,
        on_step=lambda frame, result: seen.append((frame.copy(), env.expert_action(), result.action[0] >= 0.5)),
    )
    ep = PolicyInTheLoop(server, "async", expert_share=0.0).run(env, task, seed, max_steps=max_steps)
    assert len(ep.frames) == len(ep.actions) + 1 == len(ep.states) + 1
    stop = next((i + 1 for i, (_, expert, terminated) in enumerate(seen) if expert[0] >= 0.5 or terminated), len(seen))
    assert stop > 1
    for (frame, expert, _), recorded_frame, recorded in zip(seen[:stop], ep.frames, ep.actions):
        assert np.array_equal(frame, recorded_frame), "the policy's own trajectory"
        assert np.array_equal(expert, recorded), "labeled by the expert"
    expert_done, policy_terminated = seen[stop - 1][1][0] >= 0.5, seen[stop - 1][2]
    if expert_done:
        assert len(ep.actions) == stop
        return "expert done"
    if policy_terminated:
        assert len(ep.actions) > stop, "a premature terminate does not end the episode"
        return "went on past the policy's terminate"
    assert len(ep.actions) == stop == max_steps
    return "ran out of steps"


def test_with_no_expert_steps_the_policy_drives_and_the_expert_labels_each_state(server, env):
    _dagger_against_the_policy_alone(server, env, TASK, 3, max_steps=12)


def test_a_premature_terminate_is_labeled_and_the_episode_goes_on(server, env):
    # The shipped policy stops knock early in every evaluation episode.
    outcomes = [_dagger_against_the_policy_alone(server, env, "knock the blue cylinder over", seed, max_steps=25) for seed in range(3)]
    assert "went on past the policy's terminate" in outcomes, outcomes


def test_with_only_expert_steps_it_is_the_reactive_experts_episode(server, env):
    ep = PolicyInTheLoop(server, expert_share=1.0).run(env, TASK, 4, max_steps=80)
    expected = run_reactive_expert(env, TASK, 4)
    assert ep.success == expected.success
    assert [a.tolist() for a in ep.actions] == [a.tolist() for a in expected.actions]
    assert all(np.array_equal(a, b) for a, b in zip(ep.frames, expected.frames))


def test_a_dagger_collection_says_what_drove_it(server, tmp_path, rth_models_bin):
    labeler = dataset.CliLabeler(binary=rth_models_bin)
    policy = PolicyInTheLoop(server, expert_share=0.5)
    try:
        info = dataset.collect(tmp_path / "dagger", labeler, [TASK], 2, seed=11, max_steps=10, policy=policy, progress=False)
        frames = list(dataset.read(tmp_path / "dagger").frames())
        assert [f["motion"] for f in frames] == labeler.label([f["action"] for f in frames])
        with pytest.raises(ValueError, match="policy: a policy-driven collection"):
            dataset.collect(tmp_path / "bad", labeler, [TASK], 1, expert="scripted", policy=policy, progress=False)
    finally:
        labeler.close()
    assert policy.mode == "async", "the shipped checkpoint's default mode"
    assert "states visited by the served policy (checkpoint rth-tabletop, async mode" in info["source"]
    assert "50% of steps" in info["source"] and "DAgger" in info["source"]
    assert "recorded actions are those of the reactive experts (rth_client.experts.expert_action_now)" in info["source"]
    assert info["keep_failed_episodes"] is True, "the expert labeled every state"
    assert 2 <= len(frames) == info["total_frames"] <= 20


def test_the_expert_share_is_checked(server):
    with pytest.raises(ValueError, match="expert_share must be within 0..1"):
        PolicyInTheLoop(server, expert_share=1.5)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--expert-share", "0.3"], "--policy-mode and --expert-share go with --policy"),
        (["--policy", "127.0.0.1:1", "--expert", "scripted"], "drop --expert scripted"),
        (["--policy", "127.0.0.1:1", "--expert-share", "2"], "--expert-share must be within 0..1"),
    ],
)
def test_rth_collect_checks_the_dagger_flags(tmp_path, capsys, args, message):
    assert dataset.main(["--out", str(tmp_path / "x"), *args]) == 2
    assert message in capsys.readouterr().err
