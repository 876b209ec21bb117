"""Argparse ``type=`` functions that refuse impossible numbers at the command line.

Each raises :class:`argparse.ArgumentTypeError` with a sentence saying what is allowed, which
argparse prints as a usage line and one error line naming the flag, then exits 2: a bad flag
is refused before any work is done or any file is written.
"""

from __future__ import annotations

import argparse
from typing import Any, NoReturn

from marl_harvest.errors import HarvestError
from marl_harvest.inputs import (
    MAX_ARMS,
    MAX_BUDGET_EVALS,
    MAX_CALIBRATION_MOVES,
    MAX_INSTANCES,
    MAX_SEED,
    MAX_TARGETS,
    MAX_TIME_LIMIT,
    number,
)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser whose errors are two lines: the usage, joined into one, and the error.

    Subcommands inherit the class (``add_subparsers`` builds them with ``type(self)``)."""

    def error(self, message: str) -> NoReturn:
        usage = " ".join(self.format_usage().split())
        self.exit(2, f"{usage}\n{self.prog}: error: {message}\n")


def _arg(text: str, **bounds: Any) -> Any:
    """:func:`marl_harvest.inputs.number` (digits, finite, range) as argparse wants it."""
    try:
        return number(text, "expected", text=True, **bounds)
    except HarvestError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("expected: ")) from None


def non_negative_int(text: str) -> int:
    """An integer >= 0 (sample counts)."""
    return _arg(text, integer=True, low=0)


def positive_int(text: str) -> int:
    """An integer >= 1 (counts, sizes)."""
    return _arg(text, integer=True, low=1)


def finite_float(text: str) -> float:
    """Any finite number (no nan, no inf)."""
    return _arg(text)


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (times on a timeline)."""
    return _arg(text, low=0)


def positive_float(text: str) -> float:
    """A finite number > 0 (rates)."""
    return _arg(text, low=0, low_open=True)


def seed(text: str) -> int:
    """A seed: an integer in 0..MAX_SEED (2^31 - 1: OR-Tools' 32 bits, torch's 64)."""
    return _arg(text, integer=True, low=0, high=MAX_SEED)


def time_limit(text: str) -> float:
    """Seconds per instance of any method: > 0 and at most MAX_TIME_LIMIT (one day)."""
    return _arg(text, low=0, low_open=True, high=MAX_TIME_LIMIT)


def arm_count(text: str) -> int:
    """Arms of an instance: 1..MAX_ARMS (the documented limit)."""
    return _arg(text, integer=True, low=1, high=MAX_ARMS)


def target_count(text: str) -> int:
    """Targets of an instance: 1..MAX_TARGETS (the documented limit)."""
    return _arg(text, integer=True, low=1, high=MAX_TARGETS)


def target_counts(text: str) -> tuple[int, ...]:
    """Comma-separated target counts ``N,N,...``, each in 1..MAX_TARGETS."""
    return tuple(target_count(part) for part in text.split(","))


def budget_evals(text: str) -> int:
    """Simulator evaluations per instance: 1..MAX_BUDGET_EVALS."""
    return _arg(text, integer=True, low=1, high=MAX_BUDGET_EVALS)


def move_count(text: str) -> int:
    """Timed moves of a calibration: 1..MAX_CALIBRATION_MOVES."""
    return _arg(text, integer=True, low=1, high=MAX_CALIBRATION_MOVES)


def instance_count(text: str) -> int:
    """Instances of one call: 1..MAX_INSTANCES (the documented limit)."""
    return _arg(text, integer=True, low=1, high=MAX_INSTANCES)


__all__ = [
    "ArgumentParser",
    "arm_count",
    "finite_float",
    "instance_count",
    "non_negative_float",
    "non_negative_int",
    "positive_float",
    "positive_int",
    "seed",
    "target_count",
    "target_counts",
    "time_limit",
]
