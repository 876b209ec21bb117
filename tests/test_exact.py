"""The exact solver: vector optima, brute force, admissible bounds, limits; nothing beats it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import SCENARIOS_DIR, VECTOR_SETS, VECTORS, WorkClock, instances, random_legal
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_harvest.cli import main
from marl_harvest.problem import (
    HarvestError,
    Instance,
    Plan,
    default_homes,
    read_instances,
    read_plans,
    validate,
    write_instances,
    write_plans,
)
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers import get_solver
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


@pytest.mark.slow
@pytest.mark.parametrize("name", VECTOR_SETS)
def test_reproduces_every_vector_optimum(solved, name):
    insts, ref, solver, plans = solved[name]
    assert len(plans) == len(insts) == len(ref["optimum"])
    for i, (inst, plan, opt) in enumerate(zip(insts, plans, ref["optimum"], strict=True)):
        assert abs(plan.makespan - opt) <= TOL, f"instance {i}: {plan.makespan} vs {opt}"
        assert validate(inst, plan) == [], f"instance {i}"
        assert solver.results[i].optimal
        assert solver.results[i].makespan == plan.makespan == solver.results[i].lower_bound
        assert plan.solve_time_s > 0


@pytest.mark.parametrize("name", VECTOR_SETS)
def test_root_bound_between_relaxation_and_optimum(solved, name):
    insts, ref, solver, plans = solved[name]
    for i, (inst, plan, rb) in enumerate(zip(insts, plans, ref["relaxed_bound"], strict=True)):
        assert rb <= plan.makespan + TOL, f"instance {i}"
        # The rail's partition test only raises the collision-free relaxation, never past
        # the optimum; without it the root bound is that relaxation.
        root = solver.results[i].root_bound
        assert rb - TOL <= root <= plan.makespan + TOL, f"instance {i}"
        sim = HarvestSim.from_instances([inst], backend="numpy")
        plain = float(StateBound(inst, geometric=False)(sim)[0])
        assert abs(plain - rb) <= TOL, f"instance {i}"


def test_rail_test_raises_the_bound_somewhere(solved):
    """The partition test is not idle: it lifts the root bound of some n8_m2 instances."""
    insts, ref, solver, _ = solved["n8_m2"]
    lifted = [r.root_bound - rb for r, rb in zip(solver.results, ref["relaxed_bound"], strict=True)]
    assert max(lifted) > 1e-3


@pytest.mark.parametrize("name", ["n6_m2", "n6_m3"])
def test_no_method_beats_exact(solved, name):
    insts, _, _, plans = solved[name]
    others = [NearestNeighbourSolver().solve(insts), DivideSolver().solve(insts)]
    others += [RandomSolver().solve(insts, seed=s) for s in range(5)]
    for other in others:
        for i, (inst, o, e) in enumerate(zip(insts, other, plans, strict=True)):
            assert validate(inst, o) == []
            assert o.makespan >= e.makespan - TOL, f"instance {i}: {o.makespan} < {e.makespan}"


@pytest.mark.slow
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


@pytest.mark.slow
@settings(max_examples=100, deadline=None)
@given(instances(max_n=5, max_m=3))
def test_exact_equals_brute_force(inst):
    check_against_brute_force(inst)


@pytest.mark.slow
@settings(max_examples=10, deadline=None)
@given(st.integers(1, 2), st.integers(0, 2**32 - 1))
def test_exact_equals_brute_force_n6_tied_heights(m, seed):
    check_against_brute_force(tied_instance(np.random.default_rng(seed), 6, m))


def test_exact_equals_brute_force_n6_m3():
    check_against_brute_force(tied_instance(np.random.default_rng(3), 6, 3))


@settings(max_examples=100, deadline=None)
@given(
    instances(max_n=6, max_m=3),
    st.integers(0, 2**32 - 1),
    st.sampled_from(["rail", "plain", "cheap"]),
)
@pytest.mark.slow
def test_bound_is_admissible_midway(inst, seed, kind):
    """At a state reached by random legal decisions, the bound <= the best completion (and a
    ceiling only ever lowers it)."""
    rng = np.random.default_rng(seed)
    sim = HarvestSim.from_instances([inst], backend="numpy")
    for _ in range(int(rng.integers(0, 2 * inst.n_targets + 1))):
        if sim.done[0]:
            break
        sim.step(np.array([random_legal(sim.action_mask()[0], rng)]))
    if inst.n_targets == 6 and inst.n_arms == 3 and sim.n_left[0] == 6:
        return  # brute force from the start of n6_m3 takes too long for a property test
    best, _ = brute_force(inst, start=sim)
    bound = StateBound(inst, max_dp_n=-1 if kind == "cheap" else 20, geometric=kind == "rail")
    assert bound.exact_relaxation is (kind != "cheap")
    value = float(bound(sim)[0])
    assert value <= best + TOL * max(1.0, best)
    if kind != "cheap":
        capped = float(bound(sim, ceiling=value - 0.5)[0])
        assert max(float(sim.makespan[0]), value - 0.5) - TOL <= capped <= value + TOL


@pytest.mark.slow
def test_cheap_bound_no_dedup_no_rail_test_give_the_same_optimum():
    insts, ref = load("n6_m2")
    for options in ({"bound_max_n": -1}, {"dedup": False}, {"geometric": False}):
        plans = ExactSolver(**options).solve(insts[:5])
        for p, opt in zip(plans, ref["optimum"][:5], strict=False):
            assert abs(p.makespan - opt) <= TOL


def test_limits_raise_or_flag(solved):
    insts, _, solver, _ = solved["n8_m2"]
    hard = int(np.argmax([r.nodes for r in solver.results]))
    assert solver.results[hard].nodes > 1
    inst = insts[hard]
    with pytest.raises(SearchLimitExceeded, match="node_limit") as err:
        ExactSolver(node_limit=1, on_limit="raise").solve([inst])
    assert err.value.result.optimal is False
    with pytest.raises(SearchLimitExceeded, match="time_limit"):
        ExactSolver(time_limit=0.0, on_limit="raise").solve([inst])
    solver = ExactSolver(node_limit=1)  # default: return the best plan found, flagged
    plan = solver.solve([inst])[0]
    res = solver.results[0]
    assert not res.optimal and not res.proven and res.limit_hit == "node_limit"
    assert solver.last_proven == [False] and plan.to_json()["proven_optimal"] is False
    assert validate(inst, plan) == []  # the incumbent is still a valid plan
    with pytest.raises(ValueError, match="on_limit"):
        ExactSolver(on_limit="ignore")
    with pytest.raises(HarvestError, match="time limit"):
        ExactSolver(time_limit=-1.0)


def test_progress_lines_on_stderr(solved, capsys, monkeypatch):
    import marl_harvest.solvers.exact as exact

    insts, _, solver, _ = solved["n8_m2"]
    hard = int(np.argmax([r.nodes for r in solver.results]))
    monkeypatch.setattr(exact, "PROGRESS_EVERY", 0.0)
    ExactSolver(progress=True).solve([insts[hard]])
    err = capsys.readouterr().err
    assert "nodes, proven bound" in err and "incumbent" in err


def hard_n20() -> Instance:
    """The second cube20_2arm instance of seed 0: seconds of search (thousands of nodes)."""
    return load_scenario(SCENARIOS_DIR / "cube20_2arm.toml").generate(2, seed=0)[1]


@pytest.mark.slow
def test_time_limit_on_n20_returns_a_valid_unproven_plan_in_time(tmp_path):
    """On a clock that advances a millisecond per reading (no wall time), the search stops at
    its limit with a valid plan, flagged as not proven."""
    inst = hard_n20()
    limit = 1.0
    solver = get_solver("exact", time_limit=limit)
    assert solver.time_limit == limit
    solver.clock = WorkClock(tick=1e-3)
    plan = solver.solve([inst])[0]
    res = solver.results[0]
    assert plan.solve_time_s <= limit + 0.01  # the clock's own time: every step looked at it
    assert validate(inst, plan) == [] and plan.makespan == res.makespan
    assert res.limit_hit == "time_limit" and solver.last_proven == [False]
    assert res.root_bound <= res.lower_bound <= plan.makespan <= res.incumbent
    # The flag reaches the plans file, whose readers ignore the extra key.
    write_plans(tmp_path / "p.json", "exact", [plan])
    with open(tmp_path / "p.json", encoding="utf-8") as f:
        assert json.load(f)["plans"][0]["proven_optimal"] is False
    assert read_plans(tmp_path / "p.json")[1][0].makespan == plan.makespan


@pytest.mark.slow
def test_cli_time_limit_flows_to_exact(tmp_path, monkeypatch):
    seen = []
    real = ExactSolver.__init__

    def init(self, *args, **kwargs):
        real(self, *args, **kwargs)
        seen.append(self.time_limit)
        self.clock = WorkClock(tick=1e-3)  # the outcome does not hang on the machine's load

    monkeypatch.setattr(ExactSolver, "__init__", init)
    inst = hard_n20()
    write_instances(tmp_path / "i.json", [inst])
    out = tmp_path / "p.json"
    args = ["solve", "--instances", str(tmp_path / "i.json"), "--method", "exact"]
    assert main([*args, "--time-limit", "0.5", "--out", str(out)]) == 0
    with open(out, encoding="utf-8") as f:
        entry = json.load(f)["plans"][0]
    assert seen == [0.5]
    assert entry["proven_optimal"] is False and entry["solve_time_s"] <= 0.5 + 0.01


def _record_anytime(monkeypatch) -> list[tuple[float, float]]:
    """(seconds given, makespan returned) of every run of exact's anytime planner."""
    runs = []
    real = ExactSolver._anytime

    def anytime(self, inst, start, seconds, seed):
        plan = real(self, inst, start, seconds, seed)
        runs.append((seconds, plan.makespan))
        return plan

    monkeypatch.setattr(ExactSolver, "_anytime", anytime)
    return runs


