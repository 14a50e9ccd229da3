"""The command-line tools: every default in --help, one line for ordinary mistakes."""

import argparse
import importlib
import socket
import subprocess
import sys

import pytest

TOOLS = {
    "rth-run": "rth_client.run",
    "rth-collect": "rth_client.dataset",
    "rth-eval": "rth_client.evaluate",
    "rth-console": "rth_client.console",
    "rth-sim-experts": "rth_client.experts",
    "rth-loadtest": "rth_loadtest.main",
}


class Captured(Exception):
    pass


def tool_parser(module: str, monkeypatch) -> argparse.ArgumentParser:
    def capture(self, *args, **kwargs):
        raise Captured(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    with pytest.raises(Captured) as caught:
        importlib.import_module(module).main([])
    return caught.value.args[0]


@pytest.mark.parametrize("tool", sorted(TOOLS))
def test_help_shows_every_default(tool, monkeypatch):
    ap = tool_parser(TOOLS[tool], monkeypatch)
    text = " ".join(ap.format_help().split())
    for action in ap._actions:
        if not action.option_strings or any(action.default is h for h in (None, False, argparse.SUPPRESS)):
            continue
        assert f"(default: {action.default})" in text, f"{tool} {action.option_strings[0]}: default {action.default!r} not in\n{text}"


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("module", ["rth_client.run", "rth_client.evaluate", "rth_loadtest.main"])
def test_no_server_is_one_line_not_a_traceback(module):
    target = f"127.0.0.1:{closed_port()}"
    code = f"import sys; from {module} import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, "--server", target], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: cannot reach the rth server") and "rth-server" in lines[0], done.stderr
    debug = subprocess.run([sys.executable, "-c", code, "--server", target, "--debug"], capture_output=True, text=True, timeout=60)
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_an_output_folder_in_use_is_one_line(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    code = "import sys; from rth_client.dataset import main; sys.exit(main(sys.argv[1:]))"
    done = subprocess.run([sys.executable, "-c", code, "--out", str(tmp_path), "--episodes", "1"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip() == f"error: {tmp_path} is not empty; pass overwrite=True (--overwrite) to replace it"
    assert (tmp_path / "keep.txt").read_text() == "mine"
