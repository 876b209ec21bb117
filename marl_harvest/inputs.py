"""The one input gate: every file read with a size limit, every number parsed with bounds.

The documented limits live here, once (the README's "Bad input: what is guaranteed" lists
them); the schema checks of instances, plans and scenarios, the command-line types of
:mod:`marl_harvest.argtypes` and the solvers all read them from this module.

- :func:`read_file` reads a regular file of at most ``limit`` bytes (it never reads more than
  ``limit + 1``); a device (``/dev/zero``), a FIFO, a socket or a directory is refused
  before it is opened for reading.
- :func:`load_json` and :func:`load_toml` parse on top of it and turn every parse failure
  into :class:`HarvestError`: bad syntax, text that is not UTF-8, nesting deep enough to
  exhaust the recursion limit, and numbers longer than :data:`MAX_NUMBER_LENGTH` (Python's
  int-string limit would otherwise raise a plain ``ValueError``).
- :func:`number` is the bounded-number parser: a string or a number (never a bool), at most
  :data:`MAX_NUMBER_LENGTH` characters, finite, within a range. :func:`check_seed` and
  :func:`check_time_limit` are its two most common uses.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import stat
import tomllib
from typing import Any

from marl_harvest.errors import HarvestError

# --------------------------------------------------------------------------- the limits

#: Bytes of an instances or plans JSON file: 1 GiB, about 16 million targets or 20 million
#: picks (the parsed file takes about twice its size in memory).
MAX_DATA_BYTES = 1 << 30
#: Bytes of a small text file: a scenario TOML, a training summary, a policy's model card.
MAX_TEXT_BYTES = 4 << 20
#: Characters of one number in a file or an argument (digits, sign, point and exponent):
#: Python's own limit for converting a string to an integer (``sys.int_info``), so no
#: number reaches that conversion's plain ``ValueError`` or its quadratic time.
MAX_NUMBER_LENGTH = 4300
#: Arms of an instance and of a scenario (every path: scenario, instances file, Python API).
MAX_ARMS = 64
#: Targets of an instance and of a scenario; also the picks of one plan (a valid plan picks
#: each target once). Beyond it generating, and every method after it, takes hours or runs
#: out of memory instead of failing.
MAX_TARGETS = 100_000
MAX_PICKS = MAX_TARGETS
#: Segments of an instance's optional tree skeleton (drawing only).
MAX_SEGMENTS = 100_000
#: Instances of one ``generate`` call, one instances file, and plans of one plans file.
MAX_INSTANCES = 1_000_000
#: Targets of one ``generate`` call, all instances together: its file (about 63 bytes per
#: target) then stays within :data:`MAX_DATA_BYTES`, so ``solve`` reads what ``generate``
#: wrote.
MAX_POINTS = 10_000_000
#: Seeds are integers in ``0..MAX_SEED``: OR-Tools' seed is a signed 32-bit integer, and
#: derived seeds (``seed * 1_000_003 + i`` for torch) stay below torch's 2^64.
MAX_SEED = 2**31 - 1
#: The longest time limit of any method, seconds per instance (one day).
MAX_TIME_LIMIT = 86_400.0
#: Simulator evaluations of one ``+search --budget-evals`` instance (about a minute at n = 20).
MAX_BUDGET_EVALS = 100_000
#: Timed PyBullet moves of one ``calibrate`` run (a few minutes).
MAX_CALIBRATION_MOVES = 10_000
#: Torch threads of a training process.
MAX_THREADS = 1024


# --------------------------------------------------------------------------- files


def _size(n: int) -> str:
    for unit, shift in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << shift and n % (1 << shift) == 0:
            return f"{n >> shift} {unit}"
    return f"{n} bytes"


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def read_file(
    path: str | os.PathLike,
    limit: int = MAX_DATA_BYTES,
    what: str = "an input file",
    error: type[HarvestError] = HarvestError,
) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` of them.

    A missing file, a directory, a device, a FIFO or a socket, and a file over the limit raise
    ``error`` (a :class:`HarvestError`) naming the file (and the limit); at most ``limit + 1``
    bytes are ever read, so a file that grows while it is read is refused too.
    """
    p = os.fspath(path)
    try:
        st = os.stat(p)  # before opening: opening a FIFO for reading blocks
    except (FileNotFoundError, NotADirectoryError):
        raise error(f"{p}: file not found") from None
    except OSError as e:
        raise error(f"{p}: cannot be read ({e.strerror or e})") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{p}: is a directory, not {what}")
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{p}: is {_kind(st.st_mode)}, not a regular file, so not {what}")
    if st.st_size > limit:
        raise error(f"{p}: {st.st_size} bytes, over the limit of {_size(limit)} for {what}")
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        raise error(f"{p}: cannot be read ({e.strerror or e})") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):  # replaced since the stat
            raise error(f"{p}: not a regular file, so not {what}")
        try:
            data = f.read(limit + 1)
        except OSError as e:
            raise error(f"{p}: cannot be read ({e.strerror or e})") from None
    if len(data) > limit:
        raise error(f"{p}: over the limit of {_size(limit)} for {what}")
    return data


class _TooLong(ValueError):
    """A number literal longer than MAX_NUMBER_LENGTH (raised from inside the parser)."""


def _json_int(text: str) -> int:
    if len(text) > MAX_NUMBER_LENGTH:
        raise _TooLong(len(text))
    return int(text)


def _toml_float(text: str) -> float:
    if len(text) > MAX_NUMBER_LENGTH:
        raise _TooLong(len(text))
    return float(text)


