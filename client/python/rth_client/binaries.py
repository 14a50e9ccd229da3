"""Where the repository and its Rust binaries are, for the Python tools that
call them (the labeler CLI, the server in tests)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def repo_root() -> Path:
    """The repository this package was installed from (editable install)."""
    return Path(__file__).resolve().parents[3]


def find_binary(name: str, env_var: str) -> Path:
    """`$env_var`, else `name` on PATH, else the repository's target/release or target/debug build."""
    explicit = os.environ.get(env_var)
    if explicit:
        path = Path(explicit)
        if not path.is_file():
            raise FileNotFoundError(f"{env_var}={explicit} is not a file")
        return path
    on_path = shutil.which(name)
    if on_path:
        return Path(on_path)
    for profile in ("release", "debug"):
        candidate = repo_root() / "target" / profile / name
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"cannot find `{name}`: build it with `cargo build --workspace --bins`, put it on PATH, or set {env_var}")
