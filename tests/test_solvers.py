"""The classical methods: valid plans for any arm count, route execution, repair, local search."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import VECTORS, WorkClock, instances
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, default_homes, read_instances, validate
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers import get_solver, local_search
from marl_harvest.solvers.base import Deadline
from marl_harvest.solvers.divide import divide_routes
from marl_harvest.solvers.local_search import OutOfTime, improve, neighbours, plan_routes
from marl_harvest.solvers.routes import execute_routes

FAST = ["random", "divide", "nearest_neighbour"]


@pytest.mark.parametrize("method", FAST)
@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_every_method_gives_valid_plans_for_any_arm_count(method, m):
    insts = Scenario(arms=m, targets=12).generate(20, seed=m)
    plans = get_solver(method).solve(insts, seed=0)
    assert all(validate(i, p) == [] for i, p in zip(insts, plans, strict=True))
    assert all(p.solve_time_s > 0 for p in plans)


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(inst=instances(max_n=7, max_m=4, allow_margin=False), seed=st.integers(0, 1000))
def test_methods_on_random_instances(inst, seed):
    for method in FAST:
        (plan,) = get_solver(method).solve([inst], seed=seed)
        assert validate(inst, plan) == [], method


def test_random_is_reproducible_under_a_seed_and_differs_across_seeds():
    insts = Scenario().generate(10, seed=0)
    a, b, c = (get_solver("random").solve(insts, seed=s) for s in (1, 1, 2))
    assert [p.routes for p in a] == [p.routes for p in b] != [p.routes for p in c]


def test_divide_bands_by_height_bottom_arm_lowest():
    inst = Instance(default_homes(2), np.array([[0, 0, z] for z in (0.9, 0.1, 0.5, 0.3)]))
    assert divide_routes(inst) == [[1, 3], [2, 0]]


def test_methods_land_near_the_thesis_table():
    """Sanity only: the thesis's 100 instances (other homes) gave 8.36 / 8.10 for 10 targets."""
    insts = Scenario().generate(100, seed=0)
    nn = np.mean([p.makespan for p in get_solver("nearest_neighbour").solve(insts)])
    rnd = np.mean([p.makespan for p in get_solver("random").solve(insts)])
    assert 7.0 < nn < 9.0 and nn < rnd


def test_blocked_routes_are_repaired_into_valid_plans():
    # Arm 0 (z = 0.25) is given the apple at 0.9, beyond arm 1 resting at 0.75 or above.
    inst = Instance(default_homes(2), np.array([[0.5, 0, 0.9], [0.5, 0, 0.8], [0.5, 0, 0.1]]))
    plans, repairs, complete = execute_routes([inst], [[[0, 2], [1]]])
    assert complete[0]
    assert repairs[0] >= 1 and validate(inst, plans[0]) == []
    assert 0 in [p.target for p in plans[0].routes[1]]  # the blocked apple went to arm 1


def test_unblocked_routes_are_kept_in_order():
    inst = read_instances(VECTORS / "n6_m2_instances.json")[0]
    routes = divide_routes(inst)
    plans, repairs, _ = execute_routes([inst], [routes])
    assert repairs[0] == 0 and plan_routes(plans[0]) == routes


def test_neighbourhood():
    rs = [[0, 1, 2], [3]]
    nb = neighbours(rs)
    assert rs not in nb and len({json.dumps(x) for x in nb}) == len(nb)
    assert [[0, 2, 1], [3]] in nb  # swap / 2-opt
    assert [[0, 1], [2, 3]] in nb  # relocate to the other arm
    assert all(sorted(sum(x, [])) == [0, 1, 2, 3] for x in nb)


@pytest.mark.slow
def test_local_search_never_worsens_and_stays_valid():
    insts = Scenario(arms=2, targets=10).generate(5, seed=3)
    for inst, plan in zip(insts, get_solver("nearest_neighbour").solve(insts), strict=True):
        better = improve(inst, plan, time_limit=0.1, rng=np.random.default_rng(0))
        assert validate(inst, better) == [] and better.makespan <= plan.makespan + 1e-12


def test_improved_solver_by_name():
    insts = Scenario().generate(3, seed=0)
    solver = get_solver("divide+ls", time_limit=0.05)
    assert solver.name == "divide+ls"
    base = get_solver("divide").solve(insts)
    for inst, p, b in zip(insts, solver.solve(insts), base, strict=True):
        assert validate(inst, p) == [] and p.makespan <= b.makespan + 1e-12


def test_unknown_method():
    with pytest.raises(HarvestError, match="unknown method 'magic'"):
        get_solver("magic")


