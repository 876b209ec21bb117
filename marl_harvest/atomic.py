"""Files written so that nothing is half-written, clobbered or placed where a name points.

* :func:`atomic_write`: a temp file beside the target, then a rename; the temp file is removed
  on any exception (a SIGTERM too, once :func:`exit_on_sigterm` is installed).
* :func:`check_output`: an output that exists must be a regular file (never a device, a FIFO,
  a directory or a symlink: those are refused, not replaced), and must not be one of the
  command's inputs.
* :func:`safe_file_name`: a file name made from a user-given name (a scenario's, a method's)
  never leaves its folder.
"""

from __future__ import annotations

import os
import re
import signal
import stat
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

from marl_harvest.errors import HarvestError


def check_output(path: str | os.PathLike, inputs: Iterable[str | os.PathLike | None] = ()) -> Path:
    """``path`` if it may be written: absent, or an existing regular file that is no input."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise HarvestError(f"{path}: cannot check the output path ({e.strerror})") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        kind = (
            "a symbolic link" if stat.S_ISLNK(st.st_mode)
            else "a directory" if stat.S_ISDIR(st.st_mode)
            else "a FIFO" if stat.S_ISFIFO(st.st_mode)
            else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "not a regular file"
        )  # fmt: skip
        raise HarvestError(f"{path}: output exists and is {kind}; refusing to replace it")
    if st is not None:
        for src in inputs:
            if src is not None and Path(src).exists() and os.path.samefile(src, path):
                raise HarvestError(f"{path}: output is the input {src}; refusing to overwrite it")
    return path


def atomic_write(
    path: str | os.PathLike, write: Callable[[IO[Any]], None], binary: bool = False
) -> None:
    """Call ``write(file)`` on a temp file in ``path``'s folder, then rename it to ``path``."""
    path = check_output(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(
            fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8", "newline": ""})
        ) as f:
            write(f)
        give_plain_mode(tmp)
        check_output(path)  # again: something may have appeared there while we wrote
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def give_plain_mode(path: str | os.PathLike) -> None:
    """mkstemp makes a file private (0600); give it the mode a plain ``open()`` would."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def atomic_text(path: str | os.PathLike, text: str) -> None:
    atomic_write(path, lambda f: f.write(text))


def atomic_torch_save(path: str | os.PathLike, obj: Any) -> None:
    import torch

    atomic_write(path, lambda f: torch.save(obj, f), binary=True)


_UNSAFE = re.compile(r"[^A-Za-z0-9._+=-]+")


def safe_file_name(name: str, fallback: str = "unnamed") -> str:
    """``name`` as one path component: separators and odd characters become ``_``, no leading
    dot (no hidden files, no ``..``)."""
    out = _UNSAFE.sub("_", str(name)).lstrip(".")
    return out[:120] or fallback


class Terminated(SystemExit):
    """Raised in the main thread on SIGTERM, so ``finally`` blocks and ``with`` exits run."""


def exit_on_sigterm() -> None:
    """Turn SIGTERM into :class:`Terminated` (exit code 143): temp files are then removed and
    logs closed exactly as for Ctrl-C."""

    def handler(signum: int, frame: Any) -> None:
        raise Terminated(128 + signum)

    signal.signal(signal.SIGTERM, handler)
