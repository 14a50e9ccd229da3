"""Where the Rust binaries are, for the Python tools that call them (the
labeler CLI, the server in tests), and the checkout this package was installed
from, when it was (an editable install)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def repo_root() -> Path | None:
    """The rth checkout this package runs from (an editable install), or None
    when it was installed from a wheel."""
    root = Path(__file__).resolve().parents[3]
    return root if (root / "Cargo.toml").is_file() and (root / "proto").is_dir() else None


def find_binary(name: str, env_var: str, profiles: tuple[str, ...] = ("release", "debug"), search_path: bool = True) -> Path:
    """`$env_var`, else `name` on PATH (unless `search_path` is false: tests want
    the checkout's own build), else the checkout's target/<profile> build,
    profiles tried in order. A missing binary is a FileNotFoundError whose one
    line names `env_var`."""
    explicit = os.environ.get(env_var)
    if explicit:
        path = Path(explicit)
        if not path.is_file():
            raise FileNotFoundError(f"{env_var}={explicit} is not a file")
        return path
    on_path = shutil.which(name) if search_path else None
    if on_path:
        return Path(on_path)
    root = repo_root()
    for profile in profiles if root else ():
        candidate = root / "target" / profile / name
        if candidate.is_file():
            return candidate
    where = "build it with `cargo build --workspace --bins` and " if root else ""
    raise FileNotFoundError(f"cannot find `{name}`: {where}put it on PATH, or set {env_var} to its path")
