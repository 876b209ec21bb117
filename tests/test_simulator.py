"""The batched simulator: rule tables, reference vectors, and parity with the validator."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import VECTOR_SETS, VECTORS, assert_same_plan, instances, random_legal
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from marl_harvest.problem import (
    HarvestError,
    Instance,
    Pick,
    Plan,
    Yield,
    default_homes,
    read_instances,
    read_plans,
    yield_step,
)
from marl_harvest.problem import validate as validate_plan
from marl_harvest.sim import HarvestSim, follow_plans

BACKENDS = ["torch", "numpy"]


def instance_of(targets_z, m=2, margin=0.0, g=1.0, targets=None) -> Instance:
    if targets is None:
        targets = [[0.5, 0.0, z] for z in targets_z]
    return Instance(default_homes(m), np.array(targets, float), grasp_time=g, margin=margin)


def sim_of(targets_z, m=2, margin=0.0, g=1.0, backend="numpy", targets=None) -> HarvestSim:
    inst = instance_of(targets_z, m, margin, g, targets)
    return HarvestSim.from_instances([inst], backend=backend)


def step(sim: HarvestSim, action: int, arm: int | None = None) -> float:
    a = sim.ops.asarray([action], sim.ops.long)
    k = None if arm is None else sim.ops.asarray([arm], sim.ops.long)
    sim.check(a, k)
    return float(sim.step(a, k)[0])


def mask(sim: HarvestSim) -> list[int]:
    return [int(x) for x in np.asarray(sim.action_mask()[0])]


# ---------------------------------------------------------------- rule table
# Homes at z = 0.25 (arm 0) and 0.75 (arm 1). Each row: targets' heights, the decisions made
# before (action, arm or None for the actor), who decides now, its expected mask (targets, WAIT).
W = None
RULES = [
    ("start: below, between, above", [0.1, 0.5, 0.9], [], 0, [1, 1, 0, 1]),
    ("arm 1 after arm 0 waited must move", [0.1, 0.5, 0.9], [(3, W)], 1, [0, 1, 1, 0]),
    ("arm 1 after arm 0 took the middle", [0.1, 0.5, 0.9], [(1, W)], 1, [0, 0, 1, 1]),
    ("a target at the other arm's height", [0.75, 0.25], [], 0, [0, 1, 1]),
    ("the other arm may take its own height", [0.75, 0.25], [(2, W)], 1, [1, 0, 0]),
    ("touching the other arm's zone is illegal", [0.5, 0.5], [(0, W)], 1, [0, 0, 1]),
    ("just above the other arm's zone is legal", [0.5, 0.5000001], [(0, W)], 1, [0, 1, 1]),
    ("only WAIT when nothing is reachable", [0.6, 0.55], [(0, W)], 1, [0, 0, 1]),
]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name,zs,before,actor,expected", RULES, ids=[r[0] for r in RULES])
def test_rule_table(backend, name, zs, before, actor, expected):
    sim = sim_of(zs, backend=backend)
    for a, k in before:
        step(sim, a, k)
    assert int(sim.actor[0]) == actor
    assert mask(sim) == expected


def test_wait_is_illegal_when_nobody_else_can_move():
    sim = sim_of([0.1, 0.2], m=2)  # arm 1 cannot reach anything below arm 0's zone
    assert mask(sim) == [1, 1, 0]  # arm 0 must move: arm 1 has nothing legal, nobody is busy
    with pytest.raises(ValueError, match=r"arm 0: action 2 \(WAIT\) is illegal.*\[0, 1\]"):
        step(sim, 2)


def test_single_arm_never_waits_while_targets_remain():
    sim = sim_of([0.1, 0.9, 0.5], m=1)
    for _ in range(3):
        assert mask(sim)[-1] == 0
        step(sim, mask(sim).index(1))
    assert bool(sim.done[0])


def test_a_waiting_arm_wakes_when_the_next_action_ends():
    sim = sim_of([0.1, 0.9])
    step(sim, 2)  # arm 0 waits
    step(sim, 1)  # arm 1 to 0.9: 0.15 m + 1 s
    assert float(sim.now[0]) == pytest.approx(1.15)
    # Both idle at 1.15; arm 0 decides first and must move: arm 1 cannot reach 0.1.
    assert int(sim.actor[0]) == 0 and mask(sim) == [1, 0, 0]


def test_ties_decide_in_arm_index_order_and_see_earlier_choices():
    sim = sim_of([0.5, 0.45, 0.9, 0.1])
    step(sim, 0)  # arm 0 takes 0.5: zone [0.25, 0.5]
    assert int(sim.actor[0]) == 1 and float(sim.now[0]) == 0.0
    assert mask(sim) == [0, 0, 1, 0, 1]  # 0.45 is now inside arm 0's zone


def test_a_stall_with_margin_is_broken_by_a_yield():
    # Both arms are within 0.3 of the other when at 0.52: once a deadlock, now the taker of
    # the lowest unpicked target gets room. Arm 1 needs arm 0 at most 0.52 - 0.3003 (0.0303 m
    # of travel); arm 0 would need arm 1 0.0703 m up: arm 1 takes it, and arm 0's WAIT slides
    # it down.
    sim = sim_of([0.52], margin=0.3)
    assert mask(sim) == [0, 1]
    down = 0.52 - yield_step(0.3)
    assert float(sim.yields()[0, 0]) == pytest.approx(down)
    assert np.isnan(float(sim.yields()[0, 1]))
    step(sim, 1)  # arm 0 yields: 0.0303 m at v = 1
    assert mask(sim) == [0, 1]  # arm 1 at t = 0: still blocked by arm 0's moving zone
    step(sim, 1)
    assert float(sim.now[0]) == pytest.approx(0.25 - down)
    assert int(sim.actor[0]) == 0 and mask(sim) == [0, 1]  # arm 0 waits; arm 1 can take it
    step(sim, 1)
    assert mask(sim) == [1, 0]
    step(sim, 0)
    assert bool(sim.done[0]) and not bool(sim.truncated[0])
    plan = sim.plans()[0]
    assert plan.routes[0] == [] and [p.target for p in plan.routes[1]] == [0]
    assert plan.yields[0] == [Yield(before=0, start=0.0, z=pytest.approx(down))]
    assert validate_plan(instance_of([0.52], margin=0.3), plan) == []


def test_zero_duration_action_decides_again_at_the_same_instant():
    sim = sim_of(None, g=0.0, targets=[[0.5, 0.0, 0.25], [0.5, 0.0, 0.1]])
    step(sim, 0)  # target at arm 0's home: takes no time
    assert int(sim.actor[0]) == 0 and float(sim.now[0]) == 0.0
    assert mask(sim) == [0, 1, 0]  # arm 1 cannot reach 0.1 and nobody is busy: no WAIT


@pytest.mark.parametrize(
    "before,action,arm,match",
    [
        ([], 5, None, "out of range"),
        ([(0, W)], 0, None, "already taken by arm 0"),
        ([(0, W)], 2, None, r"target 2's zone \[0.45, 0.75\] is within margin 0 of arm 0's zone"),
        ([(0, W)], 1, 0, "busy until"),
        ([(4, W)], 1, 0, "already chose WAIT"),
    ],
)
def test_illegal_actions_are_explained(before, action, arm, match):
    sim = sim_of([0.5, 0.1, 0.45, 0.9])
    for a, k in before:
        step(sim, a, k)
    with pytest.raises(ValueError, match=match):
        step(sim, action, arm)


def test_rewards_sum_to_minus_makespan_and_are_never_positive():
    sim = sim_of([0.1, 0.9, 0.5, 0.3])
    rng = np.random.default_rng(0)
    rewards = []
    while not bool(sim.done[0]):
        rewards.append(step(sim, random_legal(np.array(mask(sim)), rng)))
    assert all(r <= 0 for r in rewards)
    assert sum(rewards) == pytest.approx(-float(sim.makespan[0]), abs=1e-12)


# ---------------------------------------------------------------- reference vectors


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", VECTOR_SETS)
def test_replaying_optimal_plans_reproduces_their_start_times(backend, name):
    insts = read_instances(VECTORS / f"{name}_instances.json")
    _, plans = read_plans(VECTORS / f"{name}_optimal_plans.json")
    optimum = json.loads((VECTORS / f"{name}_optimum.json").read_text())["optimum"]
    sim = HarvestSim.from_instances(insts, backend=backend)
    ret = np.asarray(follow_plans(sim, plans))
    np.testing.assert_allclose(-ret, optimum, rtol=1e-12)
    for got, want, inst in zip(sim.plans(), plans, insts, strict=True):
        assert validate_plan(inst, got) == []
        for r_got, r_want in zip(got.routes, want.routes, strict=True):
            assert [p.target for p in r_got] == [p.target for p in r_want]
            np.testing.assert_allclose(
                [p.start for p in r_got], [p.start for p in r_want], rtol=1e-11, atol=1e-12
            )


# ---------------------------------------------------------------- properties


@st.composite
def batches(draw, size: int = 3):
    """A batch of instances of one shape (n, m), each with its own targets, timing and margin."""
    first = draw(instances())
    out = [first]
    for _ in range(size - 1):
        o = draw(instances())
        margin = o.margin if first.n_arms > 1 else 0.0
        targets = np.resize(o.targets, first.targets.shape)
        out.append(Instance(first.homes, targets, o.velocity, o.grasp_time, margin))
    return out


def drive(sim: HarvestSim, rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray]:
    """Random legal actions for every row until all are done; returns the actions and return."""
    actions, total = [], np.zeros(sim.B)
    while not bool(sim.done.all()):
        m = np.asarray(sim.action_mask())
        a = np.array([random_legal(row, rng) if row.any() else sim.n for row in m])
        actions.append(a)
        sim.check(sim.ops.asarray(a, sim.ops.long))
        total += np.asarray(sim.step(sim.ops.asarray(a, sim.ops.long)))
    return actions, total


def replay(sim: HarvestSim, actions: list[np.ndarray]) -> np.ndarray:
    total = np.zeros(sim.B)
    for a in actions:
        total += np.asarray(sim.step(sim.ops.asarray(a, sim.ops.long)))
    return total


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(batch=batches(), seed=st.integers(0, 2**32 - 1))
def test_random_legal_play_gives_valid_plans_on_both_backends_and_alone(batch, seed):
    sim = HarvestSim.from_instances(batch, backend="torch")
    actions, ret = drive(sim, np.random.default_rng(seed))
    plans = sim.plans()
    for b, (inst, plan) in enumerate(zip(batch, plans, strict=True)):
        assert not (bool(sim.truncated[b]) and inst.margin == 0)  # margin 0 never deadlocks
        if bool(sim.truncated[b]):  # margin > 0 deadlock: incomplete, but never a collision
            assert all(v.rule == "missing" for v in validate_plan(inst, plan))
            continue
        assert validate_plan(inst, plan) == []
        assert plan.makespan == pytest.approx(-ret[b], abs=1e-12)
    # The numpy backend and each instance on its own make the same decisions and plans.
    np_sim = HarvestSim.from_instances(batch, backend="numpy")
    np.testing.assert_allclose(replay(np_sim, actions), ret, atol=1e-12)
    for got, want in zip(np_sim.plans(), plans, strict=True):
        assert_same_plan(got, want)
    for b, inst in enumerate(batch):
        alone = HarvestSim.from_instances([inst])
        live = int((np.asarray(sim.log_arm[b]) >= 0).sum())  # row b's steps before it was done
        replay(alone, [a[b : b + 1] for a in actions[:live]])
        assert_same_plan(alone.plans()[0], plans[b])


@settings(max_examples=40, deadline=None)
@given(inst=instances(max_n=6), seed=st.integers(0, 2**32 - 1))
def test_mask_agrees_with_the_validator(inst, seed):
    """A target is legal now exactly when starting it now adds no collision to the plan so far."""
    sim = HarvestSim.from_instances([inst], backend="numpy")
    rng = np.random.default_rng(seed)
    while not bool(sim.done[0]):
        so_far = sim.plans()[0]
        k, now = int(sim.actor[0]), float(sim.now[0])
        mk = np.asarray(sim.action_mask()[0])
        free = ~np.asarray(sim.claimed[0])
        for j in np.flatnonzero(free):
            routes = [list(r) for r in so_far.routes]
            routes[k].append(Pick(int(j), now))
            trial = Plan(routes=routes, makespan=0.0, yields=so_far.yields)
            rules = {v.rule for v in validate_plan(inst, trial)}
            assert "early_start" not in rules
            assert bool(mk[j]) == ("collision" not in rules), (j, k, now, rules)
        a = random_legal(mk, rng)
        sim.step(np.array([a]))


def test_done_rows_ignore_actions():
    insts = read_instances(VECTORS / "n6_m2_instances.json")[:2]
    sim = HarvestSim.from_instances(insts)
    rng = np.random.default_rng(1)
    while not bool(sim.done[0]):
        m = np.asarray(sim.action_mask())
        a = [random_legal(row, rng) if row.any() else sim.n for row in m]
        sim.step(torch.tensor(a))
    frozen = sim.plans()[0].to_json()
    ms = float(sim.makespan[0])
    while not bool(sim.done.all()):
        m = np.asarray(sim.action_mask())
        assert not m[0].any()  # a done row has no legal action
        a = [0, random_legal(m[1], rng) if m[1].any() else sim.n]
        assert float(sim.step(torch.tensor(a))[0]) == 0.0
    assert sim.plans()[0].to_json() == frozen and float(sim.makespan[0]) == ms


def test_observation_and_state_layout():
    sim = sim_of([0.1, 0.9, 0.5])
    step(sim, 2)  # arm 0 to 0.5: busy until 1.25
    step(sim, 1)  # arm 1 to 0.9: idle again at 1.15, the next instant
    assert float(sim.now[0]) == pytest.approx(1.15)
    obs = np.asarray(sim.observations())[0]
    n, m = 3, 2
    assert obs.shape == (m, 6 * n + 7 * m + 2)
    t = obs[0, : 6 * n].reshape(n, 6)
    np.testing.assert_allclose(t[:, 2], [0.1, 0.9, 0.5])
    assert [t[j, 3:].tolist() for j in range(n)] == [[1, 0, 0], [0, 0, 1], [0, 1, 0]]
    arms = obs[0, 6 * n : 6 * n + 6 * m].reshape(m, 6)
    np.testing.assert_allclose(arms[0], [0.5, 0.0, 0.5, 0.25, 0.5, 1.25])  # busy, its zone
    np.testing.assert_allclose(arms[1], [0.5, 0.0, 0.9, 0.9, 0.9, 1.15])  # idle: a point
    assert obs[0, -2] == pytest.approx(1.15) and obs[0, -1] == 0.0  # the time, the margin
    assert obs[:, 6 * n + 6 * m : 6 * n + 7 * m].tolist() == [[1, 0], [0, 1]]  # who observes
    state = np.asarray(sim.state())[0]
    assert state.shape == (6 * n + 8 * m + 2,)
    np.testing.assert_array_equal(state[: 6 * n + 6 * m], obs[0, : 6 * n + 6 * m])


@pytest.mark.parametrize("backend", BACKENDS)
def test_snapshot_restore_and_take(backend):
    insts = read_instances(VECTORS / "n6_m3_instances.json")[:3]
    sim = HarvestSim.from_instances(insts, backend=backend)
    rng = np.random.default_rng(0)
    step_rand = lambda s: s.step(  # noqa: E731
        s.ops.asarray([random_legal(r, rng) for r in np.asarray(s.action_mask())], s.ops.long)
    )
    step_rand(sim)
    snap = sim.snapshot()
    before = [p.to_json() for p in sim.plans()]
    mask = np.asarray(sim.action_mask()).copy()
    step_rand(sim)
    sim.restore(snap)
    assert [p.to_json() for p in sim.plans()] == before
    np.testing.assert_array_equal(np.asarray(sim.action_mask()), mask)
    sub = sim.take(sim.ops.asarray([2, 2, 0], sim.ops.long))
    assert sub.B == 3
    np.testing.assert_array_equal(np.asarray(sub.action_mask()), mask[[2, 2, 0]])
    follow_plans(sub, [sim.plans()[2]] * 2 + [sim.plans()[0]])  # stepping the copy...
    assert [p.to_json() for p in sim.plans()] == before  # ...leaves the original untouched


# ---------------------------------------------------------------- regressions (review findings)


def test_a_zero_duration_action_wakes_the_arms_that_waited():
    inst = Instance(default_homes(2), np.array([[0.5, 0, 0.75], [0.5, 0.5, 0.1]]), grasp_time=0.0)
    sim = HarvestSim.from_instances([inst], backend="numpy")
    step(sim, 2)  # arm 0 waits (arm 1 has a target)
    step(sim, 0)  # arm 1 takes the apple at its own point: ends at once, arm 0 wakes...
    assert int(sim.actor[0]) == 0 and mask(sim) == [0, 1, 0]  # ...and must take the last one
    step(sim, 1)
    assert bool(sim.done[0]) and not bool(sim.truncated[0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_margin_comparisons_match_the_validator_to_the_last_bit(backend):
    z = np.nextafter(0.18, 1)  # 0.18 - 0.05 > 0.13 holds, 0.05 + 0.13 < z does not
    inst = Instance(np.array([[0, 0, 0.05], [0, 0, 1.0]]), np.array([[0, 0, z], [0, 0, 0]]),
                    margin=0.13)  # fmt: skip
    sim = HarvestSim.from_instances([inst], backend=backend)
    rng = np.random.default_rng(0)
    while not bool(sim.done[0]):
        legal = np.asarray(sim.action_mask()[0])
        for a in range(3):  # the mask and the explanation of an illegal action agree
            if not legal[a]:
                with pytest.raises(ValueError):
                    sim.check(sim.ops.asarray([a], sim.ops.long))
        sim.step(sim.ops.asarray([random_legal(legal, rng)], sim.ops.long))
    if not bool(sim.truncated[0]):
        assert validate_plan(inst, sim.plans()[0]) == []


def test_both_backends_compute_the_same_durations_up_to_rounding():
    from marl_harvest.sim.backend import NumpyOps, TorchOps

    x = np.random.default_rng(0).random((2000, 3))
    a, b = NumpyOps().norm(x), TorchOps().norm(torch.as_tensor(x)).numpy()
    np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)  # torch's sqrt may differ by an ulp


@pytest.mark.parametrize("backend", BACKENDS)
def test_actions_ending_within_rounding_end_at_the_same_instant(backend):
    # Arm 1's move is 1e-14 m longer than arm 0's: both must be idle at the next instant.
    sim = sim_of([0.1, 0.9 + 1e-14, 0.5], backend=backend)
    step(sim, 0)
    step(sim, 1)
    busy, _, _ = sim.zones()
    assert float(sim.now[0]) == pytest.approx(1.15) and not np.asarray(busy).any()
    assert int(sim.actor[0]) == 0 and mask(sim) == [0, 0, 1, 1]


@pytest.mark.parametrize("backend", BACKENDS)
def test_physics_durations_and_failed_moves(backend):
    sim = sim_of([0.1, 0.9], backend=backend)
    a = lambda *x: sim.ops.asarray(list(x), sim.ops.long)  # noqa: E731
    f = lambda *x: sim.ops.asarray(list(x))  # noqa: E731
    # Arm 0's move takes 2.5 s in "physics" and fails (a collision): it stays at home.
    sim.step(a(0), duration=f(2.5), failed=sim.ops.asarray([True], sim.ops.bool))
    sim.step(a(1), duration=f(1.0))  # arm 1 picks target 1 in 1 s
    assert float(sim.now[0]) == pytest.approx(1.0)
    assert not bool(np.asarray(sim.claimed)[0, 0]) and bool(np.asarray(sim.claimed)[0, 1])
    np.testing.assert_allclose(np.asarray(sim.pos)[0, 0], [0.5, 0.0, 0.25])
    step(sim, 2)  # arm 1 waits for arm 0's failed attempt to end
    assert float(sim.now[0]) == pytest.approx(2.5) and mask(sim) == [1, 0, 0]  # must retry
    step(sim, 0)  # arm 0 retries, analytically now
    assert bool(sim.done[0]) and float(sim.makespan[0]) == pytest.approx(2.5 + 1.15)
    plan = sim.plans()[0]
    assert [[p.target for p in r] for r in plan.routes] == [[0], [1]]
    assert [a for _, a, _ in sim.decisions(0)][0] == 2 + 1 + 0  # the failed move, logged


@pytest.mark.parametrize("backend", BACKENDS)
def test_single_policy_pairs_and_wait_for_all(backend):
    sim = sim_of([0.1, 0.9], backend=backend)  # arm 0 can take 0.1, arm 1 can take 0.9
    assert np.asarray(sim.pair_mask())[0].tolist() == [1, 0, 0, 1, 0]  # nobody busy: no WAIT
    sim.step_pair(sim.ops.asarray([3], sim.ops.long))  # arm 1 first (a pair k*n + j = 1*2 + 1)
    assert np.asarray(sim.pair_mask())[0].tolist() == [1, 0, 0, 0, 1]  # arm 1 busy: WAIT legal
    sim.step_pair(sim.ops.asarray([4], sim.ops.long))  # WAIT: arm 0 waits until 1.15
    assert float(sim.now[0]) == pytest.approx(1.15) and not bool(sim.done[0])
    sim.step_pair(sim.ops.asarray([0], sim.ops.long))
    assert bool(sim.done[0]) and not np.asarray(sim.pair_mask())[0].any()


def drive_open_ended(sim: HarvestSim, rng: np.random.Generator, fail_every: int = 0) -> np.ndarray:
    """Random legal play where every move is pending until finished at its analytic end (the
    earliest pending ends first), as a physics backend would report it; returns the return.
    ``fail_every`` > 0 rejects every k-th finished move."""
    total, finished = np.zeros(sim.B), 0
    while not bool(sim.done.all()):
        idle = np.asarray(sim.idle_undecided())
        if idle.any():
            m = np.asarray(sim.action_mask())
            a = np.array(
                [random_legal(r, rng) if i else sim.n for r, i in zip(m, idle, strict=True)]
            )
            rows = sim.ops.asarray(idle, sim.ops.bool)
            total += np.asarray(sim.step(sim.ops.asarray(a, sim.ops.long), rows=rows))
            continue
        clock, pending = np.asarray(sim.clock), np.asarray(sim.pending)
        tmin = np.where(pending, clock, np.inf).min(1, keepdims=True)
        first = pending & (clock <= tmin * (1 + 1e-12) + 1e-12)
        ends = np.where(first & ~idle[:, None], np.broadcast_to(tmin, clock.shape), np.inf)
        failed = np.zeros_like(first)
        if fail_every:
            for b, k in zip(*np.nonzero(first), strict=True):
                finished += 1
                failed[b, k] = finished % fail_every == 0
        f = sim.ops.asarray
        total += np.asarray(sim.finish(f(ends), f(failed, sim.ops.bool)))
    return total


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=40, deadline=None)
@given(inst=instances(max_n=6), seed=st.integers(0, 2**32 - 1))
def test_open_ended_moves_finished_at_their_analytic_end_give_the_analytic_plan(
    backend, inst, seed
):
    """The physics seam: pending moves + finish() reproduce the analytic timeline exactly.

    Only for positive durations: an analytic zero-duration move lets its arm decide again before
    the others, a pending one cannot (physical moves always take time)."""
    assume(inst.grasp_time > 0)
    sim = HarvestSim.from_instances([inst], backend=backend, open_ended=True)
    ret = drive_open_ended(sim, np.random.default_rng(seed))
    plan = sim.plans()[0]
    if bool(sim.truncated[0]):
        assert inst.margin > 0
        return
    assert validate_plan(inst, plan) == []
    assert plan.makespan == pytest.approx(-ret[0], abs=1e-12)
    # The same decisions in the analytic simulator give the same plan.
    analytic = HarvestSim.from_instances([inst], backend=backend)
    for k, a, _ in sim.decisions(0):
        step(analytic, a, k)
    assert_same_plan(analytic.plans()[0], plan)


def test_open_ended_failed_moves_free_their_target_and_batches_match_rows_alone():
    rng = np.random.default_rng(3)
    batch = [Instance(default_homes(2), rng.uniform(0, 1, (6, 3)), margin=0.0) for _ in range(5)]
    sim = HarvestSim.from_instances(batch, backend="torch", open_ended=True)
    drive_open_ended(sim, np.random.default_rng(0), fail_every=3)
    for b, inst in enumerate(batch):
        decs = sim.decisions(b)
        fails = [a - inst.n_targets - 1 for _, a, _ in decs if a > inst.n_targets]
        assert fails, "every third finished move failed"
        plan = sim.plans()[b]
        # Failed targets were picked again later, each target exactly once in the plan.
        assert sorted(p.target for r in plan.routes for p in r) == list(range(inst.n_targets))
        assert set(fails) <= {p.target for r in plan.routes for p in r}
        assert not bool(sim.pending[b].any()) and bool(sim.done[b])
        assert float(sim.makespan[b]) >= max(p.start for r in plan.routes for p in r)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_refused_target_is_blocked_for_its_arm_until_a_move_succeeds(backend):
    # Arm 0 (home z 0.25) and arm 1 (0.75); targets at z 0.1, 0.2 (arm 0's side) and 0.9.
    inst = Instance(default_homes(2), np.array([[0.5, 0, 0.1], [0.5, 0, 0.2], [0.5, 0, 0.9]]))
    sim = HarvestSim.from_instances([inst], backend=backend, open_ended=True)
    f, inf = sim.ops.asarray, float("inf")
    step(sim, 0)  # arm 0 -> target 0 (pending)
    step(sim, 2)  # arm 1 -> target 2 (pending)
    # The physics rejects arm 0's move at t = 0.5: target 0 is free again but not for arm 0.
    sim.finish(f([[0.5, inf]]), f([[True, False]], sim.ops.bool))
    assert int(sim.actor[0]) == 0 and mask(sim) == [0, 1, 0, 1]
    step(sim, 1)  # arm 0 takes target 1 instead; it succeeds at t = 1.0, which lifts the block
    sim.finish(f([[1.0, inf]]), f([[False, False]], sim.ops.bool))
    assert int(sim.actor[0]) == 0 and mask(sim) == [1, 0, 0, 1]
    step(sim, 0)  # arm 0 tries target 0 again; arm 1 finishes target 2 at t = 1.2 and waits
    sim.finish(f([[inf, 1.2]]), f([[False, False]], sim.ops.bool))
    assert int(sim.actor[0]) == 1 and mask(sim) == [0, 0, 0, 1]
    step(sim, 3)
    # Refused again at t = 1.5, with nobody busy and arm 1 unable to reach it: the block would
    # deadlock, so the target is offered again.
    sim.finish(f([[1.5, inf]]), f([[True, False]], sim.ops.bool))
    assert float(sim.now[0]) == 1.5 and int(sim.actor[0]) == 0 and mask(sim) == [1, 0, 0, 0]
    assert bool(sim.blocked[0, 0, 0]) and not bool(sim.done[0])


# ---------------------------------------------------------------- batch independence
def _assert_row_is_alone(big: HarvestSim, b: int, alone: HarvestSim) -> None:
    """Row b of ``big`` and the one row of ``alone``: every array of the episode, the masks,
    zones, observations and state, equal exactly; the same decisions and plan."""
    np_ = big.ops.numpy
    for k in HarvestSim._DYNAMIC:
        if k.startswith("log_"):  # skipped rows use log columns too: compared as decisions
            continue
        x, y = np_(getattr(big, k))[b], np_(getattr(alone, k))[0]
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert np.array_equal(x, y), (k, x, y)
    for views in ("masks", "zones", "observations", "state"):
        got, want = getattr(big, views)(), getattr(alone, views)()
        got, want = (x if isinstance(x, tuple) else (x,) for x in (got, want))
        for x, y in zip(got, want, strict=True):
            x, y = np_(x)[b], np_(y)[0]
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), views
    assert big.decisions(b) == alone.decisions(0)
    assert big.plans()[b] == alone.plans()[0]


@settings(max_examples=100, deadline=None)
@given(
    data=st.data(),
    seed=st.integers(0, 2**32 - 1),
    pairs=st.booleans(),
    backend=st.sampled_from(BACKENDS),
)
def test_each_row_of_a_batch_is_its_instance_run_alone_bit_for_bit(data, seed, pairs, backend):
    """One implementation serves one instance and a batch: row b of a batch (instances of one
    shape, different heights, velocities, grasp times and margins) equals that instance run
    alone after every decision, to the bit; margins, zero-length moves, the single policy's
    pairs (its WAIT steps skip rows) and steps after the end included."""
    first = data.draw(instances(max_n=8, max_m=4), label="first")
    shape = (first.n_arms, first.n_targets)
    more = data.draw(st.lists(instances(shape=shape), min_size=1, max_size=3), label="more")
    batch = [first, *more]
    big = HarvestSim.from_instances(batch, backend=backend)
    alone = [HarvestSim.from_instances([inst], backend=backend) for inst in batch]
    rng = np.random.default_rng(seed)
    np_, B = big.ops.numpy, len(batch)
    extra = 2  # decisions sent after the whole batch is over
    while extra:
        extra -= bool(big.done.all())
        mask = np_(big.pair_mask() if pairs else big.action_mask())
        done = np_(big.done)
        wait = big.m * big.n if pairs else big.n
        a = np.array([wait if done[b] else random_legal(mask[b], rng) for b in range(B)])
        act = big.ops.asarray(a, big.ops.long)
        got = np_(big.step_pair(act) if pairs else big.step(act))
        for b, one in enumerate(alone):
            a1 = one.ops.asarray(a[b : b + 1], one.ops.long)
            want = np_(one.step_pair(a1) if pairs else one.step(a1))
            assert got[b : b + 1].dtype == want.dtype and np.array_equal(got[b : b + 1], want)
            _assert_row_is_alone(big, b, one)


# ---------------------------------------------------------------- the kernel's arrays
def _play(sim: HarvestSim, seed: int, open_ended: bool) -> list[np.ndarray]:
    """Random legal play to the end; every array of the episode after every decision."""
    rng, seen = np.random.default_rng(seed), []
    np_ = sim.ops.numpy

    def record() -> None:
        seen.extend(np_(getattr(sim, k)).copy() for k in HarvestSim._DYNAMIC)
        seen.extend(np_(x).copy() for x in (*sim.masks(), *sim.zones(), sim.observations()))

    record()
    if open_ended:
        seen.append(drive_open_ended(sim, rng, fail_every=3))
    else:
        while not bool(sim.done.all()):
            m = np_(sim.action_mask())
            a = [
                sim.n if d else random_legal(r, rng) for r, d in zip(m, np_(sim.done), strict=True)
            ]
            seen.append(np_(sim.step(sim.ops.asarray(a, sim.ops.long))).copy())
            record()
    record()
    return seen


@pytest.mark.parametrize("open_ended", [False, True])
def test_tensors_off_the_cpu_are_copied_to_the_host_and_back(open_ended):
    """Tensors on another device go to the host for each kernel call and back (slowly); forced
    here on the CPU, the episode is the same to the bit as with the kernel on the tensors."""
    rng = np.random.default_rng(5)
    batch = [Instance(default_homes(3), rng.uniform(0, 1, (7, 3)), margin=0.05) for _ in range(4)]
    direct = HarvestSim.from_instances(batch, backend="torch", open_ended=open_ended)
    copied = HarvestSim.from_instances(batch, backend="torch", open_ended=open_ended)
    copied.ops.on_host = False
    got, want = _play(copied, 0, open_ended), _play(direct, 0, open_ended)
    assert all(np.array_equal(x, y) for x, y in zip(got, want, strict=True))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_a_simulator_on_a_cuda_device_gives_the_cpu_results():  # pragma: no cover
    rng = np.random.default_rng(6)
    batch = [Instance(default_homes(2), rng.uniform(0, 1, (6, 3))) for _ in range(3)]
    on_gpu = HarvestSim.from_instances(batch, backend="torch", device="cuda")
    assert on_gpu.masks()[0].device.type == "cuda" and on_gpu.observations().is_cuda
    got, want = _play(on_gpu, 1, False), _play(HarvestSim.from_instances(batch), 1, False)
    assert all(np.array_equal(x, y) for x, y in zip(got, want, strict=True))


def test_no_autograd_flows_through_the_simulator():
    """The simulator's arrays are data: tensors that require grad come in detached, and
    nothing that comes out has a gradient (training re-evaluates the policy instead)."""
    inst = Instance(default_homes(2), np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.9]]))
    targets = torch.tensor(inst.targets[None], requires_grad=True)
    sim = HarvestSim(targets, torch.tensor(inst.homes[None]), torch.ones(1), torch.ones(1),
                     torch.zeros(1))  # fmt: skip
    reward = sim.step(torch.tensor([0]))
    outs = (reward, sim.makespan, sim.observations(), sim.state(), sim.targets)
    assert not any(x.requires_grad for x in outs) and targets.grad is None


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    "action,arm,match",
    [(-1, None, "out of range"), (3, None, "out of range"), (0, 2, "does not exist"),
     (0, -1, "does not exist")],
)  # fmt: skip
def test_actions_and_arms_out_of_range_raise_and_change_nothing(backend, action, arm, match):
    sim = sim_of([0.1, 0.9], backend=backend)
    before = sim.snapshot()
    k = None if arm is None else sim.ops.asarray([arm], sim.ops.long)
    with pytest.raises(HarvestError, match=match):
        sim.step(sim.ops.asarray([action], sim.ops.long), k)
    after = sim.snapshot()
    assert all(np.array_equal(np.asarray(before[k]), np.asarray(after[k])) for k in before)


def test_the_kernels_run_as_plain_python_without_numba(monkeypatch):
    """Where numba is missing the kernels are plain Python: the same results, to the bit."""
    import importlib.util
    import sys

    from marl_harvest.sim import kernel

    spec = importlib.util.spec_from_file_location("plain_kernel", kernel.__file__)
    plain = importlib.util.module_from_spec(spec)
    with monkeypatch.context() as patch:
        patch.setitem(sys.modules, "numba", None)  # import numba raises ImportError
        spec.loader.exec_module(plain)
    assert not hasattr(plain.step, "py_func") and hasattr(kernel.step, "py_func")
    rng = np.random.default_rng(2)
    for open_ended in (False, True):
        batch = [
            Instance(default_homes(2), rng.uniform(0, 1, (5, 3)), margin=0.05) for _ in range(3)
        ]
        slow = HarvestSim.from_instances(batch, backend="numpy", open_ended=open_ended)
        slow._k = plain
        fast = HarvestSim.from_instances(batch, backend="numpy", open_ended=open_ended)
        got, want = _play(slow, 4, open_ended), _play(fast, 4, open_ended)
        assert all(np.array_equal(x, y) for x, y in zip(got, want, strict=True))
