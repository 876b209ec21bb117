"""``policy:PATH+search``: valid plans at any budget, within its time, better than greedy,
reproducible under an evaluation budget, never below the proven optimum."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import marl_harvest.solvers.policy_search as ps
from marl_harvest.errors import HarvestError
from marl_harvest.problem import read_instances, validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver, local_search
from marl_harvest.solvers.policy_search import PolicySearchSolver
from tests.helpers import SCENARIOS_DIR, VECTORS, WorkClock

ROOT = Path(__file__).resolve().parents[1]
POLICY = str(ROOT / "policies" / "cube10_2arm_multi.pt")
METHOD = f"policy:{POLICY}+search"


@pytest.fixture(scope="module")
def cube10() -> list:
    return load_scenario(SCENARIOS_DIR / "cube10_2arm.toml").generate(4, 0)


@pytest.mark.slow
@pytest.mark.parametrize("budget", [0.05, 0.3])
def test_valid_plans(cube10: list, budget: float) -> None:
    solver = get_solver(METHOD, time_limit=budget)
    assert isinstance(solver, PolicySearchSolver)
    plans = solver.solve(cube10, seed=0)
    assert len(plans) == len(cube10)
    for inst, plan in zip(cube10, plans, strict=True):
        assert validate(inst, plan) == []


def model_machine(monkeypatch, n: int) -> WorkClock:
    """A WorkClock charged by the search's work, at about what n targets cost here (greedy
    episode, batched rollouts, replay, executed route sets: a cost per call and per row)."""
    clock = WorkClock()
    f = n / 10
    monkeypatch.setattr(ps, "greedy_episode", clock.charging(ps.greedy_episode, 0.005 * f))
    rows = lambda a: a[1].B  # noqa: E731  (the simulator argument's batch size)
    monkeypatch.setattr(ps, "rollout", clock.charging(ps.rollout, 0.004 * f, 2e-4 * f, rows))
    monkeypatch.setattr(ps, "_decide_logits", clock.charging(ps._decide_logits, 5e-4 * f))
    replay = clock.charging(ps._replay, 0.004 * f, 2e-4 * f, rows=lambda a: len(a[1]))
    monkeypatch.setattr(ps, "_replay", replay)
    routes = lambda a: len(a[1])  # noqa: E731
    execute = clock.charging(local_search.execute_routes, 0.004 * f, 5e-4 * f, routes)
    monkeypatch.setattr(local_search, "execute_routes", execute)
    monkeypatch.setattr(ps, "execute_routes", execute)
    return clock


@pytest.mark.slow
@pytest.mark.parametrize("budget", [0.01, 0.1, 0.3, 1.0])
def test_stays_within_the_time_limit_on_a_model_machine(cube10, monkeypatch, budget) -> None:
    """Every batch is sized to the time left and the deadline is looked at inside the loops:
    on a machine whose costs are known (WorkClock), each plan's time is within 10 % + 50 ms
    of the budget, and a budget with room is used. No wall time: the outcome is the same on
    a loaded machine."""
    clock = model_machine(monkeypatch, 10)
    solver = PolicySearchSolver(POLICY, time_limit=budget, clock=clock)
    plans = solver.solve(cube10, seed=0)
    for inst, plan in zip(cube10, plans, strict=True):
        assert validate(inst, plan) == []
        assert plan.solve_time_s <= 1.1 * budget + 0.05, plan.solve_time_s
        if budget >= 0.1:
            assert plan.solve_time_s >= 0.6 * budget, plan.solve_time_s


def test_a_budget_the_greedy_plan_uses_up_returns_that_plan(cube10, monkeypatch) -> None:
    """A deadline already past once the greedy plan is made: that plan, as it is (no batched
    rollout, no replay, no local search)."""
    clock = model_machine(monkeypatch, 10)
    calls = []

    def counted(f):
        def g(*a, **k):
            calls.append(f.__name__)
            return f(*a, **k)

        return g

    for name in ("rollout", "_replay"):
        monkeypatch.setattr(ps, name, counted(getattr(ps, name)))
    greedy = get_solver(f"policy:{POLICY}").solve(cube10, seed=0)
    solver = PolicySearchSolver(POLICY, time_limit=0.001, clock=clock)
    calls.clear()  # the warm-up's
    plans = solver.solve(cube10, seed=0)
    assert calls == []
    assert [p.routes for p in plans] == [p.routes for p in greedy]


def test_warm_up_is_paid_before_the_clock_starts(monkeypatch) -> None:
    """The constructor runs every phase once on a tiny instance (first torch calls, the
    first garbage collection after the imports) without reading the budget's clock; the
    first instance's clock starts after it."""
    import marl_harvest.solvers.base as base

    clock = WorkClock()
    calls = {"rollout": 0, "execute": 0}

    def count(name, f):
        def g(*a, **k):
            calls[name] += 1
            return f(*a, **k)

        return g

    monkeypatch.setattr(ps, "rollout", count("rollout", ps.rollout))
    monkeypatch.setattr(ps, "execute_routes", count("execute", ps.execute_routes))
    PolicySearchSolver(POLICY, time_limit=0.3, clock=clock)
    assert calls["rollout"] >= 2 and calls["execute"] >= 1 and base._SETTLED
    assert clock.reads == 0  # the warm-up runs on an evaluation budget, not on the clock


@pytest.mark.slow
def test_improves_on_greedy(cube10: list) -> None:
    greedy = get_solver(f"policy:{POLICY}").solve(cube10, seed=0)
    searched = get_solver(METHOD, time_limit=0.3).solve(cube10, seed=0)
    g = np.array([p.makespan for p in greedy])
    s = np.array([p.makespan for p in searched])
    assert s.mean() <= g.mean()
    assert (s <= g + 1e-9).all()  # greedy is its first plan
    assert (s < g - 1e-9).any()


@pytest.mark.slow
def test_budget_evals_is_deterministic(cube10: list) -> None:
    a = get_solver(METHOD, budget_evals=800)
    b = get_solver(METHOD, budget_evals=800)
    pa, pb = a.solve(cube10, seed=3), b.solve(cube10, seed=3)
    assert [p.routes for p in pa] == [p.routes for p in pb]
    assert [p.makespan for p in pa] == [p.makespan for p in pb]
    assert 0 < a.stats["evals"] <= len(cube10) * (800 + 1)  # the greedy row is always run
    for inst, plan in zip(cube10, pa, strict=True):
        assert validate(inst, plan) == []


@pytest.mark.slow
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


@pytest.mark.slow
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