def _too_long(p: str, e: _TooLong) -> str:
    return f"{p}: a number of {e.args[0]} characters (at most {MAX_NUMBER_LENGTH})"


def load_json(
    path: str | os.PathLike,
    what: str = "a JSON file",
    limit: int = MAX_DATA_BYTES,
    error: type[HarvestError] = HarvestError,
) -> Any:
    """The JSON value of the file ``path`` (read by :func:`read_file`); any failure raises
    ``error`` naming the file. Numbers are plain Python ints and floats, as ``json.load``
    gives them (``NaN``, ``Infinity`` included: the schema checks say which key is wrong)."""
    p = os.fspath(path)
    data = read_file(p, limit, what, error)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{p}: not valid UTF-8 JSON ({e})") from None
    try:
        return json.loads(text, parse_int=_json_int)
    except _TooLong as e:
        raise error(_too_long(p, e)) from None
    except json.JSONDecodeError as e:
        raise error(f"{p}: not valid UTF-8 JSON ({e})") from None
    except RecursionError:
        raise error(f"{p}: JSON nested too deeply to be {what}") from None
    except ValueError as e:  # e.g. the int-string limit, where a caller changed it
        raise error(f"{p}: not valid JSON for {what} ({_first_line(e)})") from None


def load_toml(
    path: str | os.PathLike,
    what: str = "a TOML file",
    limit: int = MAX_TEXT_BYTES,
    error: type[HarvestError] = HarvestError,
) -> dict[str, Any]:
    """The table of the TOML file ``path`` (read by :func:`read_file`); any failure raises
    ``error`` naming the file."""
    p = os.fspath(path)
    data = read_file(p, limit, what, error)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{p}: not UTF-8 text, so not a TOML file ({e.reason})") from None
    try:
        return tomllib.loads(text, parse_float=_toml_float)
    except _TooLong as e:
        raise error(_too_long(p, e)) from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{p}: not valid TOML ({e})") from None
    except RecursionError:
        raise error(f"{p}: TOML nested too deeply to be {what}") from None
    except ValueError as e:  # an integer beyond Python's int-string limit
        why = _first_line(e).split(";")[0]
        raise error(f"{p}: not valid TOML for {what} ({why})") from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


# --------------------------------------------------------------------------- numbers


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _allowed(integer: bool, low: float | None, high: float | None, low_open: bool) -> str:
    kind = "an integer" if integer else "a finite number"
    if low is not None and high is not None and integer and not low_open:
        return f"{kind} in {low}..{high}"
    parts = []
    if low is not None:
        parts.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        parts.append(f"<= {high:g}")
    return " ".join([kind, " and ".join(parts)]).strip()


def number(
    value: Any,
    what: str,
    *,
    integer: bool = False,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    text: bool = False,
) -> Any:
    """The bounded-number parser: ``value`` (a number from a file or the API, or with ``text``
    a string from the command line; a bool is no number, nor is a string in a file) as an
    ``int`` (``integer``) or a ``float``, at most :data:`MAX_NUMBER_LENGTH` characters long,
    finite, and in ``[low, high]`` (``low`` excluded with ``low_open``). Anything else raises
    :class:`HarvestError` that starts with ``what`` and says what is allowed."""
    allowed = _allowed(integer, low, high, low_open)
    if isinstance(value, str) and text:
        stripped = value.strip()
        if len(stripped) > MAX_NUMBER_LENGTH:
            raise HarvestError(f"{what}: expected {allowed}, got {len(stripped)} characters")
        try:
            value = int(stripped) if integer else float(stripped)
        except ValueError:
            raise HarvestError(f"{what}: expected {allowed}, got {_short(stripped)}") from None
    elif isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise HarvestError(f"{what}: expected {allowed}, got {_short(value)}")
    if integer:
        if not isinstance(value, numbers.Integral):
            raise HarvestError(f"{what}: expected {allowed}, got {_short(value)}")
        value = int(value)
    else:
        try:
            value = float(value)
        except OverflowError:  # an integer beyond float range
            value = math.inf
        if not math.isfinite(value):
            raise HarvestError(f"{what}: expected {allowed}, got {value} (not finite)")
    if (low is not None and (value < low or (low_open and value == low))) or (
        high is not None and value > high
    ):
        shown = value if integer and len(str(value)) <= 40 else f"{value:.6g}"
        raise HarvestError(f"{what}: expected {allowed}, got {shown}")
    return value


def check_seed(value: Any, what: str = "seed") -> int:
    """A seed: an integer in ``0..MAX_SEED`` (every ``--seed`` and every API seed)."""
    return number(value, what, integer=True, low=0, high=MAX_SEED)


def check_time_limit(value: Any, what: str = "time limit") -> float:
    """A time limit in seconds: ``0 < value <= MAX_TIME_LIMIT`` (every method)."""
    return number(value, what, low=0, low_open=True, high=MAX_TIME_LIMIT)


__all__ = [
    "MAX_ARMS",
    "MAX_DATA_BYTES",
    "MAX_INSTANCES",
    "MAX_NUMBER_LENGTH",
    "MAX_PICKS",
    "MAX_POINTS",
    "MAX_SEED",
    "MAX_SEGMENTS",
    "MAX_TARGETS",
    "MAX_TEXT_BYTES",
    "MAX_TIME_LIMIT",
    "check_seed",
    "check_time_limit",
    "load_json",
    "load_toml",
    "number",
    "read_file",
]
