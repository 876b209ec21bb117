"""Learned policies: pointer-network models, decoding through the simulator, and files."""

from marl_harvest.policies.model import HarvestPolicy, PolicyConfig, load_policy, save_policy

__all__ = ["HarvestPolicy", "PolicyConfig", "load_policy", "save_policy"]
