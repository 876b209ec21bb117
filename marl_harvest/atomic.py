"""Files written so that nothing is half-written, clobbered or placed where a name points.

* :class:`OutputGate`: one command's outputs. It takes all of the command's inputs once and
  checks every output against all of them, before the work (:meth:`OutputGate.check`,
  :meth:`OutputGate.folder`) and again at the write: while a gate is active (``with gate:``),
  every :func:`check_output` and :func:`atomic_write` in the process also checks its inputs,
  so files written deep in the library (a log's layout, an ``--out-dir``'s children, a
  run's checkpoints) are held to them too.
* :func:`atomic_write`: a temp file beside the target, then a rename; the temp file is removed
  on any exception (a SIGTERM too, once :func:`exit_on_sigterm` is installed). A rename
  replaces a name, never writes through it.
* :func:`check_output`: an output that exists must be a regular file (never a device, a FIFO,
  a directory or a symlink: those are refused, not replaced), and must not be one of the
  command's inputs (also through a hard link or a symlink to it); the folder it goes in must be
  a folder.
* :func:`plain_name`: a name that becomes a file name (a scenario's, a published policy's) is a
  plain name, or refused; :func:`safe_file_name` makes one from free text (a method's label).
"""

from __future__ import annotations

import contextvars
import os
import re
import signal
import stat
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

from marl_harvest.errors import HarvestError

#: The gates of the commands running now (``with gate:``); their inputs hold for every write.
_ACTIVE: contextvars.ContextVar[tuple[OutputGate, ...]] = contextvars.ContextVar(
    "marl_harvest_output_gates", default=()
)

_PathLike = str | os.PathLike


def _kind(mode: int) -> str:
    return (
        "a symbolic link" if stat.S_ISLNK(mode)
        else "a directory" if stat.S_ISDIR(mode)
        else "a FIFO" if stat.S_ISFIFO(mode)
        else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
        else "a socket" if stat.S_ISSOCK(mode)
        else "not a regular file"
    )  # fmt: skip


def _label(path: Path, flag: str | None) -> str:
    return f"{flag} {path}" if flag else str(path)


def _check_folder_above(path: Path, label: str) -> None:
    """The nearest existing folder above ``path`` must be a folder (a file there would fail
    the write only after the work)."""
    for parent in Path(os.path.abspath(path)).parents:
        if os.path.lexists(parent):
            if not os.path.isdir(parent):
                raise HarvestError(f"{label}: {parent} is not a directory")
            return


def _same_file(a: _PathLike, b: _PathLike) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):  # absent, unreadable, or a name with a NUL in it
        return False


def _active_inputs() -> list[Path]:
    return [p for gate in _ACTIVE.get() for p in gate.inputs]


def check_output(
    path: _PathLike, inputs: Iterable[_PathLike | None] = (), flag: str | None = None
) -> Path:
    """``path`` if it may be written: absent, or an existing regular file that is none of
    ``inputs`` (nor of an active :class:`OutputGate`'s), in a folder. ``flag`` names it."""
    path = Path(path)
    label = _label(path, flag)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    except NotADirectoryError:  # a file where a folder above it belongs
        _check_folder_above(path, label)
        raise HarvestError(f"{label}: a path above it is not a directory") from None
    except (OSError, ValueError) as e:
        why = getattr(e, "strerror", None) or str(e)
        raise HarvestError(f"{label}: cannot check the output path ({why})") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise HarvestError(
            f"{label}: output exists and is {_kind(st.st_mode)}; refusing to replace it"
        )
    if st is not None:
        for src in (*inputs, *_active_inputs()):
            if src is not None and str(src) != "" and _same_file(src, path):
                raise HarvestError(f"{label}: output is the input {src}; refusing to overwrite it")
    _check_folder_above(path, label)
    return path


