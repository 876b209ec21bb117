"""The problem model: files, errors, and the independent validator (docs/rules.md §6)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from helpers import VECTOR_SETS, VECTORS

from marl_harvest.problem import (
    FormatError,
    HarvestError,
    Instance,
    Pick,
    Plan,
    default_homes,
    plan_from_json,
    plan_makespan,
    read_instances,
    read_plans,
    validate,
    write_instances,
    write_plans,
)


def two_arm(targets, **kw) -> Instance:
    return Instance(homes=default_homes(2), targets=np.array(targets, float), **kw)


# ---------------------------------------------------------------- reference vectors


@pytest.mark.parametrize("name", VECTOR_SETS)
def test_validator_accepts_every_optimal_plan(name):
    insts = read_instances(VECTORS / f"{name}_instances.json")
    method, plans = read_plans(VECTORS / f"{name}_optimal_plans.json")
    optimum = json.loads((VECTORS / f"{name}_optimum.json").read_text())["optimum"]
    assert method == "exact" and len(plans) == len(insts) == len(optimum)
    for inst, plan, opt in zip(insts, plans, optimum, strict=True):
        assert validate(inst, plan) == []
        assert plan_makespan(inst, plan) == pytest.approx(opt, rel=1e-12)


def test_validator_rejects_each_invalid_vector_for_the_rule_named():
    insts = read_instances(VECTORS / "n6_m2_instances.json")
    data = json.loads((VECTORS / "n6_m2_invalid_plans.json").read_text())
    seen = set()
    for entry in data["plans"]:
        plan = plan_from_json(entry["plan"])
        rules = {v.rule for v in validate(insts[entry["instance_index"]], plan)}
        assert rules == {entry["breaks"]}, (entry["breaks"], rules)
        seen.add(entry["breaks"])
    assert seen == {"duplicate", "missing", "early_start", "makespan", "collision"}


# ---------------------------------------------------------------- hand-made plans

# Two arms at z = 0.25 and 0.75, v = 1, g = 1. Target 0 low, 1 high, 2 in the middle.
# Arm 0 reaches target 0 at t = 1.15 (0.15 m away, plus 1 s grasp), arm 1 reaches target 1 at 1.15.
TARGETS = [[0.5, 0.0, 0.1], [0.5, 0.0, 0.9], [0.5, 0.0, 0.5]]


def plan(routes, inst):
    p = Plan(routes=[[Pick(t, s) for t, s in r] for r in routes], makespan=0.0)
    p.makespan = plan_makespan(inst, p)
    return p


CASES = [
    # (name, routes, expected rules)
    ("valid", [[(0, 0.0), (2, 1.15)], [(1, 0.0)]], set()),
    ("duplicate", [[(0, 0.0), (0, 1.15), (2, 3.0)], [(1, 0.0)]], {"duplicate"}),
    ("missing", [[(0, 0.0)], [(1, 0.0)]], {"missing"}),
    ("early start", [[(0, 0.0), (2, 1.0)], [(1, 0.0)]], {"early_start"}),
    ("up to the middle and back down", [[(2, 0.0), (0, 2.0)], [(1, 3.0)]], set()),
    # Arm 1 goes from 0.9 down to 0.1 through arm 0 (zone [0.25, 0.5], then resting at 0.5).
    ("overlapping zones", [[(2, 0.0)], [(1, 0.0), (0, 1.15)]], {"collision"}),
    ("wrong arm count", [[(0, 0.0), (1, 2.0), (2, 4.0)]], {"arms"}),
    ("unknown target", [[(0, 0.0), (7, 2.0)], [(1, 0.0), (2, 3.0)]], {"target"}),
]


@pytest.mark.parametrize("name,routes,rules", CASES, ids=[c[0] for c in CASES])
def test_hand_made_plans(name, routes, rules):
    inst = two_arm(TARGETS)
    assert {v.rule for v in validate(inst, plan(routes, inst))} == rules


def test_collision_when_an_arm_moves_through_the_other_arms_height():
    inst = two_arm([[0.5, 0.0, 0.8], [0.5, 0.0, 0.9]])
    # Arm 0 goes from 0.25 up to 0.8 through arm 1 resting at 0.75.
    v = validate(inst, plan([[(0, 0.0)], [(1, 5.0)]], inst))
    assert {x.rule for x in v} == {"collision"}
    assert "arms 0 and 1" in v[0].reason


def test_collision_when_zones_overlap_in_time_only_partly():
    inst = two_arm([[0.5, 0.0, 0.6], [0.5, 0.0, 0.55]])
    # Arm 0: [0.25, 0.6] during [0, 1.35]; arm 1 from 0.75 down to 0.55 starting at 1.3.
    assert {x.rule for x in validate(inst, plan([[(0, 0.0)], [(1, 1.3)]], inst))} == {"collision"}
    # Arm 0 moves down to 0.1 (zone [0.1, 0.25] until it ends); arm 1 comes down to 0.2: legal
    # from the instant arm 0's action ends (arm 0 is then a point at 0.1), not a moment before.
    inst2 = two_arm([[0.5, 0.0, 0.1], [0.5, 0.0, 0.2]])
    end0 = inst2.duration(inst2.homes[0], inst2.targets[0])
    assert validate(inst2, plan([[(0, 0.0)], [(1, end0)]], inst2)) == []
    assert {x.rule for x in validate(inst2, plan([[(0, 0.0)], [(1, end0 - 0.01)]], inst2))} == {
        "collision"
    }


def test_margin_is_strict():
    # Zones exactly margin apart collide ("more than margin apart" is required).
    inst = Instance(default_homes(2), np.array([[0.5, 0, 0.25], [0.5, 0, 0.35]]), margin=0.1)
    inst_ok = Instance(default_homes(2), np.array([[0.5, 0, 0.25], [0.5, 0, 0.6]]), margin=0.1)
    p = [[(0, 0.0)], [(1, 0.0)]]
    assert validate(inst_ok, plan(p, inst_ok)) == []
    # Arm 1 moves down to 0.35, ending 0.1 above arm 0's point at 0.25.
    assert {v.rule for v in validate(inst, plan(p, inst))} == {"collision"}


def test_wrong_makespan_is_reported():
    inst = two_arm(TARGETS)
    p = plan([[(0, 0.0), (2, 1.15)], [(1, 0.0)]], inst)
    p.makespan *= 1 + 1e-5
    assert [v.rule for v in validate(inst, p)] == ["makespan"]
    p.makespan = plan_makespan(inst, p) * (1 + 1e-8)  # within 1e-6 relative
    assert validate(inst, p) == []


# ---------------------------------------------------------------- files


def test_round_trip(tmp_path):
    insts = read_instances(VECTORS / "n6_m3_instances.json")
    write_instances(tmp_path / "i.json", insts)
    back = read_instances(tmp_path / "i.json")
    for a, b in zip(insts, back, strict=True):
        assert np.array_equal(a.targets, b.targets) and np.array_equal(a.homes, b.homes)
        assert (a.velocity, a.grasp_time, a.margin) == (b.velocity, b.grasp_time, b.margin)
    _, plans = read_plans(VECTORS / "n6_m3_optimal_plans.json")
    write_plans(tmp_path / "p.json", "exact", plans)
    method, back_plans = read_plans(tmp_path / "p.json")
    assert method == "exact" and [p.to_json() for p in back_plans] == [p.to_json() for p in plans]


GOOD = {"homes": [[0.5, 0, 0.25], [0.5, 0, 0.75]], "targets": [[0, 0, 0]], "velocity": 1.0,
        "grasp_time": 1.0}  # fmt: skip

BAD_INSTANCES = [
    ({"velocity": None}, "key 'velocity'"),
    ({"velocity": -1.0}, "key 'velocity'"),
    ({"grasp_time": "1"}, "key 'grasp_time'"),
    ({"margin": -0.1}, "key 'margin'"),
    ({"targets": []}, "key 'targets'"),
    ({"targets": [[0, 0]]}, "key 'targets'"),
    ({"homes": [[0.5, 0, 0.75], [0.5, 0, 0.25]]}, "key 'homes'"),
    ({"homes": [[0.5, 0, 0.5], [0.5, 0, 0.5]]}, "key 'homes'"),
]


@pytest.mark.parametrize("change,key", BAD_INSTANCES)
def test_bad_instance_names_the_key_and_the_index(tmp_path, change, key):
    bad = dict(GOOD, **change)
    path = tmp_path / "i.json"
    path.write_text(json.dumps({"format": "marl-harvest/instances@1", "instances": [GOOD, bad]}))
    with pytest.raises(FormatError) as e:
        read_instances(path)
    assert str(path) in str(e.value) and "instance 1" in str(e.value) and key in str(e.value)


@pytest.mark.parametrize("missing", ["homes", "targets", "velocity", "grasp_time"])
def test_missing_key(tmp_path, missing):
    bad = {k: v for k, v in GOOD.items() if k != missing}
    path = tmp_path / "i.json"
    path.write_text(json.dumps({"format": "marl-harvest/instances@1", "instances": [bad]}))
    with pytest.raises(FormatError, match=f"instance 0: missing key '{missing}'"):
        read_instances(path)


def test_unknown_keys_are_ignored(tmp_path):
    path = tmp_path / "i.json"
    doc = {"format": "marl-harvest/instances@1", "extra": 1, "instances": [dict(GOOD, note="x")]}
    path.write_text(json.dumps(doc))
    assert read_instances(path)[0].n_targets == 1


@pytest.mark.parametrize(
    "text,match",
    [
        ("{not json", "not valid UTF-8 JSON"),
        ('{"format": "other", "instances": []}', "key 'format'"),
        ('{"format": "marl-harvest/instances@1"}', "key 'instances'"),
        ("[]", "top level"),
    ],
)
def test_bad_file(tmp_path, text, match):
    path = tmp_path / "i.json"
    path.write_text(text)
    with pytest.raises(FormatError, match=match):
        read_instances(path)


def test_bad_plan_entries_name_route_and_key(tmp_path):
    path = tmp_path / "p.json"
    doc = {"format": "marl-harvest/plans@1", "plans": [
        {"routes": [[{"target": 0, "start": 0.0}]], "makespan": 1.0},
        {"routes": [[{"target": "a", "start": 0.0}]], "makespan": 1.0},
    ]}  # fmt: skip
    path.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"plan 1: routes\[0\]\[0\]: key 'target'"):
        read_plans(path)


def test_writes_are_atomic(tmp_path):
    path = tmp_path / "i.json"
    insts = read_instances(VECTORS / "n6_m2_instances.json")
    write_instances(path, insts)
    before = path.read_bytes()

    class Boom(Instance):
        def to_json(self):
            return {"targets": object()}  # not JSON-serialisable: the dump fails half-way

    broken = [insts[0], Boom(insts[1].homes, insts[1].targets)]
    with pytest.raises(TypeError):
        write_instances(path, broken)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["i.json"]  # no temp file left behind


def test_instance_errors_are_harvest_errors():
    with pytest.raises(HarvestError, match="velocity"):
        Instance(default_homes(1), np.zeros((1, 3)), velocity=0.0)


def test_non_finite_makespan_is_rejected():
    inst = two_arm(TARGETS)
    p = plan([[(0, 0.0), (2, 1.15)], [(1, 0.0)]], inst)
    p.makespan = float("nan")
    assert [v.rule for v in validate(inst, p)] == ["makespan"]
    with pytest.raises(FormatError, match="key 'makespan': expected a finite number"):
        plan_from_json({"routes": [[]], "makespan": float("nan")})


def test_atomic_writes_get_the_usual_file_mode(tmp_path):
    import os

    from marl_harvest.atomic import atomic_text

    atomic_text(tmp_path / "a.txt", "x")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask
