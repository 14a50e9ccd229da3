"""The docs' examples, run as written against a server started on 127.0.0.1.

Every ```sh and ```python block of README.md, server/README.md and the default's
model card is preceded by a marker

    <!-- doctest: NAME [python=VENV] [until=SECONDS] [skip="why"] -->

and runs in document order, in one scratch folder that links to the checkout's
top-level entries (so `models/tests/fixtures/...` resolves and what the examples
write stays out of the checkout), with `target/debug` and `.venv/bin` first on
PATH. The only change to a block is the ports: 127.0.0.1:50051, :8080 and :8000
become the test server's gRPC, HTTP and openpi ports, and `RTH_SERVER` (the Rust
client's default address) names the test server. `python=VENV` runs a Python
block with that virtual environment's interpreter (default `.venv`); `until=N`
runs each command for N seconds (they follow a stream until Ctrl-C) and wants
output from it. A shell block runs under `bash -eu` (a failing command fails it;
a pipeline's status is its last command's, as in an interactive shell). A `skip` block is not run; each command in it must exist, and
every flag it passes must appear in that command's `--help`, so a renamed flag
fails here too."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from rth_client.binaries import repo_root
from rth_client.testing import free_port, running_server

ROOT = repo_root()
README = ROOT / "README.md"
# The documents whose examples run, in this order.
DOCS = [README, ROOT / "server" / "README.md", ROOT / "models" / "checkpoints" / "rth-tabletop" / "README.md", ROOT / "models" / "checkpoints" / "rth-tabletop-delay1" / "README.md", ROOT / "models" / "checkpoints" / "rth-metaworld-mt10" / "README.md", ROOT / "models" / "checkpoints" / "rth-metaworld-mt10-intervene30" / "README.md", ROOT / "models" / "checkpoints" / "rth-tabletop-16k" / "README.md", ROOT / "models" / "checkpoints" / "rth-tabletop-motion-current" / "README.md"]
MARKER = re.compile(r"<!-- doctest: (?P<name>[\w-]+)(?P<options>.*?) -->\n```(?P<lang>\w+)\n(?P<body>.*?)\n```", re.S)
FENCE = re.compile(r"^```(sh|python)$", re.M)
# Commands whose subcommand (the first argument listed under "Commands:" in their
# --help) has a --help of its own.
WITH_SUBCOMMANDS = {"rth-models", "rth-client", "cargo"}
# How to get a command's full help, where `--help` is not it.
HELP = {"curl": ["--help", "all"], "grpcurl": ["-help"]}


@dataclass
class Block:
    name: str
    lang: str
    body: str
    options: dict = field(default_factory=dict)


def blocks(text: str) -> list[Block]:
    found = []
    for m in MARKER.finditer(text):
        options = {k: v.strip('"') for k, v in re.findall(r'(\w+)=("[^"]*"|\S+)', m["options"])}
        found.append(Block(m["name"], m["lang"], m["body"], options))
    return found


README_BLOCKS = [b for doc in DOCS for b in blocks(doc.read_text())]


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: str(d.relative_to(ROOT)))
def test_every_code_block_is_named(doc):
    text = doc.read_text()
    assert len(FENCE.findall(text)) == len(blocks(text)), f"{doc}: a ```sh or ```python block without a <!-- doctest: NAME --> marker"


def test_block_names_are_unique_and_skips_give_a_reason():
    names = [b.name for b in README_BLOCKS]
    assert len(set(names)) == len(names), f"names repeat: {names}"
    for b in README_BLOCKS:
        assert set(b.options) <= {"python", "until", "skip"}, (b.name, b.options)
        assert "skip" not in b.options or b.options["skip"], f"{b.name}: a skip needs its reason"


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """The scratch folder the blocks run in: the checkout's entries, linked."""
    folder = tmp_path_factory.mktemp("readme")
    for entry in ROOT.iterdir():
        if entry.name not in (".git", "data", "runs", "corrections", "corrections.rthc"):
            (folder / entry.name).symlink_to(entry)
    return folder


