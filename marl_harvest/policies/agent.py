"""Decentralised execution: a trained policy acting for one arm inside ``harvest_v0.env()``.

The agent sees only its own arm's observation dict (``observation``, ``action_mask``) and
decodes greedily with the same network the batched trainer used. The static target
encoding is cached per episode (keyed by the targets' coordinates).
"""

from __future__ import annotations

import numpy as np
import torch

from marl_harvest.policies.model import HarvestPolicy
from marl_harvest.sim import split_observation


class PolicyAgent:
    def __init__(self, policy: HarvestPolicy, n_targets: int) -> None:
        if policy.cfg.formulation != "multi":
            raise ValueError("only multi-agent policies act per arm; this one is 'single'")
        self.policy, self.n = policy.eval(), n_targets
        self._key: bytes | None = None
        self._enc = None

    def act(self, observation: dict) -> int:
        obs = torch.as_tensor(np.asarray(observation["observation"]), dtype=torch.float32)[None]
        mask = torch.as_tensor(np.asarray(observation["action_mask"]) == 1)[None]
        m = (obs.shape[1] - 6 * self.n - 1) // 7
        xyz = split_observation(obs, self.n, m)["targets"][..., :3]
        key = xyz.numpy().tobytes()
        with torch.inference_mode():
            if key != self._key:
                self._key, self._enc = key, self.policy.encode(xyz)
            return int(self.policy.actor_logits(self._enc, obs, mask).argmax(1))
