"""OR-Tools baselines: executed plans are valid, relaxed plans are the no-collision schedule."""

from __future__ import annotations

import time

import numpy as np
import pytest

from marl_harvest.problem import Instance, plan_makespan, validate
from marl_harvest.scenario import Scenario
from marl_harvest.solvers import ortools_solver
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver
from marl_harvest.solvers.ortools_solver import (
    OrtoolsRelaxedSolver,
    OrtoolsSolver,
    clear_route_cache,
    ortools_routes,
)

LIMIT = 0.05


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_ortools_plans_are_valid(m: int) -> None:
    insts = Scenario(arms=m, targets=9).generate(4, 11 + m)
    solver = OrtoolsSolver(time_limit=LIMIT)
    plans = solver.solve(insts)
    assert len(plans) == len(insts)
    for inst, plan in zip(insts, plans, strict=True):
        assert validate(inst, plan) == []
        assert plan.solve_time_s > 0
    assert solver.stats["instances"] == len(insts)
    assert 0 <= solver.stats["repaired"] <= solver.stats["repairs"]
    assert OrtoolsSolver.valid_plans and not OrtoolsRelaxedSolver.valid_plans


@pytest.mark.parametrize("m", [1, 2, 3])
def test_relaxed_is_the_back_to_back_schedule(m: int) -> None:
    insts = Scenario(arms=m, targets=9).generate(3, 21 + m)
    for inst, plan in zip(insts, OrtoolsRelaxedSolver(time_limit=LIMIT).solve(insts), strict=True):
        picked = sorted(p.target for r in plan.routes for p in r)
        assert picked == list(range(inst.n_targets))
        for k, route in enumerate(plan.routes):
            pos, t = inst.homes[k], 0.0
            for pick in route:
                assert pick.start == pytest.approx(t, abs=1e-9)
                t += np.linalg.norm(inst.targets[pick.target] - pos) / inst.velocity
                t += inst.grasp_time
                pos = inst.targets[pick.target]
        assert plan.makespan == pytest.approx(plan_makespan(inst, plan), rel=1e-9)
        # Only the collision rule may be broken.
        assert {v.rule for v in validate(inst, plan)} <= {"collision"}


def test_one_arm_relaxed_equals_executed() -> None:
    insts = Scenario(arms=1, targets=8).generate(4, 31)
    relaxed = OrtoolsRelaxedSolver(time_limit=LIMIT).solve(insts)
    solver = OrtoolsSolver(time_limit=LIMIT)
    valid = solver.solve(insts)
    for r, v in zip(relaxed, valid, strict=True):
        assert v.makespan == pytest.approx(r.makespan, rel=1e-9)
    assert solver.stats["repairs"] == 0


def test_time_limit_is_respected() -> None:
    clear_route_cache()
    limit = 0.1
    insts = Scenario(arms=2, targets=12).generate(3, 41)
    t0 = time.perf_counter()
    plans = OrtoolsSolver(time_limit=limit).solve(insts)
    per_instance = (time.perf_counter() - t0) / len(insts)
    assert per_instance < limit + 0.3
    assert all(p.solve_time_s < limit + 0.3 for p in plans)


def test_solution_limit_is_deterministic() -> None:
    inst = Scenario(arms=2, targets=10).generate(1, 51)[0]
    clear_route_cache()
    a, _ = ortools_routes(inst, time_limit=None, solution_limit=50)
    clear_route_cache()
    b, _ = ortools_routes(inst, time_limit=None, solution_limit=50)
    assert a == b
    with pytest.raises(ValueError):
        OrtoolsSolver(time_limit=None, solution_limit=None)


def test_routes_are_shared_between_the_two_methods(monkeypatch: pytest.MonkeyPatch) -> None:
    clear_route_cache()
    calls = []
    real = ortools_solver._solve_routing
    monkeypatch.setattr(ortools_solver, "_solve_routing", lambda *a: calls.append(a) or real(*a))
    inst = Scenario(arms=3, targets=9).generate(1, 61)[0]
    OrtoolsRelaxedSolver(time_limit=LIMIT).solve([inst])
    OrtoolsSolver(time_limit=LIMIT).solve([inst])
    assert len(calls) == 1


@pytest.mark.slow
def test_at_least_as_good_as_nearest_neighbour_one_arm() -> None:
    insts = Scenario(arms=1, targets=10).generate(10, 71)
    ort = OrtoolsSolver(time_limit=0.1).solve(insts)
    nn = NearestNeighbourSolver().solve(insts)
    assert np.mean([p.makespan for p in ort]) <= np.mean([p.makespan for p in nn]) + 1e-9


def test_single_target_and_margin() -> None:
    inst = Instance(
        homes=[[0.5, 0.0, 0.2], [0.5, 0.0, 0.8]],
        targets=[[0.3, 0.4, 0.5]],
        margin=0.1,
    )
    for solver in (OrtoolsSolver(time_limit=LIMIT), OrtoolsRelaxedSolver(time_limit=LIMIT)):
        plan = solver.solve([inst])[0]
        assert validate(inst, plan) == []
