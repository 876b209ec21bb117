"""The pareto experiment's goals are data (``pareto.GOALS``): each row is checked on a run's
figures, here made up so that each threshold is met on one side and missed on the other."""

from __future__ import annotations

import numpy as np
import pytest

from marl_harvest.experiments import pareto
from marl_harvest.experiments.pareto import (
    BeatsGoal,
    Case,
    GapGoal,
    Pareto,
    Point,
    ProofGoal,
    goals,
)


def point(method: str, budget: str, gap: float, makespan: float = 10.0, **kw) -> Point:
    return Point(method, budget, np.full(2, makespan), np.full(2, 0.5), gaps=np.full(2, gap), **kw)


def run(name: str, *points: Point, proven: int = 2) -> Pareto:
    case = Case(name, "file", 2, 10, None, list(points), np.full(2, 10.0), proven, 0)
    return Pareto(2, ["greedy", "0.1", "1"], 10.0, [case], [])


@pytest.fixture
def rows(monkeypatch):
    """The goals of a run whose table holds ``goal`` alone."""

    def check(goal, data: Pareto) -> list[dict]:
        monkeypatch.setattr(pareto, "GOALS", (goal,))
        return goals(data)

    return check


@pytest.fixture
def met(rows):
    return lambda goal, data: {g["goal"]: g["met"] for g in rows(goal, data)}


@pytest.mark.parametrize("gap,ok", [(0.003, True), (0.0031, False)])
def test_a_gap_goal_is_its_limit(gap, ok, met):
    goal = GapGoal("policy+search", "1", 0.003, ("cube10_2arm",), reference="the optimum")
    data = run("cube10_2arm", point("policy+search", "1", gap))
    title = "policy+search at 1 s within 0.3 % of the optimum on cube10_2arm"
    assert met(goal, data) == {title: ok}


def test_a_goal_naming_a_scenario_the_run_lacks_says_so(rows):
    goal = GapGoal("policy+search", "1", 0.005, ("cube20_2arm",), reference="the optimum")
    (row,) = rows(goal, run("cube10_2arm", point("policy+search", "1", 0.0)))
    assert row["met"] is None and row["detail"] == "not in this run"
    (row,) = rows(ProofGoal("cube20_2arm", 10.0), run("cube10_2arm"))
    assert row == {
        "goal": "exact proves n = 20, m = 2 in at most 10 s per instance on average",
        "met": None,
        "detail": "not in this run",
    }


def test_a_goal_for_every_scenario_skips_the_ones_without_figures(met):
    goal = GapGoal("policy greedy", "greedy", 0.03)
    assert met(goal, run("tree_2arm")) == {}
    data = run("tree_2arm", point("policy greedy", "greedy", 0.031))
    assert met(goal, data) == {"policy greedy within 3 % of the best known on tree_2arm": False}


@pytest.mark.parametrize("other,ok", [(10.1, True), (10.09, False)])
def test_a_beats_goal_takes_the_margin_of_its_scenario(other, ok, met):
    goal = BeatsGoal(
        "policy+search", ("ortools",), min_budget=0.1, margins=(("cube50_2arm", 0.01),)
    )
    points = [point("policy+search", "0.1", 0.0), point("ortools", "0.1", 0.01, makespan=other)]
    assert met(goal, run("cube50_2arm", *points)) == {
        "policy+search at least 1 % better than ortools at 100 ms on cube50_2arm": ok
    }
    tie = [point("policy+search", "1", 0.0), point("ortools", "1", 0.0)]  # margin 0 elsewhere
    assert met(goal, run("cube10_2arm", *tie)) == {
        "policy+search at least as good as ortools at 1 s on cube10_2arm": True
    }


def test_the_shipped_table_is_checked_in_its_order():
    """Every row of GOALS gives its rows in turn: the 1 s gap goals first (listed even when
    missing), the exact goal last."""
    data = run("cube10_2arm", point("policy greedy", "greedy", 0.02),
               point("exact", "exact", 0.0, proven=np.array([True, True])))  # fmt: skip
    out = goals(data)
    assert [g["goal"].split(" on ")[-1] for g in out[:4]] == [
        "cube10_2arm", "cube10_3arm", "cube10_4arm", "cube20_2arm"
    ]  # fmt: skip
    assert all(g["met"] is None for g in out[:4])
    assert out[4] == {
        "goal": "policy greedy within 3 % of the best known on cube10_2arm",
        "met": True,
        "detail": "+2.00 % in 500 ms (against the proven optimum)",
    }
    assert out[5]["goal"].startswith("exact proves n = 20") and out[5]["met"] is None
    assert len(out) == 6
