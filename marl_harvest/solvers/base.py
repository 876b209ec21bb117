"""The common interface of every method: instances in, plans out, through the simulator.

Budgets. A method with a time limit (``ortools``, ``ortools_relaxed``, ``exact``, ``+ls``,
``+search``) counts everything it does for an instance inside that instance's limit: building
matrices or tables, its first plan, and every later batch. It checks a :class:`Deadline`
inside its inner loops and sizes each batch from the measured cost of the last, so a limit
holds to within 10 % + 50 ms from the first plan on (the first plan always comes out, however
small the limit). Start-up costs of a fresh process (numba compiling or loading its kernels,
torch's first calls, the first full garbage collection after the imports) are paid in the
solver's constructor (:func:`settle` and each method's warm-up), before any clock starts.
A limit is checked by :func:`check_time_limit`: finite, above zero (or zero where that means
"the first plan only"), at most :data:`MAX_TIME_LIMIT`.
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch
from tqdm import tqdm

from marl_harvest.inputs import MAX_TIME_LIMIT, number  # the largest time limit of any method
from marl_harvest.problem import Instance, Plan, default_homes
from marl_harvest.sim import HarvestSim, rollout

Clock = Callable[[], float]


def check_time_limit(method: str, seconds: float | None, allow_zero: bool = False) -> None:
    """HarvestError naming ``method`` unless ``seconds`` is None or a finite number > 0 (>= 0
    with ``allow_zero``: the first plan only) and at most :data:`MAX_TIME_LIMIT`: every timed
    method's rule, through the one bounded-number parser."""
    if seconds is not None:
        what = f"{method}: time limit"
        number(seconds, what, low=0, low_open=not allow_zero, high=MAX_TIME_LIMIT)


class Timer(Protocol):
    """What a batch sizer needs of a budget: its clock, the time left, whether it is up."""

    clock: Clock

    def left(self) -> float: ...

    def expired(self) -> bool: ...


class Deadline:
    """A time budget that starts now: ``seconds`` on ``clock`` (``time.perf_counter``; tests
    inject their own, so that a budget's logic can be checked without wall time)."""

    def __init__(self, seconds: float, clock: Clock | None = None) -> None:
        self.clock = clock or time.perf_counter
        self.start = self.clock()
        self.at = self.start + seconds

    def left(self) -> float:
        """Seconds left (negative once past)."""
        return self.at - self.clock()

    def expired(self) -> bool:
        return self.clock() >= self.at

    def elapsed(self) -> float:
        return self.clock() - self.start


_SETTLED = False


def settle() -> None:
    """Pay a fresh process's garbage-collection debt before a budget's clock starts.

    A full collection walks every tracked object: after importing torch about 170,000 of them
    (about 0.1 s), and it recurs whenever enough new objects have survived, so it would land
    inside some budget now and then (measured: 100-116 ms pauses inside 100 ms budgets of
    ``+ls``). Timed solvers' constructors call this once per process: one collection, then
    ``gc.freeze()`` moves the survivors (the imported libraries, the loaded models) to the
    permanent generation, so later collections walk only what was made after it."""
    global _SETTLED
    if not _SETTLED:
        gc.collect()
        gc.freeze()
        _SETTLED = True


def tiny_instance(m: int) -> Instance:
    """Three targets for ``m`` arms: what warm-ups run on (every code path, milliseconds)."""
    targets = [[0.2, 0.3, 0.1], [0.4, 0.1, 0.9], [0.6, 0.2, 0.5]]
    return Instance(default_homes(m), np.array(targets, dtype=np.float64))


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
