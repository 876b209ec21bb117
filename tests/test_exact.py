"""The exact solver: vector optima, brute force, admissible bounds, limits; nothing beats it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import VECTOR_SETS, VECTORS, instances, random_legal
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_harvest.problem import HarvestError, Instance, default_homes, read_instances, validate
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.divide import DivideSolver
from marl_harvest.solvers.exact import (
    ExactSolver,
    SearchLimitExceeded,
    StateBound,
    brute_force,
)
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver
from marl_harvest.solvers.random_choice import RandomSolver

TOL = 1e-9


def load(name: str) -> tuple[list[Instance], dict]:
    insts = read_instances(VECTORS / f"{name}_instances.json")
    with open(VECTORS / f"{name}_optimum.json", encoding="utf-8") as f:
        return insts, json.load(f)


@pytest.fixture(scope="module")
def solved() -> dict[str, tuple[list[Instance], dict, ExactSolver, list]]:
    """Every vector set solved once (about 2 s in all), shared by the tests below."""
    out = {}
    for name in VECTOR_SETS:
        insts, ref = load(name)
        solver = ExactSolver(time_limit=60)
        out[name] = (insts, ref, solver, solver.solve(insts))
    return out


@pytest.mark.parametrize("name", VECTOR_SETS)
def test_reproduces_every_vector_optimum(solved, name):
    insts, ref, solver, plans = solved[name]
    assert len(plans) == len(insts) == len(ref["optimum"])
    for i, (inst, plan, opt) in enumerate(zip(insts, plans, ref["optimum"], strict=True)):
        assert abs(plan.makespan - opt) <= TOL, f"instance {i}: {plan.makespan} vs {opt}"
        assert validate(inst, plan) == [], f"instance {i}"
        assert solver.results[i].optimal
        assert solver.results[i].makespan == plan.makespan
        assert plan.solve_time_s > 0


@pytest.mark.parametrize("name", VECTOR_SETS)
def test_relaxed_bound_never_above_exact(solved, name):
    insts, ref, solver, plans = solved[name]
    for i, (plan, rb) in enumerate(zip(plans, ref["relaxed_bound"], strict=True)):
        assert rb <= plan.makespan + TOL, f"instance {i}"
        # The search's root bound is the same relaxation.
        assert abs(solver.results[i].root_bound - rb) <= TOL, f"instance {i}"


@pytest.mark.parametrize("name", ["n6_m2", "n6_m3"])
def test_no_method_beats_exact(solved, name):
    insts, _, _, plans = solved[name]
    others = [NearestNeighbourSolver().solve(insts), DivideSolver().solve(insts)]
    others += [RandomSolver().solve(insts, seed=s) for s in range(5)]
    for other in others:
        for i, (inst, o, e) in enumerate(zip(insts, other, plans, strict=True)):
            assert validate(inst, o) == []
            assert o.makespan >= e.makespan - TOL, f"instance {i}: {o.makespan} < {e.makespan}"


def test_brute_force_reproduces_vectors():
    for name, count in (("n6_m2", 4), ("n6_m3", 1)):
        insts, ref = load(name)
        for i in range(count):
            best, plan = brute_force(insts[i])
            assert abs(best - ref["optimum"][i]) <= TOL
            assert validate(insts[i], plan) == []


def tied_instance(rng: np.random.Generator, n: int, m: int) -> Instance:
    """Heights on a coarse grid: ties between targets and with the homes happen often."""
    targets = rng.random((n, 3))
    targets[:, 2] = rng.integers(0, 2 * m + 1, size=n) / (2 * m)
    return Instance(
        default_homes(m),
        targets,
        velocity=float(rng.choice([0.5, 1.0, 2.0])),
        grasp_time=float(rng.choice([0.0, 0.5, 1.0])),
    )


def check_against_brute_force(inst: Instance) -> None:
    best, _ = brute_force(inst)
    solver = ExactSolver(time_limit=30)
    if math.isinf(best):  # margin > 0: every sequence deadlocks
        with pytest.raises(HarvestError, match="no complete plan"):
            solver.solve([inst])
        return
    plan = solver.solve([inst])[0]
    assert abs(plan.makespan - best) <= TOL * max(1.0, best)
    assert validate(inst, plan) == []


@settings(max_examples=100, deadline=None)
@given(instances(max_n=5, max_m=3))
def test_exact_equals_brute_force(inst):
    check_against_brute_force(inst)


@settings(max_examples=10, deadline=None)
@given(st.integers(1, 2), st.integers(0, 2**32 - 1))
def test_exact_equals_brute_force_n6_tied_heights(m, seed):
    check_against_brute_force(tied_instance(np.random.default_rng(seed), 6, m))


def test_exact_equals_brute_force_n6_m3():
    check_against_brute_force(tied_instance(np.random.default_rng(3), 6, 3))


@settings(max_examples=60, deadline=None)
@given(instances(max_n=5, max_m=3), st.integers(0, 2**32 - 1), st.booleans())
def test_bound_is_admissible_midway(inst, seed, cheap):
    """At a state reached by random legal decisions, the bound <= the best completion."""
    rng = np.random.default_rng(seed)
    sim = HarvestSim.from_instances([inst], backend="numpy")
    for _ in range(int(rng.integers(0, 2 * inst.n_targets + 1))):
        if sim.done[0]:
            break
        sim.step(np.array([random_legal(sim.action_mask()[0], rng)]))
    best, _ = brute_force(inst, start=sim)
    bound = StateBound(inst, max_dp_n=-1 if cheap else 16)
    assert bound.exact_relaxation is not cheap
    assert float(bound(sim)[0]) <= best + TOL * max(1.0, best)


def test_cheap_bound_and_no_dedup_give_the_same_optimum():
    insts, ref = load("n6_m2")
    for options in ({"bound_max_n": -1}, {"dedup": False}):
        plans = ExactSolver(**options).solve(insts[:5])
        for p, opt in zip(plans, ref["optimum"][:5], strict=False):
            assert abs(p.makespan - opt) <= TOL


def test_limits_raise_or_flag(solved):
    insts, _, solver, _ = solved["n8_m2"]
    hard = int(np.argmax([r.nodes for r in solver.results]))
    assert solver.results[hard].nodes > 1
    inst = insts[hard]
    with pytest.raises(SearchLimitExceeded, match="node_limit") as err:
        ExactSolver(node_limit=1).solve([inst])
    assert err.value.result.optimal is False
    with pytest.raises(SearchLimitExceeded, match="time_limit"):
        ExactSolver(time_limit=0.0).solve([inst])
    solver = ExactSolver(node_limit=1, on_limit="return")
    plan = solver.solve([inst])[0]
    res = solver.results[0]
    assert not res.optimal and res.limit_hit == "node_limit"
    assert validate(inst, plan) == []  # the incumbent is still a valid plan
    with pytest.raises(ValueError, match="on_limit"):
        ExactSolver(on_limit="ignore")


def test_interface():
    solver = ExactSolver()
    assert solver.name == "exact"
    insts, ref = load("n7_m1")
    plans = solver.solve(insts[:2], seed=123)
    assert all(abs(p.makespan - o) <= TOL for p, o in zip(plans, ref["optimum"], strict=False))
    assert all(len(p.routes) == 1 for p in plans)
