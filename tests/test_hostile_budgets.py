"""Time limits a method cannot keep are refused up front: exit 2, one line naming the method and
its minimum, no traceback, nothing written (the rows of ``tests/test_hostile.py``'s kind).

Limits beyond the documented maximum (one day) are the argument parser's (test_hostile.py);
these rows are the methods' own: OR-Tools below its minimum, alone or inside ``+ls``, where a
timed method gets half of the limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from helpers import VECTORS
from test_hostile import run_cli, snapshot, solve

INST = str(VECTORS / "n6_m2_instances.json")


@dataclass(frozen=True)
class Case:
    id: str
    argv: list[str]
    says: str


CASES = [
    Case("ortools below its minimum", solve(INST, "ortools", "--time-limit", "0.005"), "0.01 s"),
    Case(
        "ortools_relaxed below its minimum",
        solve(INST, "ortools_relaxed", "--time-limit", "0.001"),
        "at least 0.01 s",
    ),
    Case(
        "ortools+ls: half the limit below ortools' minimum",
        solve(INST, "ortools+ls", "--time-limit", "0.015"),
        "ortools gets 50% of the time limit",
    ),
    Case(
        "--improve on ortools below the minimum",
        solve(INST, "ortools", "--improve", "--time-limit", "0.01"),
        "ortools needs at least 0.01 s",
    ),
    Case(
        "evaluate: ortools below its minimum",
        [
            "evaluate",
            "--instances",
            INST,
            "--methods",
            "ortools",
            "--time-limit",
            "0.002",
            "--out-dir",
            "ev",
        ],
        "ortools needs at least 0.01 s",
    ),  # fmt: skip
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_limit_the_method_cannot_keep_is_refused(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    code, err = run_cli(case.argv, tmp_path, capsys, False)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in err and len(lines) == 1, err
    assert "error:" in lines[0] and case.says in lines[0], err
    assert snapshot(tmp_path) == before


@pytest.mark.slow
def test_the_same_methods_run_at_a_limit_they_can_keep(tmp_path, monkeypatch, capsys):
    """The rows above test the limit, not the method: 10 ms (20 ms for +ls) runs."""
    monkeypatch.chdir(tmp_path)
    assert run_cli(solve(INST, "ortools", "--time-limit", "0.01"), tmp_path, capsys, False)[0] == 0
    argv = solve(INST, "ortools+ls", "--time-limit", "0.02")
    assert run_cli(argv, tmp_path, capsys, False)[0] == 0
