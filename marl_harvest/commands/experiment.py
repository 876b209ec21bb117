"""``marl-harvest experiment NAME``: the thesis's sweeps (see :mod:`marl_harvest.experiments`)."""

from __future__ import annotations

from typing import Any

from marl_harvest.experiments import add_experiment_command


def add_commands(sub: Any) -> None:
    add_experiment_command(sub)
