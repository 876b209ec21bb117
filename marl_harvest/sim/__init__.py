"""The one implementation of the rules (docs/rules.md §3–5): per-row kernels
(:mod:`marl_harvest.sim.kernel`) behind one simulator for one instance or a batch."""

from marl_harvest.sim.features import (
    OBSERVATION_LAYOUT_VERSION,
    observation_dim,
    split_observation,
    split_state,
    state_dim,
)
from marl_harvest.sim.rollout import OpenLoop, PlanTeacher, execute_open_loop, follow_plans, rollout
from marl_harvest.sim.simulator import HarvestSim

__all__ = [
    "HarvestSim",
    "OpenLoop",
    "execute_open_loop",
    "OBSERVATION_LAYOUT_VERSION",
    "PlanTeacher",
    "follow_plans",
    "observation_dim",
    "rollout",
    "split_observation",
    "split_state",
    "state_dim",
]
