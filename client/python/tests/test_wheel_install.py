"""The client and the load test as a robot gets them: wheels built from
client/python and loadtest, installed into a fresh virtual environment, run
from a folder outside the repository against the real server. Nothing of the
checkout is on their path; only the Rust binaries are found through the
variables the error names."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

from rth_client.binaries import repo_root

GYM_EPISODE = """
import sys, gymnasium, rth_client
from rth_client.client import RthClient
assert "site-packages" in rth_client.__file__, rth_client.__file__
env = gymnasium.make("rth/Tabletop-v0", task="pick the red cube")
obs, info = env.reset(seed=0)
client = RthClient(sys.argv[1])
for t in range(3):
    step = client.step(obs["image"], "pick the red cube", "wheel-gym", state=obs["state"])
    obs, reward, terminated, truncated, info = env.step(step.action.astype("float32"))
print("steps", step.step_index + 1, step.motion_used)
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with the two wheels (and their PyPI dependencies) installed; its bin/."""
    root = repo_root()
    work = tmp_path_factory.mktemp("wheels")
    # Built from copies (links followed, as a wheel build follows them), so the
    # build leaves nothing in the checkout.
    sources = []
    for package in ("client/python", "loadtest"):
        copy = work / "src" / package
        shutil.copytree(root / package, copy, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", "tests*"))
        sources.append(str(copy))
    wheels = work / "dist"
    build = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), *sources]
    subprocess.run(build, check=True, timeout=300)
    env_dir = work / "venv"
    venv.create(env_dir, with_pip=True)
    bin_dir = env_dir / "bin"
    install = [str(bin_dir / "pip"), "install", "-q", "--disable-pip-version-check", *map(str, sorted(wheels.glob("*.whl")))]
    subprocess.run(install, check=True, timeout=900)
    return bin_dir


def outside_env(bin_dir: Path, tmp_path: Path) -> dict:
    """An environment with no trace of the checkout: no RTH_* variables, no
    PYTHONPATH, a PATH of the venv and the system, a home of its own (so no
    stub cache from the checkout's runs)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RTH_") and k != "PYTHONPATH"}
    env["PATH"] = f"{bin_dir}:/usr/bin:/bin"
    env["HOME"] = str(tmp_path)
    env.setdefault("MUJOCO_GL", "egl")
    return env


def run(args, tmp_path: Path, env: dict, timeout: int = 180):
    outside = tmp_path / "elsewhere"
    outside.mkdir(exist_ok=True)
    return subprocess.run(args, cwd=outside, env=env, capture_output=True, text=True, timeout=timeout)


def test_rth_run_from_the_wheel_drives_an_episode(installed, server, tmp_path):
    env = outside_env(installed, tmp_path)
    out = run([str(installed / "rth-run"), "--server", server.target, "--episodes", "1", "--max-steps", "4", "--hz", "0", "--json", str(tmp_path / "run.json")], tmp_path, env)
    assert out.returncode == 0, out.stderr
    episodes = json.loads((tmp_path / "run.json").read_text())
    assert len(episodes) == 1 and episodes[0]["steps"] >= 1, episodes


def test_the_gymnasium_env_from_the_wheel_runs_server_actions(installed, server, tmp_path):
    env = outside_env(installed, tmp_path)
    out = run([str(installed / "python"), "-c", GYM_EPISODE, server.target], tmp_path, env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("steps 3 "), out.stdout


def test_rth_loadtest_from_the_wheel_writes_its_report(installed, server, tmp_path):
    env = outside_env(installed, tmp_path)
    report = tmp_path / "report"
    out = run([str(installed / "rth-loadtest"), "--server", server.target, "--robots", "1", "--duration", "2", "--max-steps", "3", "--hz", "20", "--out", str(report)], tmp_path, env)
    assert out.returncode == 0, out.stderr
    assert json.loads((report / "report.json").read_text())["results"][0]["steps"] > 0


def test_a_missing_rust_binary_is_one_line_naming_its_variable(installed, tmp_path):
    env = outside_env(installed, tmp_path)
    out = run([str(installed / "rth-collect"), "--out", str(tmp_path / "demos"), "--episodes", "1"], tmp_path, env)
    assert out.returncode == 2
    assert out.stderr.strip() == "error: cannot find `rth-models`: put it on PATH, or set RTH_MODELS_BIN to its path", out.stderr
