"""``marl-harvest experiment NAME``: the thesis's section-7 experiments (see ``common``)."""

from marl_harvest.experiments.common import (
    EXPERIMENTS,
    Options,
    Output,
    ScaledPolicySolver,
    add_experiment_command,
    cmd_experiment,
    run_experiment,
)

__all__ = [
    "EXPERIMENTS",
    "Options",
    "Output",
    "ScaledPolicySolver",
    "add_experiment_command",
    "cmd_experiment",
    "run_experiment",
]
