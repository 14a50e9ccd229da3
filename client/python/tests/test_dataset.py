"""Collection writes rth-dataset/1; Python and the Rust reader read it back."""

import json
import subprocess

import numpy as np
import pytest

from rth_client import dataset
from rth_client.experts import run_expert
from rth_client.sim import OBJECT_POSITION_NAMES, TabletopEnv

TASKS = ["pick the red cube", "knock the blue cylinder over"]


@pytest.fixture(scope="module")
def collected(tmp_path_factory, rth_models_bin):
    root = tmp_path_factory.mktemp("ds") / "demo"
    labeler = dataset.CliLabeler(binary=rth_models_bin)
    try:
        info = dataset.collect(root, labeler, TASKS, episodes_per_task=2, seed=7, chunk_episodes=3, progress=False)
    finally:
        labeler.close()
    return root, info


def test_collection_round_trips_in_python(collected):
    root, info = collected
    ds = dataset.read(root)
    assert ds.info == info and len(info["chunks"]) == 2
    assert [(e["task"], e["seed"]) for e in ds.episodes] == [(t, s) for t in TASKS for s in (7, 8)]
    frames = list(ds.frames())
    assert len(frames) == info["total_frames"] == sum(e["length"] for e in ds.episodes)

    env = TabletopEnv(image_size=info["image_size"])
    expert = run_expert(env, "knock the blue cylinder over", 8)
    env.close()
    recorded = [f for f in frames if f["episode_index"] == 3]
    assert ds.episodes[3]["success"] == expert.success
    assert len(recorded) == len(expert.actions)
    for row, frame, state, action in zip(recorded, expert.frames, expert.states, expert.actions):
        assert np.array_equal(row["image"], frame), "PNG frames are lossless"
        assert np.allclose(row["state"], state) and np.allclose(row["action"], action)
    assert [r["done"] for r in recorded] == [False] * (len(recorded) - 1) + [True]
    # Where the objects were at each frame, for training only: the knocked
    # cylinder (values 9..11) moves during the episode, the far red cube does not.
    assert info["object_position_names"] == OBJECT_POSITION_NAMES
    assert len(expert.objects) == len(recorded)
    for row, objects in zip(recorded, expert.objects):
        assert np.allclose(row["objects"], objects)
    assert not np.allclose(recorded[0]["objects"][9:12], recorded[-1]["objects"][9:12], atol=0.005)


def test_the_rust_reader_agrees(collected, rth_models_bin):
    root, info = collected
    out = subprocess.run([str(rth_models_bin), "dataset", str(root), "--show", "3"], check=True, capture_output=True, text=True)
    report = json.loads(out.stdout)
    frames = list(dataset.read(root).frames())
    assert report["summary"]["episodes"] == 4
    assert report["summary"]["frames"] == info["total_frames"]
    assert report["summary"]["tasks"][TASKS[0]]["episodes"] == 2
    for rust, py in zip(report["steps"], frames):
        assert rust["motion"] == py["motion"]
        assert np.allclose(rust["action"], py["action"]) and np.allclose(rust["state"], py["state"])
        assert np.allclose(rust["objects"], py["objects"])
        assert rust["image"] == [info["image_size"]] * 2
    motions = {}
    for f in frames:
        motions[f["motion"]] = motions.get(f["motion"], 0) + 1
    assert report["summary"]["motions"] == motions


def test_server_and_cli_labelers_agree(collected, server):
    frames = list(dataset.read(collected[0]).frames())
    labeler = dataset.ServerLabeler(server.target)
    try:
        assert labeler.label([f["action"] for f in frames]) == [f["motion"] for f in frames]
    finally:
        labeler.close()


def test_collection_refuses_a_non_empty_directory_and_bad_tasks(collected, tmp_path, rth_models_bin):
    labeler = dataset.CliLabeler(binary=rth_models_bin)
    try:
        with pytest.raises(FileExistsError, match="not empty"):
            dataset.collect(collected[0], labeler, TASKS, 1, progress=False)
        with pytest.raises(ValueError, match="tasks: unknown"):
            dataset.collect(tmp_path / "x", labeler, ["juggle"], 1, progress=False)
    finally:
        labeler.close()


def test_an_interrupted_collection_is_not_read(tmp_path):
    (tmp_path / "meta").mkdir()
    with pytest.raises(FileNotFoundError, match="interrupted"):
        dataset.read(tmp_path)


def test_overwrite_leaves_no_chunk_of_the_old_dataset(tmp_path, rth_models_bin):
    root = tmp_path / "demo"
    labeler = dataset.CliLabeler(binary=rth_models_bin)
    try:
        dataset.collect(root, labeler, TASKS, 1, max_steps=3, chunk_episodes=1, progress=False)
        info = dataset.collect(root, labeler, TASKS[:1], 1, max_steps=3, overwrite=True, progress=False)
    finally:
        labeler.close()
    assert sorted(p.name for p in (root / "data").iterdir()) == ["chunk-000.parquet"]
    assert info["total_episodes"] == 1 and len(dataset.read(root).episodes) == 1


def test_a_perturbed_reactive_collection_records_the_experts_actions(tmp_path, rth_models_bin):
    from rth_client.experts import Perturbation, run_reactive_expert

    noise = Perturbation(scale=0.5, prob=0.2)
    labeler = dataset.CliLabeler(binary=rth_models_bin)
    try:
        info = dataset.collect(tmp_path / "noisy", labeler, TASKS[:1], 2, seed=5, expert="reactive", perturbation=noise, progress=False)
        with pytest.raises(ValueError, match="perturbation: only the reactive expert"):
            dataset.collect(tmp_path / "bad", labeler, TASKS[:1], 1, perturbation=noise, progress=False)
        with pytest.raises(ValueError, match="expert: unknown"):
            dataset.collect(tmp_path / "bad", labeler, TASKS[:1], 1, expert="oracle", progress=False)
    finally:
        labeler.close()
    assert "reactive experts" in info["source"] and "perturbed" in info["source"]
    env = TabletopEnv(image_size=info["image_size"])
    expected = run_reactive_expert(env, TASKS[0], 6, perturbation=noise)
    env.close()
    recorded = [f for f in dataset.read(tmp_path / "noisy").frames() if f["episode_index"] == 1]
    assert [f["action"].tolist() for f in recorded] == [a.astype(np.float32).tolist() for a in expected.actions]
    assert all(np.array_equal(f["image"], frame) for f, frame in zip(recorded, expected.frames))
