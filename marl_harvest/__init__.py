"""marl-harvest: learned coordination of multi-arm fruit-harvesting robots.

The rules of docs/rules.md live once, in :mod:`marl_harvest.sim`; the PettingZoo
environment is :mod:`marl_harvest.harvest_v0`, the Gymnasium single-policy
environment is registered as ``marl_harvest/Harvest-v0``.
"""

import gymnasium

from marl_harvest.problem import Instance, Pick, Plan, Violation, validate

__version__ = "0.1.0"

if "marl_harvest/Harvest-v0" not in gymnasium.registry:
    gymnasium.register(
        id="marl_harvest/Harvest-v0",
        entry_point="marl_harvest.envs.single_policy:HarvestSingleEnv",
    )

__all__ = ["Instance", "Pick", "Plan", "Violation", "validate"]