class OutputGate:
    """Every output of one command, checked against all of its inputs.

    ``OutputGate(args.scenario, args.policy, ...)`` takes the inputs (None and "" are left out;
    lists are flattened); :meth:`check` checks an output file before the work, :meth:`folder`
    an output folder, :meth:`write` / :meth:`text` / :meth:`torch_save` write one atomically.
    Two outputs of one command may not be one file. ``with gate:`` makes its inputs hold for
    every write in the library while the command runs.
    """

    def __init__(self, *inputs: Any) -> None:
        self.inputs: list[Path] = []
        self._outputs: dict[str, str] = {}
        self._tokens: list[contextvars.Token] = []
        self.add_inputs(*inputs)

    def add_inputs(self, *inputs: Any) -> OutputGate:
        for p in inputs:
            if p is None or (isinstance(p, str) and not p):
                continue
            if isinstance(p, list | tuple | set | frozenset):
                self.add_inputs(*p)
            else:
                self.inputs.append(Path(p))
        return self

    def add_folder_inputs(self, folder: _PathLike, pattern: str = "*") -> OutputGate:
        """Every file directly in ``folder`` matching ``pattern`` (a run's own files)."""
        folder = Path(folder)
        if folder.is_dir():
            self.add_inputs(*(p for p in sorted(folder.glob(pattern)) if p.is_file()))
        return self

    def check(self, path: _PathLike, flag: str | None = None) -> Path:
        """``path`` if it may be written (see :func:`check_output`), recorded as an output."""
        path = check_output(path, self.inputs, flag)
        if flag is not None:  # two flags of one command naming one file
            key = os.path.join(os.path.realpath(path.parent), path.name)
            other = self._outputs.setdefault(key, flag)
            if other != flag:
                raise HarvestError(
                    f"{_label(path, flag)}: is also the {other} output; refusing to write it twice"
                )
        return path

    def folder(self, path: _PathLike, flag: str | None = None, derived: bool = False) -> Path:
        """An output folder: absent (made when written to) or a folder. One the user named
        may be a symlink to a folder; a ``derived`` one (a name the command made inside
        another) may not."""
        path = Path(path)
        label = _label(path, flag)
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            st = None
        except (OSError, ValueError) as e:
            why = getattr(e, "strerror", None) or str(e)
            raise HarvestError(f"{label}: cannot check the output folder ({why})") from None
        if st is not None:
            if derived and stat.S_ISLNK(st.st_mode):
                raise HarvestError(
                    f"{label}: output folder is a symbolic link; refusing to write through it"
                )
            if not os.path.isdir(path):
                raise HarvestError(f"{label}: exists and is not a directory")
        _check_folder_above(path, label)
        return path

    def write(self, path: _PathLike, write: Callable[[IO[Any]], object], binary: bool = False):
        self.check(path)
        atomic_write(path, write, binary, inputs=self.inputs)
        return Path(path)

    def text(self, path: _PathLike, text: str) -> Path:
        return self.write(path, lambda f: f.write(text))

    def torch_save(self, path: _PathLike, obj: Any) -> Path:
        import torch

        return self.write(path, lambda f: torch.save(obj, f), binary=True)

    def __enter__(self) -> OutputGate:
        self._tokens.append(_ACTIVE.set((*_ACTIVE.get(), self)))
        return self

    def __exit__(self, *exc: object) -> None:
        _ACTIVE.reset(self._tokens.pop())


def atomic_write(
    path: _PathLike,
    write: Callable[[IO[Any]], object],
    binary: bool = False,
    inputs: Iterable[_PathLike | None] = (),
) -> None:
    """Call ``write(file)`` on a temp file in ``path``'s folder, then rename it to ``path``
    (checked against ``inputs`` and the active gates' before and after the write)."""
    inputs = list(inputs)
    path = check_output(path, inputs)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        text_options: dict[str, Any] = {} if binary else {"encoding": "utf-8", "newline": ""}
        with os.fdopen(fd, "wb" if binary else "w", **text_options) as f:
            write(f)
        give_plain_mode(tmp)
        check_output(path, inputs)  # again: something may have appeared there while we wrote
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def give_plain_mode(path: _PathLike) -> None:
    """mkstemp makes a file private (0600); give it the mode a plain ``open()`` would."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def atomic_text(path: _PathLike, text: str) -> None:
    atomic_write(path, lambda f: f.write(text))


def atomic_torch_save(path: _PathLike, obj: Any) -> None:
    import torch

    atomic_write(path, lambda f: torch.save(obj, f), binary=True)


_UNSAFE = re.compile(r"[^A-Za-z0-9._+=-]+")
#: A plain name: letters, digits, ``_``, ``-`` and ``.``, not starting with a dot (so never
#: ``.``, ``..`` or a hidden file), no separators, at most 120 characters.
_PLAIN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,119}")
PLAIN_NAME_RULE = (
    "only letters, digits, '_', '-' and '.' (no separators), no leading dot, 1 to 120 characters"
)


def is_plain_name(name: object) -> bool:
    """Whether ``name`` can be a file name as it is, in any folder, without leaving it."""
    return isinstance(name, str) and _PLAIN.fullmatch(name) is not None


def plain_name(name: object, what: str) -> str:
    """``name`` if :func:`is_plain_name`, else a one-line error naming ``what`` it is."""
    if not is_plain_name(name):
        text = repr(name)
        text = text if len(text) <= 60 else text[:57] + "..."
        raise HarvestError(f"{what} {text}: not a plain name ({PLAIN_NAME_RULE})")
    return name  # type: ignore[return-value]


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
