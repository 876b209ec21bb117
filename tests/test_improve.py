"""``train --algo improve``: the buffer, the plan teacher, imitation, resume, DDP, bad inputs."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from helpers import VECTORS

from marl_harvest.cli import main
from marl_harvest.improve import (
    PlanBuffer,
    acceptable,
    best_rollouts,
    imitable,
    pool_instance,
    teacher_plans,
)
from marl_harvest.policies.decoding import rollout, transform
from marl_harvest.policies.model import HarvestPolicy, PolicyConfig
from marl_harvest.problem import Pick, Plan, read_instances, validate, write_instances
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim, PlanTeacher, follow_plans
from marl_harvest.solvers import get_solver
from marl_harvest.train import TrainConfig, train


def _policy(formulation: str = "multi", m: int = 2, seed: int = 0) -> HarvestPolicy:
    torch.manual_seed(seed)
    cfg = PolicyConfig(n_arms=m, embed_dim=32, hidden_dim=32, n_layers=1, formulation=formulation)
    return HarvestPolicy(cfg)


def _small(tmp_path, name: str, **kw) -> TrainConfig:
    base = {"algo": "improve", "updates": 4, "sample_size": 32, "pomo": 4, "val_every": 2,
            "val_size": 8, "embed_dim": 32, "hidden_dim": 32, "n_layers": 1, "threads": 1,
            "improve_pool": 16, "out": str(tmp_path / name)}  # fmt: skip
    return TrainConfig(**(base | kw))


# ----------------------------------------------------------------------------- the teacher


@pytest.mark.parametrize("single", [False, True], ids=["multi", "single"])
def test_the_teacher_reproduces_every_solver_plan_in_both_formulations(single):
    """Sim-made plans of several solvers (yields included at margin 0.15) are followed
    exactly: the same makespan, nothing off the plan, the validator satisfied."""
    insts = Scenario(targets=12, arms=3).generate(6, 3)
    insts = [dataclasses.replace(i, margin=0.15 if k % 2 else 0.0) for k, i in enumerate(insts)]
    for method in ("nearest_neighbour", "random", "divide"):
        plans = get_solver(method).solve(insts, 0)
        sim = HarvestSim.from_instances(insts)
        teacher = PlanTeacher(sim, plans)
        while not bool(sim.done.all()):
            if single:
                sim.step_pair(teacher.pair(sim))
            else:
                sim.step(teacher.action(sim))
        assert not bool(torch.as_tensor(teacher.off).any()), method
        got = np.asarray(sim.makespan, dtype=np.float64)
        assert got == pytest.approx([p.makespan for p in plans], rel=1e-12), method
        for inst, plan in zip(insts, sim.plans(), strict=True):
            assert not validate(inst, plan)


def test_follow_plans_is_the_teacher():
    insts = Scenario().generate(4, 1)
    plans = get_solver("nearest_neighbour").solve(insts, 0)
    sim = HarvestSim.from_instances(insts)
    follow_plans(sim, plans)
    assert [p.routes for p in sim.plans()] == [p.routes for p in plans]


def test_a_plan_that_cannot_be_followed_is_marked_off_and_the_batch_still_ends():
    insts = Scenario().generate(2, 1)
    good = get_solver("nearest_neighbour").solve(insts, 0)
    # Row 1: both arms want target 0 at once (the second pick is illegal when due).
    twice = Plan(routes=[[Pick(0, 0.0)], [Pick(0, 0.0)]], makespan=1.0)
    sim = HarvestSim.from_instances(insts)
    teacher = PlanTeacher(sim, [good[0], twice])
    while not bool(sim.done.all()):
        sim.step(teacher.action(sim))
    assert torch.as_tensor(teacher.off).tolist() == [False, True]


# ----------------------------------------------------------------------------- the buffer


def test_the_buffer_keeps_only_better_valid_complete_plans():
    inst = Scenario().generate(1, 2)[0]
    nn_plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    buf = PlanBuffer()
    key = (2, 10, 0)
    assert buf.offer(key, inst, nn_plan)
    assert not buf.offer(key, inst, nn_plan)  # not better
    # A faster but invalid plan (everything at t = 0, one arm): refused by the validator.
    cheat = Plan(routes=[[Pick(j, 0.0) for j in range(10)], []], makespan=0.1)
    assert validate(inst, cheat) and not buf.offer(key, inst, cheat)
    # Incomplete: one target missing.
    short = dataclasses.replace(nn_plan, routes=[r[:-1] if k == 0 else r
                                                 for k, r in enumerate(nn_plan.routes)],
                                makespan=nn_plan.makespan / 2)  # fmt: skip
    assert not buf.offer(key, inst, short)
    assert buf.rejected == 2 and buf.get(key).makespan == nn_plan.makespan


def test_the_buffer_round_trips_through_its_checkpoint_state():
    insts = Scenario(targets=8, arms=3).generate(3, 5)
    buf = PlanBuffer()
    for i, (inst, plan) in enumerate(zip(insts, get_solver("random").solve(insts, 0), strict=True)):
        assert buf.offer((3, 8, i), inst, plan)
    back = PlanBuffer.from_state("ck", buf.state())
    assert set(back.plans) == set(buf.plans)
    for k, p in buf.plans.items():
        assert back.plans[k].routes == p.routes and back.plans[k].makespan == p.makespan


def _state():
    inst = Scenario().generate(1, 2)[0]
    buf = PlanBuffer()
    buf.offer((2, 10, 0), inst, get_solver("nearest_neighbour").solve([inst], 0)[0])
    return buf.state()


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda s: s.pop("arm"), "expected the tensors"),
        (lambda s: s.__setitem__("start", s["start"].float()), "'start' must be a dense"),
        (lambda s: s["makespan"].fill_(math.nan), "'makespan' must be K finite"),
        (lambda s: s["keys"].__setitem__((0, 0), 0), "'keys' must be (arms"),
        (lambda s: s["target"].__setitem__((0, 0), 99), "its picks must name each target once"),
        (lambda s: s["arm"].__setitem__((0, 0), 5), "by an arm of the instance"),
        (lambda s: s["start"].__setitem__((0, 0), -1.0), "at finite start times"),
        (lambda s: s.__setitem__("keys", torch.zeros(2, 2, dtype=torch.long)), "'keys' must be"),
        (lambda s: s.__setitem__("makespan", torch.empty(1, dtype=torch.float64, device="meta")),
         "'makespan' must be a dense, contiguous"),
        (lambda s: s.__setitem__("arm", torch.zeros(1, dtype=torch.long).expand(1, 10)),
         "'arm' must be a dense, contiguous"),
    ],
)  # fmt: skip
def test_a_hostile_buffer_state_is_one_line(change, words):
    s = _state()
    change(s)
    with pytest.raises(Exception, match=None) as e:
        PlanBuffer.from_state("last.pt: key 'improve_buffer': rank 0", s)
    assert words in str(e.value) and "\n" not in str(e.value)


# ----------------------------------------------------------------------------- imitation


def test_imitable_leaves_out_a_plan_that_is_not_followed_or_not_valid():
    insts = Scenario().generate(3, 7)
    plans = get_solver("nearest_neighbour").solve(insts, 0)
    wrong = dataclasses.replace(plans[1], makespan=plans[1].makespan + 1.0)  # claims another end
    used = [plans[0], wrong, Plan(routes=[], makespan=math.inf)]
    copies = [transform(i, v) for v in range(2) for i in insts]
    sim = HarvestSim.from_instances(copies)
    teacher = PlanTeacher(sim, used * 2)
    rollout(_policy(), sim, record=True, teacher=teacher)
    ok = imitable(sim, used * 2, torch.as_tensor(teacher.off), insts)
    assert ok.tolist() == [True, False, False] * 2


def test_best_rollouts_are_the_instances_plans_in_float64():
    insts = Scenario().generate(3, 8)
    copies = [transform(i, v) for v in range(4) for i in insts]
    sim = HarvestSim.from_instances(copies, dtype=torch.float32)
    ms = rollout(_policy(), sim, greedy=False, generator=torch.Generator().manual_seed(0))
    plans = best_rollouts(sim, insts)
    for i, (inst, plan) in enumerate(zip(insts, plans, strict=True)):
        assert acceptable(inst, plan)
        assert plan.makespan == pytest.approx(float(ms.view(4, 3)[:, i].min()), rel=1e-5)


def test_a_tiny_run_imitates_a_fixed_plan_exactly(tmp_path):
    """One instance, its buffer seeded with a fixed plan that no proposal can beat (the proven
    optimum of a vector instance): after training, the greedy policy makes exactly that plan."""
    inst = read_instances(VECTORS / "n8_m2_instances.json")[0]
    fixed = get_solver("exact").solve([inst], 0)[0]
    write_instances(tmp_path / "one.json", [inst])
    buf = PlanBuffer()
    assert buf.offer((2, 8, 0), inst, fixed)
    policy = _policy()
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    from marl_harvest.train import PolicyLoss, _imitation_step, _Run

    cfg = TrainConfig(algo="improve", pomo=8, sample_size=8, threads=1)
    run = _Run(cfg, 1, 0, torch.device("cpu"), policy, optimizer, np.random.default_rng(0),
               torch.Generator().manual_seed(0), buffer=buf)  # fmt: skip
    model = PolicyLoss(policy)
    copies = [transform(inst, v) for v in range(8)]
    plans = teacher_plans(buf, [(2, 8, 0)], 8)
    for _ in range(300):
        sim = HarvestSim.from_instances(copies)
        teacher = PlanTeacher(sim, plans)
        demo = rollout(policy, sim, record=True, teacher=teacher)
        ok = imitable(sim, plans, torch.as_tensor(teacher.off), [inst])
        assert bool(ok.all())
        ce = _imitation_step(run, model, demo, ok, None, None, 8, 2, 0.0, None)[0]
        if ce < 0.01:
            break
    sim = HarvestSim.from_instances([inst])
    rollout(policy.eval(), sim)
    got = sim.plans()[0]
    assert got.routes == fixed.routes and got.makespan == pytest.approx(fixed.makespan)


def test_no_imitable_row_means_no_step():
    policy = _policy()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    from marl_harvest.train import PolicyLoss, _imitation_step, _Run

    cfg = TrainConfig(algo="improve", pomo=2, sample_size=2, threads=1)
    run = _Run(cfg, 1, 0, torch.device("cpu"), policy, torch.optim.Adam(policy.parameters()),
               np.random.default_rng(0), torch.Generator())  # fmt: skip
    insts = Scenario().generate(2, 3)
    plans = get_solver("nearest_neighbour").solve(insts, 0)
    sim = HarvestSim.from_instances(insts)
    demo = rollout(policy, sim, record=True, teacher=PlanTeacher(sim, plans))
    _imitation_step(run, PolicyLoss(policy), demo, torch.zeros(2, dtype=torch.bool), None,
                    None, 10, 2, 0.0, None)  # fmt: skip
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


# ----------------------------------------------------------------------------- the loop


def test_pool_instances_come_back_the_same():
    sc = Scenario()
    a = pool_instance(sc, 3, (2, 10, 5), (0.0, 0.1))
    b = pool_instance(sc, 3, (2, 10, 5), (0.0, 0.1))
    c = pool_instance(sc, 3, (2, 10, 6), (0.0, 0.1))
    assert np.array_equal(a.targets, b.targets) and a.margin == b.margin
    assert not np.array_equal(a.targets, c.targets)
    assert pool_instance(sc, 3, (3, 12, 0)).n_arms == 3


def test_a_mixed_single_policy_run_imitates(tmp_path):
    s = train(_small(tmp_path, "mix", formulation="single", mix_arms="1-3", mix_targets="4-8",
                     share_decoders=True, arm_context="relative", mix_margins="0-0.1"))  # fmt: skip
    assert s["updates"] == 4
    import csv

    metrics = list(csv.DictReader(open(tmp_path / "mix" / "metrics.csv")))
    assert len(metrics) == 4 and all(float(r["imitated"]) > 0.9 for r in metrics)
    # the kept plans are at least as good as the update's mean sampled rollout (their best)
    assert all(float(r["teacher_makespan"]) <= float(r["train_makespan"]) * (1 + 1e-6)
               for r in metrics)  # fmt: skip


def test_improve_flags_are_checked(tmp_path, capsys):
    for argv, words in (
        (["--algo", "improve", "--baseline", "critic"], "--algo improve imitates plans"),
        (["--algo", "improve", "--improve-evals", "-1"], "--improve-evals: must be >= 0"),
        (["--algo", "improve", "--improve-pool", "0"], "--improve-pool: must be >= 1"),
        (["--algo", "improve", "--improve-pomo", "nan"], "--improve-pomo: expected a finite"),
    ):
        assert main(["train", *argv, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err.strip()
        assert words in err and len(err.splitlines()) == 1, err
        assert not (tmp_path / "x").exists()


def test_resuming_a_run_without_a_buffer_as_improve_is_refused(tmp_path, capsys):
    train(_small(tmp_path, "r", algo="reinforce", updates=2))
    argv = ["train", "--algo", "improve", "--resume", str(tmp_path / "r"), "--updates", "4",
            "--sample-size", "32", "--pomo", "4", "--embed-dim", "32", "--hidden-dim", "32",
            "--n-layers", "1", "--out", str(tmp_path / "r")]  # fmt: skip
    assert main(argv) == 2
    assert "'improve_buffer': missing" in capsys.readouterr().err


def test_resuming_with_another_pool_is_refused(tmp_path, capsys):
    train(_small(tmp_path, "p", updates=2))
    argv = ["train", "--algo", "improve", "--resume", str(tmp_path / "p"), "--updates", "4",
            "--sample-size", "32", "--pomo", "4", "--embed-dim", "32", "--hidden-dim", "32",
            "--n-layers", "1", "--improve-pool", "16", "--seed", "1",
            "--out", str(tmp_path / "p")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "its plans belong to the run's pool" in err and "'seed': (0, 1)" in err


@pytest.mark.slow
def test_improve_on_ddp_keeps_replicas_identical(tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone",
           "-m", "marl_harvest.train", "--algo", "improve", "--improve-evals", "10",
           "--updates", "2", "--sample-size", "16", "--pomo", "4", "--val-every", "2",
           "--val-size", "4", "--embed-dim", "32", "--hidden-dim", "32", "--n-layers", "1",
           "--threads", "1", "--out", str(out)]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    errors = []
    for _ in range(2):  # one retry: torchrun's rendezvous can fail to start on a loaded machine
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, check=False)
        if r.returncode == 0:
            break
        errors.append(r.stderr[-1500:])
    assert r.returncode == 0, "\n---\n".join(errors)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["replicas_identical"] is True
    ck = torch.load(out / "last.pt", weights_only=True)
    assert len(ck["improve_buffer"]) == 2
