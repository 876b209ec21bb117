"""Closed-loop controllers: a method acting online, one decision at a time, in any episode.

In the analytic simulation a method's plan *is* what happens. In physics, moves take their own
time and can fail, so a method has to act on what it sees when an arm becomes idle:

* a batched decision rule (``nearest_neighbour``, ``random``) is asked again at every decision,
  on the episode's own simulator (the rule is written once, in ``marl_harvest.solvers``);
* a multi-agent policy (``policy:PATH``, greedy) acts per arm from its observation and mask,
  exactly as inside ``harvest_v0.env()``;
* every other method (``ortools``, ``exact``, ``+ls``, sampled or single-policy decoding) plans
  analytically first, and the :class:`RouteFollower` keeps each arm to its planned route.

``controller_for(method, ...)`` picks the right one.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from marl_harvest.backends.analytic import Episode
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Plan
from marl_harvest.scenario import Scenario
from marl_harvest.solvers import get_solver
from marl_harvest.solvers.base import BatchedRuleSolver


class RuleController:
    """Asks a batched decision rule for the actor's action at every decision."""

    def __init__(self, solver: BatchedRuleSolver, seed: int = 0) -> None:
        self.solver = solver
        self.gen = torch.Generator().manual_seed(seed)

    def act(self, ep: Episode) -> int:
        if ep.sim.backend != "torch":
            raise TypeError("decision rules act on a torch simulator")
        return int(self.solver.decide(ep.sim, self.gen)[0])


class PolicyController:
    """A multi-agent policy deciding for the arm whose turn it is (greedy)."""

    def __init__(self, path: str, n_targets: int) -> None:
        from marl_harvest.policies.agent import PolicyAgent

        self.agent = PolicyAgent(_policy(path), n_targets)

    def act(self, ep: Episode) -> int:
        k = ep.actor
        return self.agent.act({"observation": ep.obs[k], "action_mask": ep.mask(k)})


class RouteFollower:
    """Keeps each arm to its planned route, whatever the durations turn out to be.

    The idle arm takes the first target of its route that is still free (a target whose move
    failed is free again, so it is retried in its planned place) when that is legal; else it
    WAITs; where WAIT is illegal too it takes the first legal target of its route, else what
    nearest neighbour would take.
    """

    def __init__(self, plan: Plan) -> None:
        self.routes = [[p.target for p in r] for r in plan.routes]
        self.fallback = RuleController(get_solver("nearest_neighbour"))

    def act(self, ep: Episode) -> int:
        k, n = ep.actor, ep.n
        mask = ep.mask(k)
        free = ~ep.sim.ops.numpy(ep.sim.claimed[0])
        todo = [j for j in self.routes[k] if free[j]]
        if todo and mask[todo[0]]:
            return todo[0]
        if mask[n]:
            return n
        for j in todo:
            if mask[j]:
                return j
        return self.fallback.act(ep)


def is_online(method: str) -> bool:
    """Whether ``method`` acts closed-loop (else it plans first and its routes are followed)."""
    if method.startswith("policy:"):
        return "+" not in method.removeprefix("policy:") and _formulation(method) == "multi"
    return isinstance(get_solver(method), BatchedRuleSolver)


@functools.lru_cache(maxsize=8)
def _policy(path: str):
    """A policy file loaded once per process (the controllers of many episodes share it)."""
    from marl_harvest.policies import load_policy

    return load_policy(path)


def _formulation(method: str) -> str:
    return _policy(method.removeprefix("policy:")).cfg.formulation


def controller_for(
    method: str,
    instance: Instance,
    seed: int = 0,
    time_limit: float | None = None,
    plan: Plan | None = None,
) -> RuleController | PolicyController | RouteFollower:
    """The closed-loop controller of ``method`` for ``instance`` (see the module docstring).

    ``plan``: the method's analytic plan, if already computed (route-following methods).
    """
    if is_online(method):
        if method.startswith("policy:"):
            return PolicyController(method.removeprefix("policy:"), instance.n_targets)
        return RuleController(get_solver(method), seed)
    if plan is None:
        plan = get_solver(method, time_limit).solve([instance], seed=seed)[0]
    return RouteFollower(plan)


def run_episode(
    ep: Episode,
    controller: RuleController | PolicyController | RouteFollower,
    after_step: Callable[[Episode], None] | None = None,
) -> Sequence[tuple[int, int, float]]:
    """Play the episode to its end with ``controller``; return its decisions.

    ``after_step(ep)`` is called after every decision (e.g. to grab a frame).
    """
    limit = 64 * ep.sim.max_steps
    for step in range(limit):
        if ep.done:
            break
        k = ep.actor
        action = int(controller.act(ep))
        mask = ep.mask(k)
        if not (0 <= action < len(mask) and mask[action]):  # checked before it is played
            what = "WAIT" if action == ep.n else f"action {action}"
            raise HarvestError(f"{type(controller).__name__}, decision {step}: arm {k} picked "
                               f"{what}, which its mask forbids")  # fmt: skip
        ep.step(action)
        if after_step is not None:
            after_step(ep)
    else:
        raise RuntimeError(f"the episode did not end within {limit} decisions")
    return ep.sim.decisions(0)


def episode_moves(scenario: Scenario, moves: int, seed: int = 0, progress: bool = False) -> Any:
    """A :class:`~marl_harvest.physics.calibrate.Calibration` of the moves real episodes make:
    nearest neighbour plays the scenario's instances (seeds ``seed``, ``seed + 1``, ...) closed
    loop in PyBullet until ``moves`` picks succeeded; each pick's distance runs from where its
    gripper started (the physics' own sample) to its apple. Episodes move between neighbouring
    apples, from grasp poses, which random single moves (``calibrate.calibrate``) do not show."""
    from tqdm import tqdm

    from marl_harvest.physics.calibrate import fit_moves

    dist: list[float] = []
    dur: list[float] = []
    samples: list[Any] = []
    failed = 0
    bar = tqdm(total=moves, unit="move", desc="episodes", disable=not progress, leave=False)
    k = seed
    while len(samples) < moves:
        inst = scenario.generate(1, k)[0]
        k += 1
        ep = play_in_physics(scenario, inst, "nearest_neighbour", k)
        try:
            for mv in ep.record.moves:
                if mv.target < 0 or len(samples) >= moves:  # a yield, or enough
                    continue
                if mv.failed:
                    failed += 1
                    continue
                dist.append(float(np.linalg.norm(inst.targets[mv.target] - mv.path[0].tip)))
                dur.append(mv.duration)
                samples.append(mv)
                bar.update(1)
        finally:
            ep.close()
    bar.close()
    return fit_moves(dist, dur, samples, failed)


def play_in_physics(
    scenario: Scenario,
    inst: Instance,
    method: str,
    seed: int = 0,
    time_limit: float | None = None,
    physics: Any = None,
    safety_mask: bool = True,
    plan=None,
    frames: list | None = None,
    outcomes=None,
):
    """Play ``inst`` with ``method``'s controller in PyBullet; return the finished episode.

    ``frames``: if a list, one ``rgb_array`` image per decision is appended (for GIFs).
    """
    from marl_harvest.backends.pybullet import PhysicsEpisode

    ep = PhysicsEpisode(scenario, physics, safety_mask)
    ep.reset(instance=inst, outcomes=outcomes)  # outcomes: injected grasp failures (§8)
    controller = controller_for(method, inst, seed, time_limit, plan)
    if frames is not None:
        frames.append(ep.rgb())
    run_episode(ep, controller, None if frames is None else lambda e: frames.append(e.rgb()))
    return ep
