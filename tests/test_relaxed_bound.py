"""The collision-free relaxation: exact against the vectors and brute force, and a true bound."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from helpers import VECTOR_SETS, VECTORS, instances
from hypothesis import given, settings

from marl_harvest.problem import Instance, default_homes, plan_makespan, read_instances
from marl_harvest.solvers.relaxed_bound import (
    MAX_TARGETS_FEW_ARMS,
    MAX_TARGETS_MANY_ARMS,
    RelaxedBoundSolver,
    relaxed_bound,
)


def route_time(inst: Instance, arm: int, route: list[int]) -> float:
    """An arm's time with no collision rule: its actions back to back from its home."""
    p, t = inst.homes[arm], 0.0
    for j in route:
        t += inst.duration(p, inst.targets[j])
        p = inst.targets[j]
    return t


def routes_makespan(inst: Instance, routes: list[list[int]]) -> float:
    return max(route_time(inst, k, r) for k, r in enumerate(routes))


def brute_force(inst: Instance) -> float:
    """Every assignment of targets to arms, every order per arm: the definition, spelled out."""
    m, n = inst.n_arms, inst.n_targets
    cache: dict[tuple[int, tuple[int, ...]], float] = {}

    def arm_best(k: int, items: tuple[int, ...]) -> float:
        if (k, items) not in cache:
            cache[(k, items)] = min(
                route_time(inst, k, list(p)) for p in itertools.permutations(items)
            )
        return cache[(k, items)]

    best = np.inf
    for assign in itertools.product(range(m), repeat=n):
        parts = [tuple(j for j in range(n) if assign[j] == k) for k in range(m)]
        best = min(best, max(arm_best(k, parts[k]) for k in range(m)))
    return float(best)


def check_routes(inst: Instance, value: float, routes: list[list[int]]) -> None:
    assert len(routes) == inst.n_arms
    assert sorted(j for r in routes for j in r) == list(range(inst.n_targets))
    assert routes_makespan(inst, routes) == pytest.approx(value, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("name", VECTOR_SETS)
def test_reproduces_vectors(name: str) -> None:
    insts = read_instances(VECTORS / f"{name}_instances.json")
    ref = json.loads((VECTORS / f"{name}_optimum.json").read_text())
    assert len(ref["relaxed_bound"]) == len(insts)
    for inst, bound, opt in zip(insts, ref["relaxed_bound"], ref["optimum"], strict=True):
        value, routes = relaxed_bound(inst)
        assert abs(value - bound) <= 1e-9
        assert value <= opt + 1e-9  # fewer rules: never above the optimum
        check_routes(inst, value, routes)


@settings(max_examples=40, deadline=None)
@given(instances(max_n=6, max_m=3, allow_margin=False))
def test_equals_brute_force(inst: Instance) -> None:
    value, routes = relaxed_bound(inst)
    assert value == pytest.approx(brute_force(inst), rel=1e-12, abs=1e-12)
    check_routes(inst, value, routes)


def test_solver_plans() -> None:
    insts = read_instances(VECTORS / "n6_m3_instances.json")[:3]
    solver = RelaxedBoundSolver()
    assert solver.name == "relaxed_bound" and solver.valid_plans is False
    plans = solver.solve(insts)
    assert len(plans) == len(insts)
    for inst, plan in zip(insts, plans, strict=True):
        value, _ = relaxed_bound(inst)
        assert plan.makespan == value and plan.solve_time_s >= 0
        assert plan_makespan(inst, plan) == pytest.approx(value, rel=1e-12)
        for k, route in enumerate(plan.routes):  # back to back from t = 0
            assert not route or route[0].start == 0.0
            ends = [p.start for p in route[1:]]
            times = [
                route_time(inst, k, [p.target for p in route[: i + 1]]) for i in range(len(ends))
            ]
            assert ends == pytest.approx(times, rel=1e-12)


def test_more_arms_than_targets() -> None:
    inst = Instance(homes=default_homes(4), targets=[[0.5, 0.0, 0.125], [0.5, 0.0, 0.875]])
    value, routes = relaxed_bound(inst)
    assert value == pytest.approx(1.0)  # each target sits at a home: just the grasp
    assert routes == [[0], [], [], [1]]


@pytest.mark.parametrize(
    ("n", "m"), [(MAX_TARGETS_FEW_ARMS + 1, 2), (MAX_TARGETS_MANY_ARMS + 1, 3)]
)
def test_too_large(n: int, m: int) -> None:
    inst = Instance(homes=default_homes(m), targets=np.random.default_rng(0).random((n, 3)))
    with pytest.raises(ValueError, match=rf"n={n} targets and m={m} arms is too large"):
        relaxed_bound(inst)
