"""Playing a method's plan on a backend: the episode that a log or a report is made of.

* analytic: the plan *is* the episode; :func:`decisions_from_plan` re-simulates it to recover
  its decision log, waits included;
* pybullet: the method's controller plays the instance in the physics world
  (:func:`~marl_harvest.backends.control.play_in_physics`), closed loop or following the plan.

:func:`play_plan` does either and returns a :class:`PlayedPlan`; the logging layer records it
(``marl_harvest.logging.play_and_record``, the tail of ``marl-harvest run`` and ``simulate``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from marl_harvest.backends import check_backend
from marl_harvest.problem import Instance, Plan
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim, follow_plans

#: A decision log: (arm, action, time) in decision order, action ``n`` = WAIT; or
#: ``HarvestSim.decisions(raw=True)``'s (arm, code, time, z), yields included.
Decisions = list[tuple[Any, ...]]


def decisions_from_plan(instance: Instance, plan: Plan) -> Decisions:
    """The decision log of a plan: re-simulated (so its waits appear) when that reproduces it.

    A plan whose starts are not decision instants of the decision process (hand-made, say)
    gives its picks alone, in start order.
    """
    sim = HarvestSim.from_instances([instance], backend="numpy")
    try:
        follow_plans(sim, [plan])
        again = sim.plans()[0]
        same = [[(p.target, p.start) for p in r] for r in again.routes] == [
            [(p.target, p.start) for p in r] for r in plan.routes
        ] and again.yields == plan.yields
    except RuntimeError:
        same = False
    if same:  # the yields' heights ride along only where there are yields
        return sim.decisions(0, raw=True) if any(again.yields) else sim.decisions(0)
    picks = [(p.start, k, p.target) for k, r in enumerate(plan.routes) for p in r]
    return [(k, j, s) for s, k, j in sorted(picks)]


@dataclass
class PlayedPlan:
    """A plan played on a backend. Close it (or use it as a context manager): a PyBullet
    episode holds its physics world open until then, so that it can still be recorded."""

    backend: str
    instance: Instance
    plan: Plan
    #: Analytic: the plan's decision log (:func:`decisions_from_plan`).
    decisions: Decisions | None = None
    #: PyBullet: the finished :class:`~marl_harvest.backends.pybullet.PhysicsEpisode`.
    episode: Any = None
    #: Seconds the playing took.
    wall_s: float = 0.0

    def close(self) -> None:
        if self.episode is not None:
            self.episode.close()

    def __enter__(self) -> PlayedPlan:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def play_plan(
    scenario: Scenario,
    inst: Instance,
    method: str,
    plan: Plan,
    *,
    backend: str = "analytic",
    seed: int = 0,
    time_limit: float | None = None,
    safety_mask: bool = True,
    frames: list | None = None,
) -> PlayedPlan:
    """Play ``plan`` (made by ``method``) on ``backend``: see the module docstring.

    PyBullet: ``method``'s controller (:func:`~marl_harvest.backends.control.controller_for`,
    given ``plan`` for the methods that follow routes); ``frames``: a list gets one
    ``rgb_array`` image per decision.
    """
    check_backend(backend)
    t0 = time.perf_counter()
    if backend == "analytic":
        decisions = decisions_from_plan(inst, plan)
        return PlayedPlan(backend, inst, plan, decisions, wall_s=time.perf_counter() - t0)
    from marl_harvest.backends.control import play_in_physics

    ep = play_in_physics(
        scenario, inst, method, seed, time_limit, safety_mask=safety_mask, plan=plan, frames=frames
    )
    return PlayedPlan(backend, inst, plan, episode=ep, wall_s=time.perf_counter() - t0)
