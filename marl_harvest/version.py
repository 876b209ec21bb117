"""Which code made a file: the package version and, in a checkout, the git commit."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path


@functools.cache
def package_version() -> str:
    """The installed distribution's version. Cached: reading its metadata costs ~0.7 ms, and
    every log file asks (issue #6: writing must stay cheap)."""
    try:
        return metadata.version("marl-harvest")
    except metadata.PackageNotFoundError:
        return "unknown"


@functools.cache
def git_commit() -> str:
    """``HEAD`` (``+dirty`` with uncommitted changes) of the checkout this package runs from;
    ``"unknown"`` for an installed wheel or without git. Cached: asked once per process."""
    root = Path(__file__).resolve().parents[1]
    if not (root / "pyproject.toml").is_file() or not (root / ".git").exists():
        return "unknown"
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=root, check=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "-uno"], capture_output=True, text=True, cwd=root
        ).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
