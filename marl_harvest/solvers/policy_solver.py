"""``policy:PATH``: a trained policy file as a planning method (greedy, or best of samples).

All instances of one shape decode as one batch; ``solve_time_s`` is the batch's time over
its size. A lone instance planned greedily takes the batch-of-one fast path instead
(:func:`marl_harvest.policies.decoding.plan_greedy`, the same plan). ``samples=K`` adds K
sampled rollouts per instance and ``augment`` decodes the eight symmetric images too,
keeping the best plan (replayed on the original instance).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from marl_harvest.policies import load_policy
from marl_harvest.policies.decoding import GreedyOne, plan_greedy, solve_batched
from marl_harvest.problem import Instance, Plan
from marl_harvest.solvers.base import solve_by_shape


class PolicySolver:
    batched = True
    valid_plans = True

    def __init__(self, path: str, samples: int = 0, augment: bool = False) -> None:
        self.path = path
        self.policy = load_policy(path)
        self.samples = samples
        self.augment = augment
        extra = ("" if not samples else f"+s{samples}") + ("+aug" if augment else "")
        self.name = f"policy:{path}{extra}"  # the same string get_solver parses
        self._greedy = GreedyOne(self.policy)  # keeps the last instance's encoding

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        def batch(group: Sequence[Instance]) -> list[Plan]:
            t0 = time.perf_counter()
            if len(group) == 1 and not self.samples and not self.augment:
                plans = [plan_greedy(self._greedy, group[0])]
            else:
                with torch.inference_mode():
                    plans = solve_batched(self.policy, group, self.samples, self.augment, seed)
            dt = (time.perf_counter() - t0) / len(group)
            for p in plans:
                p.solve_time_s = dt
            return plans

        return solve_by_shape(instances, batch)
