"""The common interface of every method: instances in, plans out, through the simulator."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import torch
from tqdm import tqdm

from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim, rollout


class Solver(Protocol):
    name: str

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]: ...


def target_or_wait(sim: HarvestSim, choice: torch.Tensor, has_target: torch.Tensor) -> torch.Tensor:
    """The chosen target where the actor has a legal one, else WAIT (action n)."""
    return torch.where(has_target, choice, sim.n)


def solve_by_shape(
    instances: Sequence[Instance], solve_batch: Callable[[Sequence[Instance]], list[Plan]]
) -> list[Plan]:
    """Run ``solve_batch`` once per group of instances with the same (arms, targets) shape."""
    plans: list[Plan | None] = [None] * len(instances)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, inst in enumerate(instances):
        groups.setdefault((inst.n_arms, inst.n_targets), []).append(i)
    for idx in groups.values():
        for i, plan in zip(idx, solve_batch([instances[i] for i in idx]), strict=True):
            plans[i] = plan
    return [p for p in plans if p is not None]


def rollout_with_progress(
    sim: HarvestSim, decide: Callable[[HarvestSim], torch.Tensor], desc: str
) -> None:
    """``rollout``, with a bar of targets picked on stderr once a batch takes over 2 s.

    Only on a terminal; the count is read every 64 decisions, outside the batched step."""
    total = sim.B * sim.n
    with tqdm(total=total, desc=desc, unit="pick", file=sys.stderr, delay=2.0, leave=False,
              disable=not sys.stderr.isatty()) as bar:  # fmt: skip
        if bar.disable:
            rollout(sim, decide)
            return
        calls = 0

        def policy(s: HarvestSim) -> torch.Tensor:
            nonlocal calls
            calls += 1
            if calls % 64 == 0:
                bar.update(total - int(s.n_left.sum()) - bar.n)
            return decide(s)

        rollout(sim, policy)


class BatchedRuleSolver:
    """A method that is a batched decision rule: all instances of one shape step together.

    ``solve_time_s`` of each plan is the batch's wall time divided by its size.
    """

    name = "rule"
    batched = True  # all instances of one shape step together

    def decide(self, sim: HarvestSim, gen: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        gen = torch.Generator().manual_seed(seed)

        def batch(group: Sequence[Instance]) -> list[Plan]:
            t0 = time.perf_counter()
            sim = HarvestSim.from_instances(group)
            rollout_with_progress(sim, lambda s: self.decide(s, gen), self.name)
            return sim.plans((time.perf_counter() - t0) / len(group))

        return solve_by_shape(instances, batch)
