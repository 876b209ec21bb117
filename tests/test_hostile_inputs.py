"""Hostile inputs, second pass (issue 25, causes 1 and 2): sizes and numbers.

Every example of the issue's "input size is unbounded" and "numbers" ends as one line and
exit 2 (or a correct result, fast), with the working folder unchanged: the rows below run
the way tests/test_hostile.py's do, with its helpers. The files are built by string
repetition, so even the 100,000-arm instance costs milliseconds to make and to refuse.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from helpers import SCENARIOS_DIR
from helpers import instances as instance_strategy
from hypothesis import given, settings
from hypothesis import strategies as st
from test_hostile import INST, plans, run_cli, scenario, snapshot, solve

from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import (
    MAX_ARMS,
    MAX_NUMBER_LENGTH,
    MAX_PICKS,
    MAX_SEED,
    MAX_TARGETS,
    MAX_TIME_LIMIT,
    check_seed,
    check_time_limit,
    load_json,
    load_toml,
    number,
    read_file,
)
from marl_harvest.problem import (
    MAX_COLLISIONS_LISTED,
    Instance,
    Pick,
    Plan,
    arm_timeline,
    default_homes,
    plan_makespan,
    validate,
)
from marl_harvest.scenario import Scenario
from marl_harvest.solvers import get_solver

CUBE = str(SCENARIOS_DIR / "cube10_2arm.toml")
DIGITS = "1" + "0" * 4999  # a 5,000-digit integer: beyond Python's int-string limit
FORMAT = '"format": "marl-harvest/instances@1"'


# --------------------------------------------------------------------------- file makers


def instance_text(homes: str, targets: str, extra: str = "") -> str:
    return (
        f'{{{FORMAT}, "instances": [{{"homes": [{homes}], "targets": [{targets}], '
        f'"velocity": 1.0, "grasp_time": 1.0{extra}}}]}}'
    )


def write(tmp: Path, name: str, text: str) -> str:
    (tmp / name).write_text(text)
    return str(tmp / name)


def many_arms(tmp: Path, m: int = 100_000) -> str:
    """An instance with ``m`` arms (2.5 MB of JSON at 100,000): refused before any array."""
    homes = ", ".join(["[0.5, 0.0, 0.5]"] * m)
    return write(tmp, "arms.json", instance_text(homes, "[0.5, 0.5, 0.5]"))


def many_targets(tmp: Path, n: int) -> str:
    """An instance with ``n`` targets (all at one point: a valid instance)."""
    targets = ", ".join(["[0.5, 0.5, 0.5]"] * n)
    return write(tmp, f"n{n}.json", instance_text("[0.5, 0.0, 0.25], [0.5, 0.0, 0.75]", targets))


def long_number_instance(tmp: Path) -> str:
    return write(tmp, "digits.json", instance_text("[0.5, 0.0, 0.5]", f"[{DIGITS}, 0.5, 0.5]"))


def plan_with_target(tmp: Path, target: str) -> str:
    text = (
        '{"format": "marl-harvest/plans@1", "plans": [{"routes": [[{"target": '
        f'{target}, "start": 0.0}}], []], "makespan": 1.0}}]}}'
    )
    return write(tmp, "plans_in.json", text)


def too_many_picks(tmp: Path) -> str:
    picks = ", ".join(['{"target": 0, "start": 0.0}'] * (MAX_PICKS + 1))
    text = (
        '{"format": "marl-harvest/plans@1", "plans": [{"routes": [['
        + picks
        + '], []], "makespan": 1.0}]}'
    )
    return write(tmp, "plans_in.json", text)


def fifo(tmp: Path) -> str:
    os.mkfifo(tmp / "fifo.json")
    return str(tmp / "fifo.json")


# --------------------------------------------------------------------------- the table


@dataclass
class Case:
    id: str
    argv: Callable[[Path], list[str]]
    says: str  # a fragment the error line must contain


def validate_args(inst: str, plan: str) -> list[str]:
    return ["validate", "--instances", inst, "--plans", plan]


def generate(scen: str, *extra: str) -> list[str]:
    return ["generate", "--scenario", scen, "--count", "1", *extra, "--out", "i.json"]


def toml(t: Path, text: str) -> str:
    return scenario(t, text)


BIG_SEED = str(MAX_SEED + 1)

CASES = [
    # Cause 1: input size. Devices and FIFOs are refused before they are opened for reading.
    Case("solve --instances /dev/zero", lambda t: solve("/dev/zero"), "/dev/zero: is a character"),
    Case(
        "validate --plans /dev/zero",
        lambda t: validate_args(str(INST), "/dev/zero"),
        "/dev/zero: is a character device",
    ),
    Case("generate --scenario /dev/zero", lambda t: generate("/dev/zero"), "/dev/zero"),
    Case(
        "evaluate --instances /dev/zero",
        lambda t: ["evaluate", "--instances", "/dev/zero", "--methods", "random"],
        "not a regular file",
    ),
    Case("solve --instances FIFO", lambda t: solve(fifo(t)), "is a FIFO"),
    Case("instances: 100,000 arms", lambda t: solve(many_arms(t)), "100000 arms, more than"),
    Case(
        "instances: 65 arms",
        lambda t: solve(many_arms(t, MAX_ARMS + 1)),
        f"the limit of {MAX_ARMS}",
    ),
    Case(
        "instances: 100,001 targets",
        lambda t: solve(many_targets(t, MAX_TARGETS + 1)),
        f"{MAX_TARGETS + 1} targets, more than the limit",
    ),
    Case(
        "ortools on 20,000 targets",
        lambda t: solve(many_targets(t, 20_000), "ortools"),
        "more than the 4000 that ortools",
    ),
    Case(
        "ortools_relaxed on 20,000 targets",
        lambda t: solve(many_targets(t, 20_000), "ortools_relaxed"),
        "more than the 4000 that ortools",
    ),
    Case(
        "exact on 201 targets",
        lambda t: solve(many_targets(t, 201), "exact", "--time-limit", "1"),
        "more than the 200 that exact accepts",
    ),
    Case(
        "plans: more picks than the limit",
        lambda t: validate_args(str(INST), too_many_picks(t)),
        f"{MAX_PICKS + 1} picks, more than the limit",
    ),
    Case(
        "bench --targets 1000000",
        lambda t: ["bench", "--targets", "1000000"],
        "--targets: expected an integer in 1..100000",
    ),
    Case("bench --arms 65", lambda t: ["bench", "--arms", "65"], "--arms"),
    Case("bench --solvers 10,abc", lambda t: ["bench", "--solvers", "10,abc"], "--solvers"),
    Case("bench --solvers 10**6", lambda t: ["bench", "--solvers", "1000000"], "1..100000"),
    Case("bench --batch 10**8", lambda t: ["bench", "--batch", "100000000"], "--batch"),
    Case(
        "bench --solvers --count 10**7",
        lambda t: ["bench", "--solvers", "10", "--count", "10000000"],
        "--count",
    ),
    Case("bench --envs --seconds 1e300", lambda t: ["bench", "--seconds", "1e300"], "--seconds"),
    Case(
        "generate --count 10**7",
        lambda t: [*generate(CUBE)[:4], "10000000", "--out", "i.json"],
        "at most 1000000 instances",
    ),
    # Cause 2: numbers. A 5,000-digit integer is no ValueError in a loader.
    Case(
        "instances: a 5,000-digit integer",
        lambda t: solve(long_number_instance(t)),
        f"a number of 5000 characters (at most {MAX_NUMBER_LENGTH})",
    ),
    Case(
        "plans: a 5,000-digit target",
        lambda t: validate_args(str(INST), plan_with_target(t, DIGITS)),
        "a number of 5000 characters",
    ),
    Case(
        "scenario: a 5,000-digit integer",
        lambda t: generate(toml(t, f"arms = {DIGITS}\n")),
        "integer string conversion",
    ),
    Case(
        "scenario: a 5,000-digit float",
        lambda t: generate(toml(t, f"velocity = {DIGITS}.5\n")),
        "a number of 5002 characters",
    ),
    Case("generate --seed 2**31", lambda t: generate(CUBE, "--seed", BIG_SEED), "--seed"),
    Case("solve --seed 2**31", lambda t: solve(str(INST), "random", "--seed", BIG_SEED), "--seed"),
    Case("solve --seed 2**63", lambda t: solve(str(INST), "random", "--seed", str(2**63)), "0.."),
    Case(
        "solve --seed of 5,000 digits",
        lambda t: solve(str(INST), "random", "--seed", DIGITS),
        "5000 characters",
    ),
    Case("evaluate --seed 2**31", lambda t: ["evaluate", "--seed", BIG_SEED], "--seed"),
    Case(
        "simulate --seed 2**31",
        lambda t: ["simulate", "--scenario", CUBE, "--method", "random", "--seed", BIG_SEED],
        "--seed",
    ),
    Case("run --seed 2**31", lambda t: ["run", "--seed", BIG_SEED], "--seed"),
    Case(
        "physics-compare --seed 2**31", lambda t: ["physics-compare", "--seed", BIG_SEED], "--seed"
    ),
    Case("calibrate --seed 2**31", lambda t: ["calibrate", "--seed", BIG_SEED], "--seed"),
    Case("experiment --seed 2**31", lambda t: ["experiment", "tree", "--seed", BIG_SEED], "--seed"),
    Case("train --seed 2**31", lambda t: ["train", "--seed", BIG_SEED], "--seed"),
    Case("train --val-seed 2**63", lambda t: ["train", "--val-seed", str(2**63)], "--val-seed"),
    Case(
        "+ls --time-limit 1e300",
        lambda t: solve(str(INST), "nearest_neighbour+ls", "--time-limit", "1e300"),
        "--time-limit: expected a finite number > 0 and <= 86400",
    ),
    Case(
        "+search --time-limit 1e300",
        lambda t: solve(str(INST), "policy:x.pt+search", "--time-limit", "1e300"),
        "<= 86400",
    ),
    Case(
        "exact --time-limit a day and a second",
        lambda t: solve(str(INST), "exact", "--time-limit", "86401"),
        "<= 86400",
    ),
    Case(
        "evaluate --time-limit 1e300",
        lambda t: ["evaluate", "--time-limit", "1e300"],
        "--time-limit",
    ),
    Case(
        "simulate --time-limit 1e300",
        lambda t: [
            "simulate",
            "--scenario",
            CUBE,
            "--method",
            "random+ls",
            "--time-limit",
            "1e300",
        ],
        "--time-limit",
    ),
    Case("run --time-limit 1e300", lambda t: ["run", "--time-limit", "1e300"], "--time-limit"),
    Case(
        "physics-compare --time-limit 1e300",
        lambda t: ["physics-compare", "--time-limit", "1e300"],
        "--time-limit",
    ),
    Case(
        "bench --time-limit 1e300",
        lambda t: ["bench", "--solvers", "10", "--time-limit", "1e300"],
        "--time-limit",
    ),
    Case(
        "experiment --time-limit 1e300",
        lambda t: ["experiment", "tree", "--time-limit", "1e300"],
        "--time-limit",
    ),
    Case(
        "experiment --exact-limit 1e300",
        lambda t: ["experiment", "pareto", "--exact-limit", "1e300", "--quick"],
        "--exact-limit must be > 0 seconds and at most 86400",
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # default outputs (logs/...) would land here
    argv = case.argv(tmp_path)
    before = snapshot(tmp_path)
    code, err = run_cli(argv, tmp_path, capsys, False)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in err, err
    assert 1 <= len(lines) <= 3, err
    assert "error:" in lines[-1] and case.says in lines[-1], err
    assert snapshot(tmp_path) == before


def test_cases_are_distinct():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


# --------------------------------------------------------------------------- correct results


@pytest.mark.slow
def test_the_limits_themselves_are_accepted(tmp_path, monkeypatch, capsys):
    """At the limits (64 arms; the largest seed; a day's time limit on a fast method) the
    commands work, so the rows above test the limits and not something else."""
    monkeypatch.chdir(tmp_path)
    homes = default_homes(MAX_ARMS).tolist()
    doc = {
        "format": "marl-harvest/instances@1",
        "instances": [
            {"homes": homes, "targets": [[0.5, 0.5, 0.5]] * 3, "velocity": 1.0, "grasp_time": 1.0}
        ],
    }
    (tmp_path / "m64.json").write_text(json.dumps(doc))
    assert main(solve("m64.json", "random", "--seed", str(MAX_SEED))) == 0
    assert main(["validate", "--instances", "m64.json", "--plans", "plans.json"]) == 0
    assert main(solve(str(INST), "divide", "--time-limit", str(MAX_TIME_LIMIT))) == 0
    # OR-Tools' seed is 32 bits: the largest seed, and the ones derived from it, still run.
    argv = [
        "evaluate",
        "--instances",
        str(INST),
        "--methods",
        "ortools",
        "--seed",
        str(MAX_SEED),
        "--time-limit",
        "0.05",
        "--out-dir",
        "ev",
    ]
    assert main(argv) == 0
    capsys.readouterr()


def test_a_plan_with_more_picks_than_targets_is_invalid_at_once(tmp_path, monkeypatch, capsys):
    """More picks than targets: the duplicates are listed and the timeline is not built."""
    monkeypatch.chdir(tmp_path)
    picks = [{"target": k % 6, "start": 0.0} for k in range(500)]
    path = plans(tmp_path, [{"routes": [picks, []], "makespan": 1.0}] * 20)
    assert main(["validate", "--instances", str(INST), "--plans", path]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[-1].endswith("0/20 valid, mean makespan 1.0000")
    assert {line.split(": ")[1] for line in out[:-1]} == {"duplicate"}


@pytest.mark.slow
def test_validate_of_a_plan_whose_actions_all_overlap_is_fast_and_right(
    tmp_path, monkeypatch, capsys
):
    """The issue's 1.3 MB plans file: every start at 0, so every action of an arm overlaps
    every other (the old validator compared all those pairs: minutes). The sweep finds what
    the plan breaks: early starts, and no collision where the arms keep to their halves."""
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    n = 10_000
    targets = rng.random((n, 3))
    doc = {
        "format": "marl-harvest/instances@1",
        "instances": [
            {
                "homes": [[0.5, 0.0, 0.25], [0.5, 0.0, 0.75]],
                "targets": targets.tolist(),
                "velocity": 1.0,
                "grasp_time": 1.0,
            }
        ],
    }
    (tmp_path / "big.json").write_text(json.dumps(doc))
    low = np.flatnonzero(targets[:, 2] < 0.5).tolist()
    high = np.flatnonzero(targets[:, 2] >= 0.5).tolist()
    plan = {
        "routes": [
            [{"target": j, "start": 0} for j in low],
            [{"target": j, "start": 0} for j in high],
        ],
        "makespan": 1.0,
    }
    path = plans(tmp_path, [plan])
    assert main(["validate", "--instances", "big.json", "--plans", path]) == 1
    rules = {line.split(": ")[1] for line in capsys.readouterr().out.splitlines()[:-1]}
    assert rules == {"early_start", "makespan"}


def test_collisions_listed_stop_at_the_limit():
    """A plan whose every pair of actions collides lists MAX_COLLISIONS_LISTED of them and
    says there are more (a full list would be quadratic in the picks)."""
    n = 200
    inst = Instance(default_homes(2), np.tile([0.5, 0.5, 0.5], (n, 1)))
    routes = [[Pick(j, 0.0) for j in range(0, n, 2)], [Pick(j, 0.0) for j in range(1, n, 2)]]
    plan = Plan(routes, 0.0)
    plan.makespan = plan_makespan(inst, plan)
    found = [v for v in validate(inst, plan) if v.rule == "collision"]
    assert len(found) == MAX_COLLISIONS_LISTED + 1
    assert "more collisions than the 1000 listed" in found[-1].reason


# ------------------------------------------------------- the validator checks every pair of arms


def brute_force_collisions(inst: Instance, plan: Plan) -> list[str]:
    """The collision rule stated directly: every piece of every pair of arms (the validator
    before the sweep; quadratic)."""
    tol = 1e-9
    lines = [arm_timeline(inst, k, r) for k, r in enumerate(plan.routes)]
    out = []
    for a in range(inst.n_arms):
        for b in range(a + 1, inst.n_arms):
            for s0, e0, lo0, hi0 in lines[a]:
                for s1, e1, lo1, hi1 in lines[b]:
                    start = max(s0, s1)
                    if min(e0, e1) - start <= tol * max(1.0, abs(start)):
                        continue
                    sep = max(lo0 - hi1, lo1 - hi0)
                    if sep <= inst.margin:
                        out.append(
                            f"collision: arms {a} and {b} during [{start:.6g}, "
                            f"{min(e0, e1):.6g}]: zones [{lo0:.6g}, {hi0:.6g}] and "
                            f"[{lo1:.6g}, {hi1:.6g}] are {sep:.6g} apart, need > "
                            f"{inst.margin:g}"
                        )
    return out


@settings(max_examples=150, deadline=None)
@given(
    inst=instance_strategy(max_n=40, max_m=4),
    seed=st.integers(0, 2**32 - 1),
    starts=st.sampled_from(["zero", "random", "increasing", "decreasing", "jitter"]),
)
@pytest.mark.slow
def test_the_sweep_finds_every_collision_of_every_pair_of_arms(inst, seed, starts):
    """Random assignments and start times (plans that start early, all at once, or in any
    order): the validator lists exactly the collisions that comparing every piece of every
    pair of arms finds, in the same order and words."""
    rng = np.random.default_rng(seed)
    n, m = inst.n_targets, inst.n_arms
    arm = rng.integers(0, m, n)
    routes = []
    for k in range(m):
        mine = rng.permutation(np.flatnonzero(arm == k))
        t = {
            "zero": np.zeros(len(mine)),
            "random": rng.random(len(mine)) * 5,
            "increasing": np.arange(len(mine)) * 1.1,
            "decreasing": np.arange(len(mine))[::-1] * 1.1,
            "jitter": np.arange(len(mine)) * 1.5 + rng.normal(0, 0.3, len(mine)),
        }[starts]
        routes.append([Pick(int(j), float(s)) for j, s in zip(mine, t, strict=True)])
    plan = Plan(routes, 0.0)
    plan.makespan = plan_makespan(inst, plan)
    want = brute_force_collisions(inst, plan)
    got = [str(v) for v in validate(inst, plan) if v.rule == "collision"]
    if len(want) <= MAX_COLLISIONS_LISTED:
        assert got == want
    else:  # the list stops at the limit, and says so
        assert len(got) == MAX_COLLISIONS_LISTED + 1 and set(got[:-1]) <= set(want)


# --------------------------------------------------------------------------- the API


def test_the_api_has_the_same_limits():
    with pytest.raises(HarvestError, match="65 arms, more than the limit of 64"):
        Instance(np.c_[np.full(65, 0.5), np.zeros(65), np.arange(65.0)], np.zeros((1, 3)))
    with pytest.raises(HarvestError, match="100001 targets, more than the limit"):
        Instance(default_homes(2), np.zeros((MAX_TARGETS + 1, 3)))
    with pytest.raises(HarvestError, match="arms must be an integer in 1..64"):
        Scenario(arms=1000)
    with pytest.raises(HarvestError, match="targets must be an integer in 1..100000"):
        Scenario(targets=10**6)
    for seed in (-1, MAX_SEED + 1, 2**63, 1.5, True, "3"):
        with pytest.raises(HarvestError, match="seed"):
            Scenario().generate(1, seed)
    assert len(Scenario().generate(1, MAX_SEED)) == 1
    for method in ("nearest_neighbour+ls", "ortools", "ortools_relaxed", "exact"):
        with pytest.raises(HarvestError, match="86400"):
            get_solver(method, time_limit=1e300)


def test_the_number_parser():
    assert number("5", "x", integer=True, low=0, text=True) == 5
    assert number(2.5, "x", low=0, low_open=True, high=3) == 2.5
    assert check_seed(MAX_SEED) == MAX_SEED and check_time_limit(MAX_TIME_LIMIT) == MAX_TIME_LIMIT
    bad = [
        ("5", {}),  # a string from a file is no number
        ("5", {"integer": True}),
        (True, {}),
        (None, {}),
        (math.nan, {}),
        (math.inf, {}),
        (10**400, {}),
        ("1" * 5000, {"text": True}),
        ("x", {"text": True}),
        (0, {"low": 0, "low_open": True}),
        (4, {"high": 3}),
        (1.5, {"integer": True}),
    ]
    for value, bounds in bad:
        with pytest.raises(HarvestError, match="^what: expected"):
            number(value, "what", **bounds)


def test_the_file_reader(tmp_path):
    """Size limits by stat before reading, and at most limit + 1 bytes read; no device, FIFO
    or directory is opened for reading."""
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate((1 << 30) + 1)  # sparse: over 1 GiB without writing it
    with pytest.raises(HarvestError, match="over the limit of 1 GiB"):
        load_json(big)
    (tmp_path / "s.json").write_text("[1, 2]")
    with pytest.raises(HarvestError, match="over the limit of 5 bytes"):
        read_file(tmp_path / "s.json", limit=5)
    assert read_file(tmp_path / "s.json", limit=6) == b"[1, 2]"
    for path, why in (
        ("/dev/zero", "character device"),
        (fifo(tmp_path), "FIFO"),
        (str(tmp_path), "is a directory"),
        (tmp_path / "no", "file not found"),
    ):
        with pytest.raises(HarvestError, match=why):
            read_file(path)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(HarvestError, match="nested too deeply"):
        load_json(deep)
    (tmp_path / "bad.toml").write_bytes(b"a = \xff")
    with pytest.raises(HarvestError, match="not UTF-8"):
        load_toml(tmp_path / "bad.toml")
    (tmp_path / "int.toml").write_text(f"a = {DIGITS}\n")
    with pytest.raises(HarvestError, match="not valid TOML"):
        load_toml(tmp_path / "int.toml")
