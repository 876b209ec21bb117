"""The one implementation of the rules (docs/rules.md §3–5): a batched torch simulator."""

from marl_harvest.sim.rollout import follow_plans, rollout
from marl_harvest.sim.simulator import (
    HarvestSim,
    observation_dim,
    split_observation,
    split_state,
    state_dim,
)

__all__ = [
    "HarvestSim",
    "follow_plans",
    "observation_dim",
    "rollout",
    "split_observation",
    "split_state",
    "state_dim",
]
