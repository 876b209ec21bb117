"""Mutated instance, plan and scenario files never crash ``solve``, ``validate`` or ``generate``.

Each example starts from a valid file, changes a few keys, values, types or bytes, and runs
the command in-process: the outcome is a result (exit 0; ``validate`` may also say the plan
is invalid, exit 1) or a one-line error with exit 2 and no file written. An uncaught
exception fails the test.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from helpers import VECTORS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marl_harvest.cli import main

INSTANCES = json.loads((VECTORS / "n6_m2_instances.json").read_text())
PLANS = json.loads((VECTORS / "n6_m2_optimal_plans.json").read_text())

#: Values a careless or hostile file may hold where a number, list or string is expected.
HOSTILE = st.one_of(
    st.sampled_from([None, True, False, 0, 1, -1, 2, 7, 2**63, 10**400, "", "1", "x", [], {}]),
    st.sampled_from([0.0, -0.0, 0.5, -1.5, 1e-320, 1e308, math.nan, math.inf, -math.inf]),
    st.lists(st.sampled_from([0, 0.5, "0.5", None, [0.1, 0.2, 0.3]]), max_size=4),
    st.text(max_size=5),
)

SETTINGS = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def _paths(obj: Any, here: tuple = ()) -> list[tuple]:
    """Every location in a JSON tree (the root excluded), as key/index tuples."""
    out = []
    items = (
        obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else []
    )
    for k, v in items:
        out.append((*here, k))
        out += _paths(v, (*here, k))
    return out


def _parent(doc: Any, path: tuple) -> Any:
    for k in path[:-1]:
        doc = doc[k]
    return doc


@st.composite
def mutated_json(draw, doc: dict) -> bytes:
    """``doc`` with 1-3 changes to its tree, then maybe a few changed bytes."""
    doc = json.loads(json.dumps(doc))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(doc)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _parent(doc, path), path[-1]
        op = draw(st.sampled_from(["replace", "delete", "add", "duplicate"]))
        if op == "replace":
            parent[key] = draw(HOSTILE)
        elif op == "delete":
            del parent[key]
        elif op == "add" and isinstance(parent, dict):
            parent[draw(st.sampled_from(["extra", "margin", "skeleton", "method", "x"]))] = draw(
                HOSTILE
            )
        elif op == "duplicate" and isinstance(parent, list):
            parent.append(json.loads(json.dumps(parent[key])))
    data = bytearray(json.dumps(doc).encode())
    for _ in range(draw(st.integers(0, 2))):  # byte edits: corruption, truncation, bad UTF-8
        i = draw(st.integers(0, len(data)))
        op = draw(st.sampled_from(["set", "insert", "truncate"]))
        if op == "truncate":
            del data[i:]
        elif op == "insert":
            data[i:i] = bytes([draw(st.integers(0, 255))])
        elif data and i < len(data):
            data[i] = draw(st.integers(0, 255))
    return bytes(data)


def _small(doc: dict, key: str, count: int = 2) -> dict:
    return {**doc, key: doc[key][:count]}


def _check(code: int, err: str, out: Path, allowed: tuple[int, ...] = (0,)) -> None:
    lines = err.strip().splitlines()
    if code == 2:
        assert len(lines) == 1 and "error:" in lines[0] and "Traceback" not in err, err
        assert not out.exists(), "a refused command wrote its output"
    else:
        assert code in allowed, (code, err)


def _run(argv: list[str], capsys) -> tuple[int, str]:
    capsys.readouterr()
    code = main(argv)
    return code, capsys.readouterr().err


@SETTINGS
@given(data=mutated_json(_small(INSTANCES, "instances")))
def test_solve_on_mutated_instances(tmp_path, capsys, data):
    src, out = tmp_path / "i.json", tmp_path / "p.json"
    src.write_bytes(data)
    out.unlink(missing_ok=True)
    code, err = _run(["solve", "--instances", str(src), "--method", "random", "--out", str(out)],
                     capsys)  # fmt: skip
    _check(code, err, out)


@SETTINGS
@given(
    inst=st.one_of(st.none(), mutated_json(_small(INSTANCES, "instances"))),
    plans=mutated_json(_small(PLANS, "plans")),
)
def test_validate_on_mutated_files(tmp_path, capsys, inst, plans):
    good = json.dumps(_small(INSTANCES, "instances")).encode()
    (tmp_path / "i.json").write_bytes(good if inst is None else inst)
    (tmp_path / "p.json").write_bytes(plans)
    code, err = _run(
        ["validate", "--instances", str(tmp_path / "i.json"), "--plans", str(tmp_path / "p.json")],
        capsys,
    )
    _check(code, err, tmp_path / "nothing", allowed=(0, 1))  # 1: a plan breaks a rule


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{}"
    return '""'  # None has no TOML spelling


SCENARIO = {
    "name": "s",
    "arms": 2,
    "targets": 5,
    "velocity": 1.0,
    "grasp_time": 1.0,
    "margin": 0.0,
    "homes": [[0.5, 0.0, 0.25], [0.5, 0.0, 0.75]],
}
DISTRIBUTIONS = [
    {"kind": "uniform", "low": [0.0, 0.0, 0.0], "high": [1.0, 1.0, 1.0]},
    {"kind": "apple_tree", "offset": [0.5, 0.5, 0.0], "apple_radius": 0.04},
]


@st.composite
def mutated_scenario(draw) -> bytes:
    top = dict(SCENARIO)
    dist = dict(draw(st.sampled_from(DISTRIBUTIONS)))
    for _ in range(draw(st.integers(1, 3))):
        table = draw(st.sampled_from([top, dist]))
        key = draw(st.sampled_from(sorted(table) + ["extra"]))
        if draw(st.booleans()) and key in table:
            del table[key]
        else:
            table[key] = draw(HOSTILE)
    lines = [f"{k} = {_toml_value(v)}" for k, v in top.items()]
    lines += ["[distribution]"] + [f"{k} = {_toml_value(v)}" for k, v in dist.items()]
    data = bytearray("\n".join(lines).encode() + b"\n")
    for _ in range(draw(st.integers(0, 1))):
        i = draw(st.integers(0, len(data) - 1))
        data[i] = draw(st.integers(0, 255))
    return bytes(data)


@SETTINGS
@given(data=mutated_scenario())
def test_generate_on_mutated_scenarios(tmp_path, capsys, data):
    src, out = tmp_path / "s.toml", tmp_path / "i.json"
    src.write_bytes(data)
    out.unlink(missing_ok=True)
    code, err = _run(["generate", "--scenario", str(src), "--count", "2", "--out", str(out)],
                     capsys)  # fmt: skip
    _check(code, err, out)