@pytest.mark.slow
@pytest.mark.parametrize("policy", [None, "cube20_2arm_multi"])
def test_exact_returns_at_least_the_anytime_planner_s_plan(monkeypatch, policy):
    """Unproven after its first share of the limit, the search hands the next share to the
    anytime planner (nearest_neighbour+ls, or policy:PATH+search) and resumes from its plan:
    the result is never worse than that plan. A WorkClock makes it deterministic."""
    from marl_harvest.solvers.exact import ANYTIME_SHARE

    runs = _record_anytime(monkeypatch)
    inst = hard_n20()
    path = None if policy is None else str(SCENARIOS_DIR.parent / "policies" / f"{policy}.pt")
    solver = ExactSolver(time_limit=2.0, policy=path, clock=WorkClock(tick=1e-3))
    plan = solver.solve([inst])[0]
    assert len(runs) == 1 and runs[0][0] == pytest.approx(ANYTIME_SHARE * 2.0, abs=1e-9)
    assert plan.makespan <= runs[0][1] + TOL and validate(inst, plan) == []
    nn = NearestNeighbourSolver().solve([inst])[0]
    assert runs[0][1] < nn.makespan  # the planner did improve on the first incumbent
    assert plan.solve_time_s <= 2.0 + 0.01


def test_an_instance_proven_early_never_runs_the_anytime_planner(monkeypatch, solved):
    runs = _record_anytime(monkeypatch)
    insts, ref = load("n6_m2")
    plans = ExactSolver(time_limit=60).solve(insts[:5])
    assert runs == []
    for p, opt in zip(plans, ref["optimum"][:5], strict=False):
        assert abs(p.makespan - opt) <= TOL