@pytest.fixture(scope="module")
def server(work):
    openpi = free_port()
    with running_server(work, ("--openpi-addr", f"127.0.0.1:{openpi}")) as client:
        client.openpi_port = openpi
        yield client


def environment(server=None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RTH_")}
    env["PATH"] = f"{ROOT / 'target' / 'debug'}:{ROOT / '.venv' / 'bin'}:{env['PATH']}"
    env.setdefault("MUJOCO_GL", "egl")
    if server is not None:
        env["RTH_SERVER"] = f"http://{server.target}"
    return env


def with_test_ports(body: str, server) -> str:
    grpc_port = server.target.rsplit(":", 1)[1]
    http_port = server.http_url.rsplit(":", 1)[1]
    body = body.replace("127.0.0.1:50051", f"127.0.0.1:{grpc_port}").replace("127.0.0.1:8080", f"127.0.0.1:{http_port}")
    return body.replace("127.0.0.1:8000", f"127.0.0.1:{server.openpi_port}").replace("port=8000", f"port={server.openpi_port}")


def commands(body: str) -> list[str]:
    """The block's commands: continuation lines joined, comments and blank lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", body)
    return [line for line in joined.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def run(args, work: Path, timeout: int, server=None):
    return subprocess.run(args, cwd=work, env=environment(server), capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("block", [b for b in README_BLOCKS if "skip" not in b.options], ids=lambda b: b.name)
def test_the_example_runs_as_written(block, work, server):
    body = with_test_ports(block.body, server)
    if "until" in block.options:
        for command in commands(body):
            out = run(["timeout", block.options["until"], "bash", "-c", command], work, timeout=60, server=server)
            assert out.returncode == 124, f"{block.name}: `{command}` ended by itself ({out.returncode}): {out.stderr}"
            assert out.stdout.strip(), f"{block.name}: `{command}` printed nothing in {block.options['until']} s: {out.stderr}"
        return
    if block.lang == "python":
        python = ROOT / block.options.get("python", ".venv") / "bin" / "python"
        if not python.is_file():
            pytest.fail(f"{python} is missing: ./test.sh makes it")
        out = run([str(python), "-c", body], work, timeout=300, server=server)
    else:
        out = run(["bash", "-eu", "-c", body], work, timeout=600, server=server)
    assert out.returncode == 0, f"doc block {block.name!r} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    assert out.stdout.strip(), f"doc block {block.name!r} printed nothing"


# -- blocks that are not run: their commands must exist and take the flags given ----
def words(command: str, variables: dict) -> list[list[str]]:
    """The simple commands of a shell line, with the block's variables expanded
    and leading VAR=value assignments dropped."""
    for name, value in variables.items():
        command = command.replace(f"${name}", value)
    simple, current = [], []
    for token in shlex.split(command, comments=True):
        if token in ("&&", "||", "|", ";", "&"):
            simple.append(current)
            current = []
        elif token.endswith(";") or token.endswith("&"):
            current.append(token.rstrip(";&"))
            simple.append(current)
            current = []
        else:
            current.append(token)
    simple.append(current)
    cleaned = []
    for argv in simple:
        while argv and re.fullmatch(r"[A-Z_]+=.*", argv[0]):
            argv = argv[1:]
        if argv:
            cleaned.append(argv)
    return cleaned


def help_text(argv: list[str], work: Path) -> str:
    program = argv[0]
    text = run([program, *HELP.get(program, ["--help"])], work, timeout=60)
    assert text.returncode == 0, f"`{program} --help` failed: {text.stderr}"
    help_all = text.stdout + text.stderr
    if program in WITH_SUBCOMMANDS:
        listed = set(re.findall(r"^\s{2}([a-z][\w-]*)\s", help_all.split("Commands:", 1)[-1], re.M))
        sub = next((a for a in argv[1:] if a in listed), None)
        if sub:
            sub_help = run([program, sub, "--help"], work, timeout=60)
            assert sub_help.returncode == 0, f"`{program} {sub} --help` failed: {sub_help.stderr}"
            help_all += sub_help.stdout
    return help_all


def check_command(argv: list[str], work: Path) -> None:
    if argv[:2] == ["cargo", "run"]:
        # `cargo run [--release] -p NAME [-- ARGS]` runs the binary NAME with ARGS.
        package = argv[argv.index("-p") + 1]
        argv = [package, *(argv[argv.index("--") + 1 :] if "--" in argv else [])]
    program = argv[0]
    if program.endswith(".sh"):
        assert (work / program).is_file(), f"{program} does not exist"
        out = run(["bash", "-n", program], work, timeout=60)
        assert out.returncode == 0, f"{program} does not parse: {out.stderr}"
        return
    if program == "wait":
        return
    found = shutil.which(program, path=environment()["PATH"]) or (work / program).is_file()
    assert found, f"`{program}` is not a command here"
    if not (program.startswith("rth-") or program in HELP or program == "cargo"):
        return
    text = help_text(argv, work)
    for arg in argv[1:]:
        flag = arg.split("=", 1)[0]
        if re.fullmatch(r"--?[a-zA-Z][\w-]*", flag):
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text), f"`{program}` takes no {flag} (its --help does not list it)"


@pytest.mark.parametrize("block", [b for b in README_BLOCKS if "skip" in b.options], ids=lambda b: b.name)
def test_a_skipped_example_calls_commands_that_take_its_flags(block, work):
    variables = {}
    for command in commands(block.body):
        assignment = re.fullmatch(r'([A-Z_]+)="(.*)"', command.strip())
        if assignment:
            variables[assignment[1]] = assignment[2]
            continue
        for argv in words(command, variables):
            check_command(argv, work)


def test_the_openpi_install_line_installs_what_the_latest_interop_tests_use():
    [setup] = [b for b in README_BLOCKS if b.name == "openpi-setup"]
    [line] = [c for c in commands(setup.body) if "pip install" in c]
    packages = set(line.split("pip install", 1)[1].split())
    pinned = ROOT / "client" / "python" / "tests-openpi" / "requirements-latest.txt"
    listed = {re.split(r"[<>=~ ]", l.strip())[0] for l in pinned.read_text().splitlines() if l.strip() and not l.startswith("#")}
    assert packages <= listed, f"{packages - listed} are not in {pinned}"


# -- the README's links, and its figures beside RESULTS.md's --------------------------
def slug(heading: str) -> str:
    """GitHub's anchor for a heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    return {slug(h) for h in re.findall(r"^#+ (.*)$", markdown.read_text(), re.M)}


@pytest.mark.parametrize("doc", ["README.md", "loadtest/RESULTS.md", "server/README.md", "deploy/README.md", "models/checkpoints/rth-tabletop/README.md", "models/checkpoints/rth-tabletop-delay1/README.md", "models/checkpoints/rth-metaworld-mt10/README.md", "client/python/README.md"])
def test_relative_links_lead_somewhere(doc):
    path = ROOT / doc
    for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
        if re.match(r"\w+://", target):
            continue
        file, _, anchor = target.partition("#")
        resolved = (path.parent / file).resolve() if file else path
        assert resolved.exists(), f"{doc}: link to {target}: {resolved} does not exist"
        if anchor and resolved.suffix == ".md":
            assert anchor in anchors(resolved), f"{doc}: link to {target}: no such heading in {resolved.name}"


def figures(markdown: Path) -> list[list[str]]:
    text = markdown.read_text()
    start = text.index("| what | figure | machine, date | measured in |")
    rows = text[start:].split("\n\n", 1)[0].splitlines()
    # Links differ by where the file is; compare what they say.
    return [[re.sub(r"\[([^]]*)\]\([^)]*\)", r"\1", c.strip()) for c in row.strip("|").split("|")] for row in rows]


def test_the_current_figures_are_the_same_in_the_readme_and_results():
    readme, results = figures(README), figures(ROOT / "loadtest" / "RESULTS.md")
    assert readme == results
    assert len(readme) > 10
