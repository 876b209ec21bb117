"""The common interface of every method: instances in, SPEC plans out, through the simulator."""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Protocol

import torch

from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim, rollout


class Solver(Protocol):
    name: str

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]: ...


def target_or_wait(sim: HarvestSim, choice: torch.Tensor, has_target: torch.Tensor) -> torch.Tensor:
    """The chosen target where the actor has a legal one, else WAIT (action n)."""
    return torch.where(has_target, choice, sim.n)


class BatchedRuleSolver:
    """A method that is a batched decision rule: all instances of one shape step together.

    ``solve_time_s`` of each plan is the batch's wall time divided by its size.
    """

    name = "rule"

    def decide(self, sim: HarvestSim, gen: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        plans: list[Plan | None] = [None] * len(instances)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, inst in enumerate(instances):
            groups.setdefault((inst.n_arms, inst.n_targets), []).append(i)
        gen = torch.Generator().manual_seed(seed)
        for idx in groups.values():
            t0 = time.perf_counter()
            sim = HarvestSim.from_instances([instances[i] for i in idx])
            rollout(sim, lambda s: self.decide(s, gen))
            dt = (time.perf_counter() - t0) / len(idx)
            for i, plan in zip(idx, sim.plans(dt), strict=True):
                plans[i] = plan
        return [p for p in plans if p is not None]