def test_evaluate_writes_table_json_and_csv(tmp_path, capsys):
    args = ["evaluate", "--count", "6", "--methods", "random,divide,nearest_neighbour"]
    assert main([*args, "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "| nearest_neighbour |" in out and "| yes |" in out
    d = tmp_path / "cube10_2arm_n6_s0"
    summary = json.loads((d / "summary.json").read_text())
    assert [r["method"] for r in summary["rows"]] == ["random", "divide", "nearest_neighbour"]
    assert (d / "summary.csv").read_text().startswith("method,mean,std")
    lines = (d / "makespans.csv").read_text().splitlines()
    assert lines[0] == "instance,random,divide,nearest_neighbour" and len(lines) == 7


def test_solve_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "p.json"
    inst = VECTORS / "n6_m2_instances.json"
    assert main(["solve", "--instances", str(inst), "--method", "magic", "--out", str(out)]) == 2
    nan = tmp_path / "nan.json"
    doc = json.loads(inst.read_text())
    doc["instances"][3]["targets"][0][1] = float("nan")
    nan.write_text(json.dumps(doc))
    assert main(["solve", "--instances", str(nan), "--method", "divide", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown method 'magic'" in err and "instance 3: key 'targets'" in err
    assert not out.exists()


def test_time_limit_reaches_the_searching_methods():
    assert get_solver("ortools", time_limit=0.05).time_limit == 0.05
    assert get_solver("nearest_neighbour+ls", time_limit=0.3).time_limit == 0.3


@pytest.mark.parametrize(
    "doc,message",
    [
        ({"format": "marl-harvest/plans@1", "instances": []}, "key 'format'"),
        ({"format": "marl-harvest/instances@1", "instances": [
            {"homes": [[0.5, 0, 0.5]], "targets": [], "velocity": 1, "grasp_time": 1}]},
         "instance 0: key 'targets'"),
    ],
    ids=["wrong format tag", "no targets"],
)  # fmt: skip
def test_solve_and_evaluate_reject_bad_files_with_exit_2(tmp_path, capsys, doc, message):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    out = tmp_path / "p.json"
    assert main(["solve", "--instances", str(bad), "--method", "exact", "--out", str(out)]) == 2
    assert main(["evaluate", "--instances", str(bad), "--out-dir", str(tmp_path / "ev")]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "ev").exists()


def test_local_search_keeps_a_valid_plan_that_waits_on_purpose():
    # Arm 0 waits twice for arm 1 before taking the far apple (6.38); executing the same
    # routes as soon as possible takes 9.18.
    inst = Instance(default_homes(2), np.array([[3.5, 0, 0.7], [0.5, 0, 0.65], [0.5, 0, 0.9]]))
    sim = HarvestSim.from_instances([inst], backend="numpy")
    for a in (3, 1, 3, 2, 0):  # WAIT, arm 1 -> 1, WAIT, arm 1 -> 2, arm 0 -> 0
        sim.check(np.array([a]))
        sim.step(np.array([a]))
    plan = sim.plans()[0]
    assert execute_routes([inst], [plan_routes(plan)])[0][0].makespan > plan.makespan + 1
    kept = improve(inst, plan, time_limit=0.0)
    assert validate(inst, kept) == [] and kept.makespan == plan.makespan


def test_local_search_never_takes_a_deadlocked_neighbour():
    homes = np.array([[0.5, 0, 0.2], [0.5, 0, 0.8]])
    inst = Instance(homes, np.random.default_rng(1).random((6, 3)), margin=0.15)
    nn = get_solver("nearest_neighbour").solve([inst])[0]
    better = improve(inst, nn, time_limit=0.3)
    assert validate(inst, better) == [] and better.makespan <= nn.makespan


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_exact_and_local_search_give_valid_plans_for_any_arm_count(m):
    insts = Scenario(arms=m, targets=5).generate(3, seed=10 + m)
    exact = get_solver("exact").solve(insts)
    ls = get_solver("nearest_neighbour+ls", time_limit=0.05).solve(insts)
    for inst, e, q in zip(insts, exact, ls, strict=True):
        assert validate(inst, e) == [] and validate(inst, q) == []
        assert e.makespan <= q.makespan + 1e-9  # nothing beats the optimum


# ----------------------------------------------------------------------------- budgets
# No wall time: a WorkClock advances with the work done (a batch of k executed route sets
# costs FIXED + PER_ROW * k, about what n = 20 costs here), so each outcome is deterministic.
FIXED, PER_ROW = 0.01, 0.001


def model_machine(monkeypatch) -> tuple[WorkClock, list[int]]:
    """A WorkClock charged by every batch the local search executes; the batch sizes."""
    clock, sizes = WorkClock(), []
    real = local_search.execute_routes

    def execute(instances, routes):
        sizes.append(len(routes))
        return real(instances, routes)

    charged = clock.charging(execute, FIXED, PER_ROW, rows=lambda a: len(a[1]))
    monkeypatch.setattr(local_search, "execute_routes", charged)
    return clock, sizes


def n20(count: int = 1) -> list[Instance]:
    return Scenario(arms=2, targets=20).generate(count, seed=0)


def test_local_search_with_no_time_left_returns_the_plan_unexecuted(monkeypatch):
    clock, sizes = model_machine(monkeypatch)
    inst = n20()[0]
    plan = get_solver("nearest_neighbour").solve([inst])[0]
    out = improve(inst, plan, deadline=Deadline(-1.0, clock))
    assert sizes == [] and out.routes == plan.routes and out.makespan == plan.makespan


@pytest.mark.parametrize("budget", [0.01, 0.1, 1.0])
def test_local_search_keeps_its_budget_on_a_model_machine(monkeypatch, budget):
    """Batches are sized from the measured costs to fit the time left; the first batch (the
    start plan, one row) always runs. A budget with room is used, not left idle."""
    clock, sizes = model_machine(monkeypatch)
    inst = n20()[0]
    plan = get_solver("nearest_neighbour").solve([inst])[0]
    out = improve(inst, plan, deadline=Deadline(budget, clock))
    spent = out.solve_time_s - plan.solve_time_s
    assert validate(inst, out) == [] and out.makespan <= plan.makespan
    assert spent <= max(budget, FIXED + PER_ROW) + 1e-3, (spent, sizes)
    assert max(sizes) <= local_search.MAX_CHUNK
    if budget >= 0.1:
        assert spent >= 0.8 * budget and len(sizes) > 3


def test_the_old_loop_would_overrun_this_budget(monkeypatch):
    """The check above has teeth: one step of 512 neighbours as a single batch costs half a
    second on the model machine, fifty times a 10 ms budget."""
    clock, _ = model_machine(monkeypatch)
    inst = n20()[0]
    routes = plan_routes(get_solver("nearest_neighbour").solve([inst])[0])
    t = clock()
    local_search.execute_routes([inst] * 512, neighbours(routes)[:512])
    assert clock() - t > 50 * 0.01


def test_neighbour_generation_looks_at_the_deadline():
    routes = plan_routes(get_solver("nearest_neighbour").solve(n20())[0])
    asked = []
    everything = neighbours(routes, lambda: asked.append(1) or False)
    assert len(asked) >= len(everything) // local_search.CHECK_EVERY >= 1
    with pytest.raises(OutOfTime):
        neighbours(routes, lambda: True)


class _SlowBase:
    """A method whose plans report ``seconds`` of solve time."""

    name = "slow"

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds

    def solve(self, instances, seed=0):
        plans = get_solver("nearest_neighbour").solve(instances)
        for p in plans:
            p.solve_time_s = self.seconds
        return plans


def test_plus_ls_counts_the_method_s_own_time(monkeypatch):
    """The budget covers the method's plan: a plan that took longer than the limit leaves the
    local search nothing to do."""
    clock, sizes = model_machine(monkeypatch)
    insts = n20(2)
    solver = local_search.ImprovedSolver(_SlowBase(0.2), time_limit=0.1, clock=clock)
    sizes.clear()  # the warm-up's
    plans = solver.solve(insts)
    assert sizes == [] and all(p.solve_time_s == pytest.approx(0.2, abs=1e-3) for p in plans)
    solver = local_search.ImprovedSolver(_SlowBase(0.05), time_limit=0.1, clock=clock)
    plans = solver.solve(insts)
    assert sizes and all(p.solve_time_s <= 0.1 + FIXED + 1e-3 for p in plans)


@pytest.mark.parametrize("method", ["ortools", "ortools_relaxed", "exact"])
def test_plus_ls_gives_a_timed_method_its_share(method):
    from marl_harvest.solvers import BASE_SHARE

    solver = get_solver(f"{method}+ls", time_limit=0.4)
    assert solver.time_limit == 0.4 and solver.base.time_limit == pytest.approx(BASE_SHARE * 0.4)


@pytest.mark.parametrize(
    "method,limit,says",
    [
        ("nearest_neighbour+ls", 1e300, "<= 86400"),
        ("nearest_neighbour+ls", float("nan"), "not finite"),
        ("nearest_neighbour+ls", -1.0, ">= 0"),
        ("exact", 1e300, "<= 86400"),
        ("ortools", 1e300, "<= 86400"),
        ("ortools", 0.0, "> 0"),
        ("ortools", 0.001, "at least 0.01 s"),
        ("ortools_relaxed", 0.005, "at least 0.01 s"),
    ],
)
def test_time_limits_outside_the_bounds_are_refused_up_front(method, limit, says):
    with pytest.raises(HarvestError, match=says):
        get_solver(method, time_limit=limit)


def test_ortools_out_of_time_before_a_routing_makes_its_first_one():
    """A limit that runs out before GLS has any routing gives the first routing (made without
    a limit) instead of an error; the minimum limit of the method is what is refused."""
    from marl_harvest.solvers.ortools_solver import _solve_routing

    inst = n20()[0]
    routes = _solve_routing(inst, 1e-9, None, 0)
    assert sorted(sum(routes, [])) == list(range(inst.n_targets))
    assert routes == _solve_routing(inst, None, 1, 0)
