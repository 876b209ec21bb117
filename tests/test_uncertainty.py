"""The outcome model (docs/rules.md §8): failed grasps and noisy durations in the one kernel,
traces and their checker, open-loop execution, the hindsight optimum, and the commands."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from helpers import SCENARIOS_DIR, instances
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.problem import (
    FormatError,
    Instance,
    Outcomes,
    Uncertainty,
    default_homes,
    draw_outcomes,
    instance_from_json,
    noise_factor,
    outcome_rng,
    validate,
)
from marl_harvest.scenario import Scenario, ScenarioError, scenario_from_dict
from marl_harvest.sim import HarvestSim, execute_open_loop
from marl_harvest.solvers import get_solver
from marl_harvest.solvers.exact import ExactSolver, brute_force
from marl_harvest.traces import (
    Trace,
    check_trace_instance,
    read_trace,
    trace_from_json,
    validate_trace,
    write_trace,
)

NOISY = SCENARIOS_DIR / "cube10_2arm_noisy.toml"


def _play_random(sim: HarvestSim, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(10_000):
        if bool(np.asarray(sim.done).all()):
            return
        mask = np.asarray(sim.action_mask())
        acts = [int(rng.choice(np.flatnonzero(row))) if row.any() else 0 for row in mask]
        sim.step(sim.ops.asarray(acts, sim.ops.long))
    raise AssertionError("the episode did not end")


def _table(n: int, fail: list[list[bool]], factor: list[list[float]]) -> Outcomes:
    return Outcomes(np.array(fail, bool).reshape(n, -1), np.array(factor, float).reshape(n, -1))


# ----------------------------------------------------------------------------- the model


def test_noise_factor_is_lognormal_with_mean_one_and_the_asked_spread():
    z = np.random.default_rng(0).standard_normal(400_000)
    for cv in (0.1, 0.3, 1.0):
        f = noise_factor(z, cv)
        assert f.min() > 0
        assert abs(f.mean() - 1) < 0.01
        assert abs(f.std() / f.mean() - cv) < 0.02 * max(cv, 0.3)
    assert np.all(noise_factor(z[:10], 0.0) == 1.0)


def test_common_random_numbers_same_seed_same_luck():
    u = Uncertainty(0.3, 0.3)
    a = draw_outcomes(u, 10, outcome_rng(7, 3))
    b = draw_outcomes(u, 10, outcome_rng(7, 3))
    c = draw_outcomes(u, 10, outcome_rng(7, 4))
    assert np.array_equal(a.failed, b.failed) and np.array_equal(a.factor, b.factor)
    assert not np.array_equal(a.factor, c.factor)
    assert a.failed.mean() == pytest.approx(0.3, abs=0.05)


def test_without_luck_the_rules_are_unchanged_to_the_bit():
    """All-success tables of factor 1 give exactly the deterministic episode."""
    sc = Scenario().sized(3, 12)
    insts = sc.generate(8, 5)
    n = sc.targets
    plain = HarvestSim.from_instances(insts, backend="numpy")
    lucky = HarvestSim.from_instances(
        insts, backend="numpy", outcomes=[_table(n, [[False]] * n, [[1.0]] * n)] * len(insts)
    )
    for sim in (plain, lucky):
        _play_random(sim, 11)
    assert np.array_equal(plain.makespan, lucky.makespan)
    assert np.array_equal(plain.log_time, lucky.log_time[:, : plain.log_time.shape[1]])
    assert [p.routes for p in plain.plans()] == [p.routes for p in lucky.plans()]
    assert np.array_equal(plain.observations(), lucky.observations())


def test_a_failed_grasp_costs_its_time_and_leaves_the_apple():
    from marl_harvest.sim.features import ARM_BUSY_UNTIL, ARM_FEATURES, observation_slices

    inst = Instance(default_homes(2), [[0.5, 0.0, 0.25], [0.5, 0.0, 0.75]], 1.0, 1.0)
    luck = _table(2, [[True, False], [False, False]], [[2.0, 0.5], [3.0, 1.0]])
    sim = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck])
    sim.step(np.array([0]), arm=np.array([0]))  # apple 0: nominal 1 s, factor 2, will fail
    assert float(sim.clock[0, 0]) == pytest.approx(2.0)
    free, picking, picked = sim.target_status()
    assert bool(picking[0, 0]) and bool(sim.claimed[0, 0])  # held; the failure is not shown
    obs = sim.observations()[0, 1]
    arm0 = obs[observation_slices(2, 2)["arms"]][:ARM_FEATURES]
    assert arm0[ARM_BUSY_UNTIL] == pytest.approx(1.0)  # the nominal end, not the realised 2
    sim.step(np.array([1]), arm=np.array([1]))  # apple 1: factor 3, succeeds at t = 3
    assert float(sim.now[0]) == pytest.approx(2.0) and int(sim.n_left[0]) == 1
    free, picking, picked = sim.target_status()
    assert bool(free[0, 0]) and not bool(picked[0, 0])  # back on the tree
    assert int(sim.actor[0]) == 0
    sim.step(np.array([0]), arm=np.array([0]))  # the retry: distance 0, g * 0.5
    assert float(sim.clock[0, 0]) == pytest.approx(2.5)
    assert bool(sim.done[0]) and float(sim.makespan[0]) == pytest.approx(3.0)
    trace = sim.trace(0)
    assert [(a.target, a.success) for a in trace.attempts] == [(0, False), (1, True), (0, True)]
    assert validate_trace(inst, trace) == []
    plan = sim.plans()[0]  # the plan keeps the successful picks only
    assert [[p.target for p in r] for r in plan.routes] == [[0], [1]]


def test_a_failed_apple_is_free_unless_retries_are_at_once():
    """By the rules the arm that failed may do anything next (and any arm may take the apple
    once it has left); with ``retry_at_once`` (open loop, hindsight) it must retry."""
    inst = Instance(default_homes(2), [[0.5, 0.0, 0.5], [0.5, 0.0, 0.9], [0.5, 0.0, 0.1]])
    luck = _table(
        3, [[True, False], [False, False], [False, False]], [[2.0, 1.0]] + [[1.0, 1.0]] * 2
    )
    for at_once in (False, True):
        sim = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck],
                                        retry_at_once=at_once)  # fmt: skip
        sim.step(np.array([0]), arm=np.array([0]))  # arm 0 fails on apple 0 (ends at 2.5)
        sim.step(np.array([1]), arm=np.array([1]))  # arm 1 picks apple 1 (ends at 1.15)
        sim.step(np.array([3]), arm=np.array([1]))  # arm 1 waits
        assert float(sim.now[0]) == pytest.approx(2.5) and not bool(sim.claimed[0, 0])
        legal, wait_ok = sim.masks()
        if at_once:
            assert legal[0, 0].tolist() == [True, False, False] and not bool(wait_ok[0, 0])
        else:
            assert legal[0, 0].tolist() == [True, False, True]  # it may leave the apple


def test_attempts_beyond_the_drawn_ones_succeed_at_nominal_time():
    inst = Instance(default_homes(1), [[0.5, 0.0, 0.5]], 1.0, 1.0)
    sim = HarvestSim.from_instances([inst], backend="numpy",
                                    outcomes=[_table(1, [[True, True]], [[1.0, 3.0]])])  # fmt: skip
    _play_random(sim, 0)
    assert [a.success for a in sim.trace(0).attempts] == [False, False, True]
    assert float(sim.makespan[0]) == pytest.approx(1.0 + 3.0 + 1.0)


@settings(max_examples=60, deadline=None)
@given(instances(max_n=7, max_m=3), st.sampled_from([0.0, 0.3, 0.7]),
       st.sampled_from([0.0, 0.3, 1.0]), st.integers(0, 2**31), st.booleans())  # fmt: skip
def test_any_outcome_sequence_keeps_the_rules(inst, p, s, seed, at_once):
    """Random luck, random legal decisions: the trace passes the independent checker (each
    apple once, arms in sequence, the collision rule on the realised motion)."""
    luck = draw_outcomes(Uncertainty(p, s), inst.n_targets, np.random.default_rng(seed))
    sim = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck],
                                    retry_at_once=at_once)  # fmt: skip
    _play_random(sim, seed)
    if bool(sim.truncated[0]):
        return  # an instance no yield completes (margin > 0 only): no plan to check
    assert validate_trace(inst, sim.trace(0)) == []


def test_torch_and_numpy_agree_under_outcomes():
    sc = Scenario().sized(2, 10)
    insts = sc.generate(6, 2)
    luck = [draw_outcomes(Uncertainty(0.3, 0.3), 10, outcome_rng(0, i)) for i in range(6)]
    a = HarvestSim.from_instances(insts, backend="numpy", outcomes=luck)
    b = HarvestSim.from_instances(insts, outcomes=luck)
    rule, gen = get_solver("nearest_neighbour"), torch.Generator()
    while not bool(b.done.all()):
        act = rule.decide(b, gen)
        a.step(act.numpy())
        b.step(act)
    assert np.allclose(a.makespan, b.makespan.numpy(), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- plans and search


def test_open_loop_reproduces_plans_without_luck_and_keeps_the_rules_with_it():
    sc = Scenario().sized(3, 10)
    insts = sc.generate(10, 4)
    for method in ("nearest_neighbour", "exact"):
        plans = get_solver(method).solve(insts)
        sim = HarvestSim.from_instances(insts, backend="numpy", retry_at_once=True)
        execute_open_loop(sim, insts, plans)
        assert np.array_equal(sim.makespan, [p.makespan for p in plans])
        luck = [draw_outcomes(Uncertainty(0.3, 0.5), 10, outcome_rng(1, i)) for i in range(10)]
        noisy = HarvestSim.from_instances(insts, backend="numpy", outcomes=luck,
                                          retry_at_once=True)  # fmt: skip
        execute_open_loop(noisy, insts, plans)
        assert all(validate_trace(insts[b], noisy.trace(b)) == [] for b in range(10))
        # Each arm kept its route (the successful picks, in the plan's order).
        for b in range(10):
            got = [[q.target for q in r] for r in noisy.plans()[b].routes]
            assert got == [[q.target for q in r] for r in plans[b].routes]


def test_open_loop_refuses_plans_with_yields():
    sc = Scenario(margin=0.3, arms=3, homes=np.array([[0.5, 0, 0.1], [0.5, 0, 0.5], [0.5, 0, 0.9]]))
    for inst in sc.generate(20, 0):
        plan = get_solver("nearest_neighbour").solve([inst])[0]
        if any(plan.yields_of(k) for k in range(3)):
            sim = HarvestSim.from_instances([inst], backend="numpy", retry_at_once=True)
            with pytest.raises(HarvestError, match="yields"):
                execute_open_loop(sim, [inst], [plan])
            return
    pytest.skip("no plan with yields drawn")


@pytest.mark.parametrize(
    "m,n,p,s,g,margin",
    [(2, 4, 0.5, 0.3, 1.0, 0.0), (2, 5, 0.3, 0.5, 1.0, 0.0), (3, 4, 0.4, 0.4, 1.0, 0.0),
     # A short grasp and a wide spread: scaled times break the triangle inequality.
     (2, 5, 0.3, 0.8, 0.1, 0.0), (3, 4, 0.3, 0.8, 0.1, 0.0), (3, 4, 0.3, 0.8, 0.1, 0.15)],
)  # fmt: skip
def test_hindsight_is_the_optimum_of_every_decision_sequence(m, n, p, s, g, margin):
    """The exact search under known outcomes equals brute force over the same tree, and its
    root bound is no more than it."""
    homes = default_homes(m) if margin == 0 else np.array([[0.5, 0, z] for z in (0.1, 0.5, 0.9)])
    sc = Scenario(arms=m, targets=n, grasp_time=g, margin=margin, homes=homes)
    for i, inst in enumerate(sc.generate(4, 9)):
        luck = draw_outcomes(Uncertainty(p, s), n, outcome_rng(3, i))
        res = ExactSolver().solve_one(inst, outcomes=luck)
        start = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck],
                                          retry_at_once=True)  # fmt: skip
        best, _ = brute_force(inst, start=start)
        assert res.optimal and res.makespan == pytest.approx(best, rel=1e-12)
        assert res.root_bound <= best + 1e-9


def test_hindsight_without_luck_is_the_nominal_optimum_and_bounds_open_loop():
    sc = Scenario().sized(2, 8)
    insts = sc.generate(4, 1)
    exact = ExactSolver().solve(insts)
    for i, inst in enumerate(insts):
        calm = ExactSolver().solve_one(inst, outcomes=draw_outcomes(Uncertainty(), 8,
                                                                    outcome_rng(0, i)))  # fmt: skip
        assert calm.makespan == pytest.approx(exact[i].makespan, rel=1e-12)
        luck = draw_outcomes(Uncertainty(0.3, 0.3), 8, outcome_rng(0, i))
        sim = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck],
                                        retry_at_once=True)  # fmt: skip
        execute_open_loop(sim, [inst], [exact[i]])
        assert ExactSolver().solve_one(inst, outcomes=luck).makespan <= sim.makespan[0] + 1e-9


def test_nominal_view_hides_the_luck():
    inst = Instance(default_homes(2), [[0.5, 0.0, 0.25], [0.5, 0.0, 0.75]], 1.0, 1.0)
    luck = _table(2, [[True, False], [False, False]], [[2.0, 1.0], [1.0, 1.0]])
    sim = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck])
    sim.step(np.array([0]), arm=np.array([0]))
    view = sim.nominal_view()
    assert not view.has_outcomes
    assert view.clock[0, 0] == pytest.approx(1.0)  # the nominal end, not the realised 2.0
    assert int(view.n_left[0]) == 1 and int(sim.n_left[0]) == 2  # the failure looks a pick
    view.step(np.array([1]), arm=np.array([1]))
    assert bool(view.done[0]) and not bool(sim.done[0])


# ----------------------------------------------------------------------------- traces


def _a_trace(tmp_path) -> tuple[Instance, Trace]:
    inst = Scenario().sized(2, 10).generate(1, 3)[0]
    luck = draw_outcomes(Uncertainty(0.3, 0.3), 10, outcome_rng(7, 3))
    sim = HarvestSim.from_instances([inst], backend="numpy", outcomes=[luck])
    _play_random(sim, 1)
    return inst, sim.trace(0)


def test_trace_round_trips_and_the_checker_catches_each_broken_rule(tmp_path):
    inst, trace = _a_trace(tmp_path)
    write_trace(tmp_path / "t.json", trace)
    back = read_trace(tmp_path / "t.json")
    assert back.attempts == trace.attempts and validate_trace(inst, back) == []
    d = json.loads((tmp_path / "t.json").read_text())
    wins = [i for i, a in enumerate(d["attempts"]) if a["success"]]
    broken = {
        "missing": lambda d: d["attempts"][wins[-1]].update(success=False),
        "duplicate": lambda d: d["attempts"].append(dict(d["attempts"][wins[0]],
                                                         start=d["makespan"] + 1,
                                                         end=d["makespan"] + 2)),
        "early_start": lambda d: d["attempts"][1].update(start=d["attempts"][1]["start"] - 5),
        "makespan": lambda d: d.update(makespan=d["makespan"] + 1),
        "teleport": lambda d: d["attempts"][-1].update(z_from=d["attempts"][-1]["z_from"] + 0.5),
    }  # fmt: skip
    for rule, breaks in broken.items():
        e = json.loads(json.dumps(d))
        breaks(e)
        rules = {v.rule for v in validate_trace(inst, trace_from_json(e))}
        assert rule in rules, (rule, rules)


def test_checker_catches_a_collision_of_realised_motion():
    inst = Instance(default_homes(2), [[0.5, 0.0, 0.4], [0.5, 0.0, 0.6]], 1.0, 1.0)
    from marl_harvest.traces import Attempt

    t = Trace(0.0, 2.0, [Attempt(0, 1, 0.0, 2.0, True, 0.25, 0.6),
                         Attempt(1, 0, 0.0, 2.0, True, 0.75, 0.4)])  # fmt: skip
    rules = [v.rule for v in validate_trace(inst, t)]
    assert "collision" in rules


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda d: d.update(format="x"), "key 'format'"),
        (lambda d: d.pop("attempts"), "missing key 'attempts'"),
        (lambda d: d["attempts"][0].update(start="0"), "'start' must be a finite number"),
        (lambda d: d["attempts"][0].update(success=1), "'success' must be true or false"),
        (lambda d: d["attempts"][0].update(arm=-1), "'arm' must be an integer >= 0"),
        (lambda d: d["attempts"][0].pop("z_to"), "missing key 'z_to'"),
        (lambda d: d.update(attempts={}), "expected a list"),
    ],
)
def test_malformed_traces_are_one_line_errors(tmp_path, edit, message):
    _, trace = _a_trace(tmp_path)
    d = trace.to_json()
    edit(d)
    with pytest.raises(FormatError, match=message):
        trace_from_json(d)


def test_a_trace_of_another_instance_is_refused(tmp_path):
    inst, trace = _a_trace(tmp_path)
    other = Scenario().sized(2, 10).generate(2, 3)[1]
    with pytest.raises(FormatError, match="not of this instance"):
        check_trace_instance(other, trace)
    with pytest.raises(FormatError, match="not of this instance"):
        validate_trace(Scenario().sized(3, 10).generate(1, 3)[0], trace)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "p,s,message",
    [
        (1.0, 0.0, "grasp_failure': must be in \\[0, 1\\)"),
        (-0.1, 0.0, "grasp_failure"),
        (math.nan, 0.0, "grasp_failure"),
        (True, 0.0, "grasp_failure"),
        (0.1, -0.5, "duration_noise': must be a finite number >= 0"),
        (0.1, math.inf, "duration_noise"),
        (0.1, 10.0, "duration_noise': at most"),
    ],
)
def test_bad_outcome_models_are_refused(p, s, message):
    with pytest.raises(HarvestError, match=message):
        Uncertainty(p, s)
    with pytest.raises(ScenarioError, match=message):
        scenario_from_dict({"uncertainty": {"grasp_failure": p, "duration_noise": s}})
    inst = Scenario().generate(1, 0)[0].to_json()
    inst["uncertainty"] = {"grasp_failure": p, "duration_noise": s}
    with pytest.raises(FormatError, match="instance 0: key 'uncertainty"):
        instance_from_json(inst, "f.json: instance 0")


def test_the_outcome_model_rides_with_scenarios_and_instances(tmp_path):
    from marl_harvest.problem import read_instances, write_instances
    from marl_harvest.scenario import load_scenario

    sc = load_scenario(NOISY)
    assert sc.uncertainty == Uncertainty(0.3, 0.3)
    insts = sc.generate(2, 0)
    write_instances(tmp_path / "i.json", insts)
    assert [i.uncertainty for i in read_instances(tmp_path / "i.json")] == [sc.uncertainty] * 2
    with pytest.raises(ScenarioError, match="uncertainty.p'"):
        scenario_from_dict({"uncertainty": {"p": 0.1}})
    with pytest.raises(ScenarioError, match="key 'uncertainty'"):
        scenario_from_dict({"uncertainty": 0.3})


@pytest.mark.parametrize(
    "argv,message",
    [
        (["simulate", "--scenario", str(NOISY), "--method", "nearest_neighbour", "--trace", "t"],
         "--trace needs --outcome-seed"),
        (["simulate", "--scenario", str(NOISY), "--method", "nearest_neighbour",
          "--outcome-seed", "1", "--backend", "pybullet"], "analytic backend"),
        (["simulate", "--scenario", str(NOISY), "--method", "nearest_neighbour",
          "--outcome-seed", "-1"], "seed"),
        (["validate", "--trace", "t.json"], "--scenario"),
        (["validate"], "give --plans"),
        (["train", "--noise", "1.5,0", "--updates", "1"], "--noise"),
        (["train", "--noise", "0.1", "--updates", "1"], "--noise"),
        (["train", "--noise", "0.1,-1", "--updates", "1"], "--noise"),
        (["train", "--noise", "0.1,0.1", "--algo", "improve", "--updates", "1"], "--noise"),
    ],
)  # fmt: skip
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) <= 2 and message in err[-1]


# ----------------------------------------------------------------------------- commands


@pytest.mark.parametrize(
    "method", ["nearest_neighbour", "exact", "policy:policies/cube10_2arm_multi.pt"]
)
def test_simulate_writes_a_trace_that_validate_accepts(method, tmp_path, capsys):
    path = tmp_path / "t.json"
    argv = ["simulate", "--scenario", str(NOISY), "--method", method, "--seed", "3",
            "--outcome-seed", "7", "--trace", str(path)]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "trace valid" in out and ("closed loop" in out) == (method != "exact")
    assert main(["validate", "--trace", str(path), "--scenario", str(NOISY), "--seed", "3"]) == 0
    assert "valid" in capsys.readouterr().out
    # The same trace is bad input for another instance: one line, exit 2.
    assert main(["validate", "--trace", str(path), "--scenario", str(NOISY), "--seed", "4"]) == 2
    assert "not of this instance" in capsys.readouterr().err
    d = json.loads(path.read_text())
    d["attempts"][0]["start"] = d["attempts"][0]["end"] + 1
    path.write_text(json.dumps(d))
    assert main(["validate", "--trace", str(path), "--scenario", str(NOISY), "--seed", "3"]) == 1


def test_same_outcome_seed_same_luck_for_every_method(tmp_path, capsys):
    fails = set()
    for method in ("nearest_neighbour", "exact"):
        path = tmp_path / f"{method}.json"
        main(["simulate", "--scenario", str(NOISY), "--method", method, "--seed", "2",
              "--outcome-seed", "5", "--trace", str(path)])  # fmt: skip
        t = read_trace(path)
        # With retries, every apple sees the same sequence of attempts, whoever makes them.
        fails.add(sum(not a.success for a in t.attempts))
    assert len(fails) == 1


def test_experiment_uncertainty_quick(tmp_path, capsys):
    argv = ["experiment", "uncertainty", "--quick", "--out-dir", str(tmp_path)]
    assert main(argv) == 0
    data = json.loads((tmp_path / "uncertainty.json").read_text())
    assert data["counts"]["trace_violations"] == 0 and data["counts"]["traces"] > 0
    table = data["summary"]
    for row in table.values():
        # Every method that retries at once is in the hindsight optimum's class.
        for m in ("nominal_plan", "expected_plan"):
            assert row[m]["ratio"] >= 1 - 1e-9
    assert table["cube10_2arm|none"]["nominal_plan"]["ratio"] == pytest.approx(1.0)
    assert (tmp_path / "uncertainty.png").stat().st_size > 1000
    if data["physics"]:
        assert all(r["collisions"] == 0 and r["failed_grasps"] > 0 for r in data["physics"])


def test_pybullet_injected_failures_leave_the_apple_on_the_tree():
    pytest.importorskip("pybullet")
    from marl_harvest.backends.control import play_in_physics
    from marl_harvest.scenario import load_scenario

    sc = load_scenario(SCENARIOS_DIR / "tree_2arm.toml")
    inst = sc.generate(1, 0)[0]
    luck = draw_outcomes(Uncertainty(0.5, 0.0), inst.n_targets, outcome_rng(0, 0))
    ep = play_in_physics(sc, inst, "nearest_neighbour", 0, outcomes=luck)
    try:
        trace = ep.sim.trace(0)
        assert sum(not a.success for a in trace.attempts) == int(
            sum(np.argmin(np.c_[luck.failed, np.zeros(inst.n_targets, bool)], 1))
        )
        assert ep.world.picked.all() and ep.record.collisions == 0
        assert sorted(a.target for a in trace.attempts if a.success) == list(range(inst.n_targets))
        assert any(mv.reason == "missed" for mv in ep.record.moves)
    finally:
        ep.close()


def test_train_under_noise_runs_and_resumes_deterministically(tmp_path):
    argv = ["train", "--noise", "0.3,0.3", "--updates", "2", "--sample-size", "8", "--pomo", "4",
            "--val-size", "4", "--val-every", "1", "--threads", "1"]  # fmt: skip
    for run in ("a", "b"):
        assert main([*argv, "--out", str(tmp_path / run)]) == 0
    a = (tmp_path / "a" / "metrics.csv").read_text().splitlines()
    b = (tmp_path / "b" / "metrics.csv").read_text().splitlines()
    col = a[0].split(",").index("train_makespan")
    assert [r.split(",")[col] for r in a[1:]] == [r.split(",")[col] for r in b[1:]]


def test_validate_of_a_plan_ignores_the_outcome_model():
    """A plan is the nominal schedule: validate() is unchanged by an uncertainty table."""
    sc = Scenario(uncertainty=Uncertainty(0.5, 0.5))
    inst = sc.generate(1, 0)[0]
    plan = get_solver("nearest_neighbour").solve([inst])[0]
    assert validate(inst, plan) == []


def test_pettingzoo_env_plays_the_outcome_model():
    """A scenario with [uncertainty]: the AEC env passes PettingZoo's API test, and the same
    seed and outcome seed replay the same episode (failed grasps included)."""
    from pettingzoo.test import api_test

    import marl_harvest.harvest_v0 as harvest

    api_test(harvest.env(scenario=NOISY), num_cycles=100)

    def play(outcome_seed: int) -> tuple[float, int]:
        env = harvest.env(scenario=NOISY)
        env.reset(seed=4, options={"outcome_seed": outcome_seed})
        steps = 0
        for _ in env.agent_iter():
            obs, _, term, trunc, info = env.last()
            if term or trunc:
                env.step(None)
                continue
            env.step(int(np.flatnonzero(obs["action_mask"])[0]))
            steps += 1
        return info["makespan"], steps

    assert play(3) == play(3)
    assert play(3) != play(4)
    assert play(3)[1] > 10  # more decisions than apples: some grasps failed


def test_hostile_finds_of_the_outcome_model(tmp_path, capsys):
    """What a hostile-input sweep found: integers beyond float range, a grasp that nearly
    always fails, empty output paths, flags that do not apply."""
    with pytest.raises(HarvestError, match="duration_noise"):
        Uncertainty(0.1, 10**400)
    inst = Scenario().generate(1, 0)[0].to_json()
    inst["uncertainty"] = {"duration_noise": 10**400}
    with pytest.raises(FormatError, match="duration_noise"):
        instance_from_json(inst)
    _, trace = _a_trace(tmp_path)
    d = trace.to_json()
    d["attempts"][0]["start"] = 10**400
    with pytest.raises(FormatError, match="'start' must be a finite number"):
        trace_from_json(d)
    scen = tmp_path / "often.toml"
    scen.write_text('name = "often"\n[uncertainty]\ngrasp_failure = 0.99\n')
    for method in ("nearest_neighbour", "exact"):  # about 100 attempts per apple: it ends
        assert main(["simulate", "--scenario", str(scen), "--method", method,
                     "--outcome-seed", "1"]) == 0  # fmt: skip
    capsys.readouterr()
    path = tmp_path / "t.json"
    main(["simulate", "--scenario", str(NOISY), "--method", "nearest_neighbour", "--outcome-seed",
          "1", "--trace", str(path)])  # fmt: skip
    for argv, message in (
        (["simulate", "--scenario", str(NOISY), "--method", "nearest_neighbour",
          "--outcome-seed", "1", "--trace", ""], "--trace: an empty path"),
        (["validate", "--trace", str(path), "--instances", str(path), "--seed", "1"],
         "--seed is for --scenario"),
        (["validate", "--trace", str(path), "--scenario", str(NOISY), "--index", "0"],
         "--index is for --instances"),
    ):  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]


def test_checker_keeps_yields_on_the_rail():
    from marl_harvest.traces import Attempt, Slide

    inst = Instance(default_homes(2), [[0.5, 0.0, 0.3], [0.5, 0.0, 0.7]], rail=(0.0, 1.0))
    picks = [Attempt(0, 0, 0.0, 1.05, True, 0.25, 0.3), Attempt(1, 1, 0.0, 1.05, True, 0.75, 0.7)]
    ok = Trace(0.0, 2.0, picks, [Slide(1, 1.05, 2.0, 0.7, 0.9)])
    assert validate_trace(inst, ok) == []
    off = Trace(0.0, 2.05, picks, [Slide(1, 1.05, 2.05, 0.7, 1.5)])
    assert [v.rule for v in validate_trace(inst, off)] == ["yield"]
