"""The one implementation of the rules (docs/rules.md §3–5): a batched torch simulator."""

from marl_harvest.sim.features import (
    OBSERVATION_LAYOUT_VERSION,
    observation_dim,
    split_observation,
    split_state,
    state_dim,
)
from marl_harvest.sim.rollout import follow_plans, rollout
from marl_harvest.sim.simulator import HarvestSim

__all__ = [
    "HarvestSim",
    "OBSERVATION_LAYOUT_VERSION",
    "follow_plans",
    "observation_dim",
    "rollout",
    "split_observation",
    "split_state",
    "state_dim",
]
