"""Decentralised execution: a trained policy acting for one arm inside ``harvest_v0.env()``.

The agent sees only its own arm's observation dict (``observation``, ``action_mask``) and
decodes greedily with the same network the batched trainer used, through the batch-of-one
fast path (:class:`marl_harvest.policies.decoding.GreedyOne`): the static target encoding
is cached per episode (keyed by the targets' coordinates) and each decision gives the
action the batched decoder would.
"""

from __future__ import annotations

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.policies.decoding import GreedyOne
from marl_harvest.policies.model import HarvestPolicy


class PolicyAgent:
    def __init__(self, policy: HarvestPolicy, n_targets: int) -> None:
        if policy.cfg.formulation != "multi":
            raise ValueError("only multi-agent policies act per arm; this one is 'single'")
        self.policy, self.n = policy.eval(), n_targets
        self._greedy = GreedyOne(policy)

    def act(self, observation: dict) -> int:
        """The greedy action for one arm's observation dict (``observation``, ``action_mask``)."""
        obs = np.asarray(observation["observation"], dtype=np.float32)
        mask = np.asarray(observation["action_mask"]) == 1
        if mask.shape != (self.n + 1,):
            raise HarvestError(f"action_mask of shape {mask.shape}, for {self.n} targets")
        if not obs.flags.writeable:  # torch.from_numpy wants a writable array
            obs = obs.copy()
        return self._greedy.act(obs, mask)