@pytest.mark.slow
def test_anytime_share_zero_turns_it_off(monkeypatch):
    runs = _record_anytime(monkeypatch)
    solver = ExactSolver(time_limit=0.5, anytime_share=0.0, clock=WorkClock(tick=1e-3))
    solver.solve([hard_n20()])
    assert runs == [] and solver.results[0].limit_hit == "time_limit"
    with pytest.raises(HarvestError, match="anytime_share"):
        ExactSolver(anytime_share=0.9)
    with pytest.raises(HarvestError, match="<= 86400"):
        ExactSolver(time_limit=1e300)


def test_initial_plan_is_an_incumbent():
    insts, ref = load("n8_m2")
    _, opt_plans = read_plans(VECTORS / "n8_m2_optimal_plans.json")
    plain, seeded = ExactSolver(), ExactSolver()
    a = plain.solve(insts[:6])
    b = seeded.solve(insts[:6], initial_plans=opt_plans[:6])
    for i in range(6):
        assert abs(a[i].makespan - b[i].makespan) <= TOL
        assert seeded.results[i].incumbent <= ref["optimum"][i] + TOL
        assert seeded.results[i].nodes <= plain.results[i].nodes
    bad = Plan(routes=opt_plans[0].routes, makespan=opt_plans[0].makespan / 2)
    with pytest.raises(HarvestError, match="initial plan is invalid"):
        ExactSolver().solve(insts[:1], initial_plans=[bad])
    with pytest.raises(HarvestError, match="initial plans"):
        ExactSolver().solve(insts[:2], initial_plans=[None])


def test_interface():
    solver = ExactSolver()
    assert solver.name == "exact"
    insts, ref = load("n7_m1")
    plans = solver.solve(insts[:2], seed=123)
    assert all(abs(p.makespan - o) <= TOL for p, o in zip(plans, ref["optimum"], strict=False))
    assert all(len(p.routes) == 1 for p in plans)
