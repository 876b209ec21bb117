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

from marl_harvest.errors import HarvestError
from marl_harvest.policies import load_policy
from marl_harvest.policies.decoding import GreedyOne, plan_greedy, solve_batched
from marl_harvest.policies.model import HarvestPolicy
from marl_harvest.problem import Instance, Plan
from marl_harvest.solvers.base import solve_by_shape

#: The most sampled rollouts per instance (and symmetry): all of them run as one batch.
MAX_SAMPLES = 10_000
#: The most targets a policy plans for: its attention over the targets takes memory that grows
#: with n^2 (about 0.3 GB at 3,000 targets, 350 GB at 100,000) and time faster still.
MAX_TARGETS = 5_000


def check_target_count(path: str, n: int, where: str = "the instances") -> None:
    """HarvestError naming the policy when ``n`` targets are more than it plans for."""
    if n > MAX_TARGETS:
        raise HarvestError(
            f"policy {path}: {where} has {n} targets, more than the {MAX_TARGETS} a policy "
            "plans for (its attention takes memory that grows with n^2)"
        )


def check_arm_count(policy: HarvestPolicy, path: str, m: int, where: str = "the instances") -> None:
    """HarvestError naming the policy, its arm count and ``m`` when it cannot act for m arms:
    per-arm decoders serve exactly their count, shared ones up to their arm-id table."""
    cfg = policy.cfg
    if cfg.formulation == "multi" and not cfg.share_decoders:
        if m != cfg.n_arms:
            raise HarvestError(
                f"policy {path}: has per-arm decoders for {cfg.n_arms} arms, {where} has {m} "
                f"arms; use a policy trained for {m} arms (or with share_decoders)"
            )
    elif m > cfg.max_arms:
        raise HarvestError(
            f"policy {path}: knows at most {cfg.max_arms} arms ({cfg.formulation} formulation, "
            f"arm-id table of {cfg.max_arms}), {where} has {m} arms"
        )


class PolicySolver:
    batched = True
    valid_plans = True

    def __init__(self, path: str, samples: int = 0, augment: bool = False) -> None:
        self.path = path
        if not 0 <= samples <= MAX_SAMPLES:
            raise HarvestError(f"policy {path}: samples must be in 0..{MAX_SAMPLES}, got {samples}")
        self.policy = load_policy(path)
        self.samples = samples
        self.augment = augment
        extra = ("" if not samples else f"+s{samples}") + ("+aug" if augment else "")
        self.name = f"policy:{path}{extra}"  # the same string get_solver parses
        self._greedy = GreedyOne(self.policy)  # keeps the last instance's encoding

    def check_arms(self, instances: Sequence[Instance]) -> None:
        """Refuse, before any decoding, instances whose arm count the policy cannot serve."""
        for i, inst in enumerate(instances):
            check_arm_count(self.policy, self.path, inst.n_arms, f"instance {i}")
            check_target_count(self.path, inst.n_targets, f"instance {i}")

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        self.check_arms(instances)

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
