"""``policy:PATH+search``: valid plans at any budget, within its time, better than greedy,
reproducible under an evaluation budget, never below the proven optimum."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from marl_harvest.problem import HarvestError, read_instances, validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver
from marl_harvest.solvers.policy_search import PolicySearchSolver
from tests.helpers import SCENARIOS_DIR, VECTORS

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "policies" / "cube10_2arm_multi.pt")
METHOD = f"policy:{POLICY}+search"


@pytest.fixture(scope="module")
def cube10() -> list:
    return load_scenario(SCENARIOS_DIR / "cube10_2arm.toml").generate(4, 0)


@pytest.mark.parametrize("budget", [0.05, 0.3])
def test_valid_plans(cube10: list, budget: float) -> None:
    solver = get_solver(METHOD, time_limit=budget)
    assert isinstance(solver, PolicySearchSolver)
    plans = solver.solve(cube10, seed=0)
    assert len(plans) == len(cube10)
    for inst, plan in zip(cube10, plans, strict=True):
        assert validate(inst, plan) == []


def test_stays_within_the_time_limit(cube10: list) -> None:
    # 0.3 s: the greedy rollout that always runs first is well inside it, even on a busy machine
    budget = 0.3
    t0 = time.perf_counter()
    plans = get_solver(METHOD, time_limit=budget).solve(cube10, seed=0)
    wall = time.perf_counter() - t0
    for plan in plans:
        assert plan.solve_time_s <= 1.1 * budget + 0.05
    assert wall <= len(cube10) * (1.1 * budget + 0.05)


def test_improves_on_greedy(cube10: list) -> None:
    greedy = get_solver(f"policy:{POLICY}").solve(cube10, seed=0)
    searched = get_solver(METHOD, time_limit=0.3).solve(cube10, seed=0)
    g = np.array([p.makespan for p in greedy])
    s = np.array([p.makespan for p in searched])
    assert s.mean() <= g.mean()
    assert (s <= g + 1e-9).all()  # greedy is its first plan
    assert (s < g - 1e-9).any()


def test_budget_evals_is_deterministic(cube10: list) -> None:
    a = get_solver(METHOD, budget_evals=800)
    b = get_solver(METHOD, budget_evals=800)
    pa, pb = a.solve(cube10, seed=3), b.solve(cube10, seed=3)
    assert [p.routes for p in pa] == [p.routes for p in pb]
    assert [p.makespan for p in pa] == [p.makespan for p in pb]
    assert 0 < a.stats["evals"] <= len(cube10) * (800 + 1)  # the greedy row is always run
    for inst, plan in zip(cube10, pa, strict=True):
        assert validate(inst, plan) == []


def test_reaches_proven_optima_and_never_passes_them() -> None:
    insts = read_instances(VECTORS / "n6_m2_instances.json")[:8]
    opt = json.loads((VECTORS / "n6_m2_optimum.json").read_text())["optimum"][:8]
    plans = get_solver(METHOD, budget_evals=1500).solve(insts, seed=0)
    ms = np.array([p.makespan for p in plans])
    assert (ms >= np.array(opt) * (1 - 1e-9)).all()
    assert np.isclose(ms, opt, rtol=1e-9).sum() >= 6
    assert np.mean(ms / np.array(opt) - 1) < 0.01


def test_single_formulation_policy(cube10: list) -> None:
    path = str(ROOT / "policies" / "cube10_2arm_single.pt")
    plans = get_solver(f"policy:{path}+search", budget_evals=400).solve(cube10[:2], seed=0)
    for inst, plan in zip(cube10[:2], plans, strict=True):
        assert validate(inst, plan) == []


@pytest.mark.parametrize(
    "name,kw",
    [
        (f"{METHOD}+ls", {}),
        (f"policy:{POLICY}+aug+search", {}),
        (METHOD, {"budget_evals": 0}),
        (METHOD, {"time_limit": 0.0}),
    ],
)
def test_bad_methods_and_budgets(name: str, kw: dict) -> None:
    with pytest.raises(HarvestError):
        get_solver(name, **kw)


def test_sampling_alone_keeps_the_best_rollout(cube10: list) -> None:
    """polish=0, beam=0: sampling on the images only (the pareto experiment's 'sampled')."""
    from marl_harvest.solvers.policy_search import SearchConfig

    only = SearchConfig(sample_frac=1.0, search_frac=1.0, beam=0, polish=0)
    greedy = get_solver(f"policy:{POLICY}").solve(cube10, seed=0)
    one = PolicySearchSolver(POLICY, budget_evals=1, config=only).solve(cube10, seed=0)
    assert [p.routes for p in one] == [p.routes for p in greedy]  # one evaluation: greedy
    runs = [PolicySearchSolver(POLICY, budget_evals=300, config=only) for _ in range(2)]
    a, b = (s.solve(cube10, seed=1) for s in runs)
    assert [p.routes for p in a] == [p.routes for p in b]
    assert runs[0].stats["evals"] <= len(cube10) * 300
    ga, gg = np.array([p.makespan for p in a]), np.array([p.makespan for p in greedy])
    assert (ga <= gg + 1e-9).all() and (ga < gg - 1e-9).any()
    for inst, plan in zip(cube10, a, strict=True):
        assert validate(inst, plan) == []


def test_default_schedule_follows_the_instance_size() -> None:
    """The measured schedule: local search at n <= 12, SGBS at two arms, sampling beyond."""
    from marl_harvest.solvers.policy_search import SearchConfig

    cfg = SearchConfig()
    assert cfg.fractions(10, 2) == (0.2, 0.2) and cfg.fractions(12, 4) == (0.2, 0.2)
    assert cfg.fractions(20, 2) == (0.2, 0.6) and cfg.fractions(50, 1) == (0.2, 0.6)
    assert cfg.fractions(20, 3) == (0.6, 0.7) and cfg.fractions(30, 6) == (0.6, 0.7)
    assert SearchConfig(sample_frac=0.5).fractions(10, 2) == (0.5, 0.5)  # SGBS never before
    assert SearchConfig(search_frac=0.9).fractions(20, 4) == (0.6, 0.9)


def test_first_plan_is_the_fast_greedy_plan(cube10: list) -> None:
    """Step 1 runs the batch-of-one greedy decoder: with one evaluation, the greedy plan."""
    greedy = get_solver(f"policy:{POLICY}").solve(cube10, seed=0)
    one = get_solver(METHOD, budget_evals=1).solve(cube10, seed=0)
    assert [p.routes for p in one] == [p.routes for p in greedy]
    assert [p.makespan for p in one] == pytest.approx([p.makespan for p in greedy], abs=1e-12)
