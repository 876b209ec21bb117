"""Yields (docs/rules.md §5): every feasible instance completes at any margin, every solver
returns complete valid plans, plans with yields round-trip and validate, and stranded
targets are refused up front."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import instances
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_harvest.errors import HarvestError
from marl_harvest.problem import (
    Instance,
    Pick,
    Plan,
    Yield,
    default_homes,
    read_plans,
    stranded_targets,
    validate,
    write_plans,
    yield_step,
)
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim, rollout
from marl_harvest.solvers import get_solver

POLICY = "policies/general_multi.pt"


def _complete_and_valid(inst: Instance, plan: Plan) -> None:
    assert sorted(p.target for r in plan.routes for p in r) == list(range(inst.n_targets))
    assert validate(inst, plan) == []


@pytest.mark.parametrize("arms,margin,stalled", [(2, 0.15, [4, 5]), (4, 0.06, [1, 2, 18])])
def test_the_old_deadlocks_now_complete(arms, margin, stalled):
    # These instances deadlocked nearest neighbour under the old rules (checked against commit
    # e63738b: exactly these plans were invalid). A yield happens only where the old rules
    # stalled, so the same instances are those with yields now.
    insts = Scenario(name="t", arms=arms, targets=20, margin=margin).generate(20, 0)
    plans = get_solver("nearest_neighbour").solve(insts, 0)
    assert [i for i, p in enumerate(plans) if any(p.yields)] == stalled
    for inst, plan in zip(insts, plans, strict=True):
        _complete_and_valid(inst, plan)


# Heavy solvers run on few examples; the property is the same for all.
METHODS = ["random", "divide", "nearest_neighbour", "nearest_neighbour+ls", f"policy:{POLICY}"]


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(
    inst=instances(max_n=8, max_m=4),
    margin=st.floats(0.0, 0.2),
    method=st.sampled_from(METHODS + [f"policy:{POLICY}+search", "exact", "ortools"]),
)
def test_no_solver_ever_returns_an_incomplete_plan(inst, margin, method):
    """At random margins up to 0.2 (default homes: 1/m apart, so m <= 4 stays feasible)."""
    inst = Instance(inst.homes, inst.targets, inst.velocity, inst.grasp_time, margin)
    limit = 0.05 if method.endswith(("+ls", "+search")) or method == "ortools" else 2.0
    plan = get_solver(method, time_limit=limit).solve([inst], 0)[0]
    _complete_and_valid(inst, plan)


@settings(max_examples=60, deadline=None)
@given(inst=instances(max_n=8, max_m=4), margin=st.floats(0.0, 0.2), seed=st.integers(0, 99))
def test_random_legal_play_always_completes(inst, margin, seed):
    """Any policy that picks legal actions finishes a feasible instance (the rules' claim)."""
    inst = Instance(inst.homes, inst.targets, inst.velocity, inst.grasp_time, margin)
    sim = HarvestSim.from_instances([inst], backend="numpy")
    gen = np.random.default_rng(seed)

    def act(s: HarvestSim) -> np.ndarray:
        mask = np.asarray(s.action_mask()[0])
        return np.array([gen.choice(np.flatnonzero(mask))])

    rollout(sim, act)
    assert bool(sim.done[0]) and not bool(sim.truncated[0])
    _complete_and_valid(inst, sim.plans()[0])


def test_a_yield_keeps_its_neighbours_a_full_step_apart():
    inst = Instance(default_homes(2), np.array([[0.5, 0.0, 0.52]]), margin=0.3)
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    (y,) = plan.yields[0]
    assert y.z == pytest.approx(0.52 - yield_step(0.3)) and y.before == 0
    _complete_and_valid(inst, plan)


def test_plans_with_yields_round_trip_and_validate(tmp_path):
    inst = Instance(default_homes(2), np.array([[0.5, 0.0, 0.52]]), margin=0.3)
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    path = tmp_path / "p.json"
    write_plans(path, "nearest_neighbour", [plan])
    assert "yields" in json.loads(path.read_text())["plans"][0]
    _, (back,) = read_plans(path)
    assert back.yields == plan.yields and validate(inst, back) == []
    # Without its yield the same picks collide: the yield is what made room.
    bare = Plan(routes=back.routes, makespan=back.makespan)
    assert {v.rule for v in validate(inst, bare)} & {"collision", "makespan"}


@pytest.mark.parametrize(
    "change,rule",
    [
        (lambda y: Yield(5, y.start, y.z), "yield"),  # before a pick that does not exist
        (lambda y: Yield(y.before, y.start, math.inf), "yield"),
        (lambda y: Yield(y.before, -1.0, y.z), "yield"),
        (lambda y: Yield(y.before, y.start, 0.9), "collision"),  # into the other arm's band
    ],
)
def test_bad_yields_are_named(change, rule):
    inst = Instance(default_homes(2), np.array([[0.5, 0.0, 0.52]]), margin=0.3)
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    plan.yields[0] = [change(plan.yields[0][0])]
    assert rule in {v.rule for v in validate(inst, plan)}


def test_a_yield_on_a_plan_file_is_checked_key_by_key(tmp_path):
    inst = Instance(default_homes(2), np.array([[0.5, 0.0, 0.52]]), margin=0.3)
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    path = tmp_path / "p.json"
    write_plans(path, "nn", [plan])
    doc = json.loads(path.read_text())
    for bad, match in [
        ([[{"before": True, "start": 0, "z": 0.2}], []], "key 'before'"),
        ([[{"before": 0, "start": 0}], []], "keys 'before', 'start' and 'z'"),
        ([[]], "one per arm"),
        ([[{"before": 0, "start": 0, "z": "up"}], []], "key 'z'"),
    ]:
        doc["plans"][0]["yields"] = bad
        path.write_text(json.dumps(doc))
        with pytest.raises(HarvestError, match=match):
            read_plans(path)


def test_a_margin_that_strands_a_target_is_refused_naming_it():
    # Rail [0.4, 0.6], two arms: at margin 0.15 a target at 0.42 leaves room for arm 1 above
    # it (0.42 + 0.15015 <= 0.6), one at 0.5 leaves room for nobody, on either side.
    homes = np.array([[0.5, 0, 0.41], [0.5, 0, 0.59]])
    ok = Instance(homes, np.array([[0.5, 0.0, 0.5]]), margin=0.05, rail=(0.4, 0.6))
    assert stranded_targets(ok) == []
    with pytest.raises(HarvestError, match=r"margin=0.15 strands targets \[1\]"):
        Instance(homes, np.array([[0.5, 0, 0.42], [0.5, 0, 0.5]]), margin=0.15, rail=(0.4, 0.6))


def test_homes_off_the_rail_or_a_bad_rail_are_refused():
    t = np.array([[0.5, 0.0, 0.5]])
    with pytest.raises(HarvestError, match="key 'homes': items \\[1\\] lie off the rail"):
        Instance(default_homes(2), t, rail=(0.0, 0.7))
    with pytest.raises(HarvestError, match="key 'rail'"):
        Instance(default_homes(2), t, rail=(1.0, 0.0))


def test_yields_stay_on_a_bounded_rail():
    # The taker whose bounds leave the rail does not count: arm 1 cannot go above 0.8, so
    # for a target at 0.52 arm 1 takes it and arm 0 yields down.
    homes = default_homes(2)
    inst = Instance(homes, np.array([[0.5, 0.0, 0.52]]), margin=0.3, rail=(0.2, 0.8))
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    assert [len(r) for r in plan.routes] == [0, 1]
    _complete_and_valid(inst, plan)


def test_batch_rows_yield_as_they_would_alone():
    insts = Scenario(name="t", arms=4, targets=20, margin=0.06).generate(20, 0)
    together = get_solver("nearest_neighbour").solve(insts, 0)
    for inst, plan in zip(insts, together, strict=True):
        alone = get_solver("nearest_neighbour").solve([inst], 0)[0]
        assert alone.routes == plan.routes and alone.yields == plan.yields


def test_a_plan_with_a_yield_replays_in_the_log(tmp_path):
    from marl_harvest.logging import read_log, record_plan
    from marl_harvest.logging.replay import check_log, episode_of

    inst = Scenario(name="t", arms=4, targets=20, margin=0.06).generate(20, 0)[1]
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    assert any(plan.yields)
    path = record_plan(tmp_path / "y.mcap", inst, plan, method="nearest_neighbour")
    log = read_log(path)
    ep = episode_of(log)
    assert [e.kind for e in ep.events].count("yield_start") == sum(map(len, plan.yields))
    assert ep.plan().yields == plan.yields
    assert check_log(log, ep) == []


def test_exact_proves_the_optimum_with_yields_against_brute_force():
    from marl_harvest.solvers.exact import ExactSolver, brute_force

    inst = Instance(
        default_homes(2),
        np.array([[0.5, 0.0, 0.52], [0.2, 0.3, 0.5], [0.8, 0.1, 0.45], [0.4, 0.9, 0.6]]),
        margin=0.3,
    )
    best, _ = brute_force(inst)
    plan = ExactSolver(time_limit=30).solve([inst], 0)[0]
    assert plan.makespan == pytest.approx(best, rel=1e-9)
    _complete_and_valid(inst, plan)


def test_pick_entries_with_yields_before_every_pick_are_validated_in_order():
    inst = Instance(default_homes(1), np.array([[0.5, 0.0, 0.9]]))
    # A hand-made plan: slide to 0.9 first (0.4 s), then pick (0 m + 1 s).
    plan = Plan(routes=[[Pick(0, 0.4)]], makespan=1.4, yields=[[Yield(0, 0.0, 0.9)]])
    assert validate(inst, plan) == []
    early = Plan(routes=[[Pick(0, 0.3)]], makespan=1.3, yields=[[Yield(0, 0.0, 0.9)]])
    assert "early_start" in {v.rule for v in validate(inst, early)}


def _instances_file(path, **change):
    d = {
        "homes": [[0.5, 0, 0.41], [0.5, 0, 0.59]],
        "targets": [[0.5, 0, 0.42], [0.5, 0, 0.5]],
        "velocity": 1,
        "grasp_time": 1,
        "margin": 0.15,
        "rail": [0.4, 0.6],
    }
    d.update(change)
    path.write_text(json.dumps({"format": "marl-harvest/instances@1", "instances": [d]}))
    return str(path)


@pytest.mark.parametrize(
    "change,says",
    [
        ({}, "margin=0.15 strands targets [1]"),
        ({"rail": "up"}, "key 'rail': expected [low, high]"),
        ({"rail": [0.45, 0.6]}, "key 'homes': items [0] lie off the rail"),
        ({"margin": 0.2}, "neighbouring homes must be more than margin=0.2 apart"),
    ],
)
def test_an_infeasible_instance_is_one_line_exit_2_and_nothing_is_written(
    change, says, tmp_path, capsys
):
    from test_hostile import run_cli

    src = _instances_file(tmp_path / "i.json", **change)
    out = tmp_path / "o.json"
    code, err = run_cli(
        ["solve", "--instances", src, "--method", "nearest_neighbour", "--out", str(out)],
        tmp_path, capsys, False,
    )  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1 and says in err, err
    assert not out.exists()


@pytest.mark.parametrize("arms", [2, 4, 6])
def test_float32_training_batches_at_random_margins_always_finish(arms):
    """Training's float32 simulator: a yield's bound is compared as stored, so every yield
    moves and no episode loops (it once did, yielding to where it stood)."""
    import torch

    from marl_harvest.train import with_margins

    insts = Scenario(name="t", arms=arms, targets=20).generate(128, 1)
    rng = np.random.default_rng(0)
    sim = HarvestSim.from_instances(
        with_margins(insts, rng.uniform(0, 0.15, len(insts))), dtype=torch.float32
    )
    gen = torch.Generator().manual_seed(0)
    steps = 0
    while not bool(sim.done.all()):
        weights = sim.action_mask().to(torch.float32)  # uniform over the legal actions
        weights[:, -1] += sim.done.to(torch.float32)  # done rows: any action, ignored
        sim.step(torch.multinomial(weights, 1, generator=gen)[:, 0])
        steps += 1
        assert steps <= sim.max_steps
    assert not bool(sim.truncated.any())


STALLING = Scenario(name="stall4", arms=4, targets=20, margin=0.15)


def test_the_aec_and_parallel_envs_complete_every_episode_at_a_margin():
    from marl_harvest import harvest_v0

    rng = np.random.default_rng(0)
    yielded = 0
    for seed in range(6):
        env = harvest_v0.env(scenario=STALLING)
        env.reset(seed=seed)
        for _agent in env.agent_iter():
            obs, _, term, trunc, _ = env.last()
            assert not trunc
            action = None if term else int(rng.choice(np.flatnonzero(obs["action_mask"])))
            env.step(action)
        plan = env.unwrapped.plan()
        _complete_and_valid(env.unwrapped.instance, plan)
        yielded += any(plan.yields)
    assert yielded  # the margin made some episode stall, and a yield broke it
    par = harvest_v0.parallel_env(scenario=STALLING)
    obs, _ = par.reset(seed=1)
    while par.agents:
        acts = {a: int(rng.choice(np.flatnonzero(o["action_mask"]))) for a, o in obs.items()}
        obs, _, _, truncs, _ = par.step(acts)
        assert not any(truncs.values())


def test_the_single_policy_and_batched_envs_complete_at_a_margin():
    import torch

    from marl_harvest.envs.single_policy import HarvestSingleEnv
    from marl_harvest.envs.torchrl_env import GROUP, HarvestTorchRLEnv

    rng = np.random.default_rng(0)
    env = HarvestSingleEnv(STALLING)
    for seed in range(4):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(
                int(rng.choice(np.flatnonzero(obs["action_mask"])))
            )
            done, _ = term or trunc, (not trunc) or pytest.fail("truncated")
    tr = HarvestTorchRLEnv(STALLING, batch_size=8, seed=0)
    td = tr.reset()
    gen = torch.Generator().manual_seed(0)
    finished = torch.zeros(8, dtype=torch.bool)
    for _ in range(2000):
        mask = td[GROUP, "action_mask"].to(torch.float32)  # (B, m, n + 1)
        flat = mask.reshape(-1, mask.shape[-1])
        flat[:, -1] += (flat.sum(1) == 0).to(torch.float32)
        act = torch.multinomial(flat, 1, generator=gen).reshape(mask.shape[:2])
        td[GROUP, "action"] = act
        td = tr.step(td)["next"]
        finished |= td["done"].reshape(8)
        assert not td["truncated"].any()
        if bool(finished.all()):
            break
    assert bool(finished.all())
