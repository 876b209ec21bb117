"""Play one planned instance on a backend and write its log: the one "play, then record" that
``marl-harvest run`` and ``marl-harvest simulate`` share."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from marl_harvest.backends import check_backend
from marl_harvest.logging.recorder import (
    decisions_from_plan,
    record_episode,
    record_physics_episode,
)
from marl_harvest.problem import Instance, Plan
from marl_harvest.scenario import Scenario


def play_and_record(
    log: str | os.PathLike | None,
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
    plan_path: str | os.PathLike | None = None,
    report: Callable[[Any, float], None] | None = None,
) -> tuple[Path | None, float]:
    """Play ``plan`` (made by ``method``) on ``backend`` and write the episode to ``log``.

    Analytic: the plan *is* the episode. PyBullet: the method's controller plays the instance
    (:func:`~marl_harvest.backends.control.play_in_physics`); ``report(episode, wall_s)`` sees
    the finished episode before its world closes. Returns the log's path (None without a
    log) and the seconds spent writing it.
    """
    check_backend(backend)
    meta = {"method": method, "seed": seed, "scenario": scenario.name, "plan_path": plan_path}
    if backend == "analytic":
        if log is None:
            return None, 0.0
        t0 = time.perf_counter()
        decisions = decisions_from_plan(inst, plan)
        out = record_episode(log, inst, decisions, plan=plan, makespan=plan.makespan, **meta)
        return out, time.perf_counter() - t0
    from marl_harvest.backends.control import play_in_physics

    t0 = time.perf_counter()
    ep = play_in_physics(
        scenario, inst, method, seed, time_limit, safety_mask=safety_mask, plan=plan, frames=frames
    )
    wall = time.perf_counter() - t0
    try:
        if report is not None:
            report(ep, wall)
        if log is None:
            return None, 0.0
        t1 = time.perf_counter()
        out = record_physics_episode(log, ep, **meta)
        return out, time.perf_counter() - t1
    finally:
        ep.close()
