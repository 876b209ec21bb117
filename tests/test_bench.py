"""``marl-harvest bench``: its subcommands, the old flag spellings that map onto them, the
sizes it refuses (one line, exit 2, nothing written), and benchmarks/bench_training.py."""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from helpers import SCENARIOS_DIR
from test_hostile import POLICY_2ARM, run_cli, snapshot

from marl_harvest.cli import main
from marl_harvest.commands import bench

REPO = Path(__file__).resolve().parents[1]
CUBE1 = str(SCENARIOS_DIR / "cube10_1arm.toml")
P = str(POLICY_2ARM)


# --------------------------------------------------------------------------- refused sizes


@dataclass
class Case:
    id: str
    argv: Callable[[Path], list[str]]
    says: str


CASES = [
    # the report: batch 1 at 100,000 targets ran past 20 s
    Case("sim: 100,000 targets", lambda t: ["bench", "sim", "--targets", "100000", "--batch", "1"],
         "--targets 100000: bench sim runs at most 1,000 targets"),
    Case("old spelling: 100,000 targets",
         lambda t: ["bench", "--targets", "100000", "--batch", "1"],
         "--targets 100000: bench sim runs at most 1,000 targets"),
    Case("sim: 1,001 targets", lambda t: ["bench", "sim", "--targets", "1001", "--batch", "1"],
         "at most 1,000 targets"),
    Case("sim: batch x targets^2", lambda t: ["bench", "sim", "--targets", "200"],
         "--batch 1024 at --targets 200: bench sim runs at most batch x targets^2 = 16,777,216; "
         "at 200 targets use --batch 419 or less"),
    Case("sim: AEC episodes x targets",
         lambda t: ["bench", "sim", "--targets", "1000", "--batch", "16"],
         "--episodes 30 at --targets 1000: bench sim runs at most episodes x targets = 10,000"),
    Case("sim: a million episodes", lambda t: ["bench", "sim", "--episodes", "1000000"],
         "--episodes 1000000 at --targets 20"),
    Case("sim: targets beyond the instance limit", lambda t: ["bench", "sim", "--targets", "10**6"],
         "--targets"),
    Case("envs: 5,000 targets", lambda t: ["bench", "envs", "--targets", "5000", "--batch", "1"],
         "--targets 5000: bench envs runs at most 1,000 targets"),
    Case("envs: batch x targets", lambda t: ["bench", "envs", "--batch", "100000"],
         "--batch 100000 at --targets 20: bench envs runs at most batch x targets = 131,072"),
    Case("old --envs: batch x targets", lambda t: ["bench", "--envs", "--batch", "100000"],
         "bench envs runs at most batch x targets"),
    Case("solvers: a size of 5,000", lambda t: ["bench", "solvers", "--sizes", "10,5000"],
         "--sizes 5000: bench solvers runs at most 1,000 targets"),
    Case("old --solvers: a size of 5,000", lambda t: ["bench", "--solvers", "5000"],
         "--solvers 5000: bench solvers runs at most 1,000 targets"),
    Case("solvers: 101 instances", lambda t: ["bench", "solvers", "--count", "101"],
         "--count 101: bench solvers runs at most 100 instances per size"),
    Case("policy: a size of 2,000", lambda t: ["bench", "policy", P, "--sizes", "2000"],
         "--sizes 2000: bench policy runs at most 1,000 targets"),
    Case("old --policy: a size of 2,000", lambda t: ["bench", "--policy", P, "--solvers", "2000"],
         "--solvers 2000: bench policy runs at most 1,000 targets"),
    Case("policy: no path", lambda t: ["bench", "policy"], "PATH"),
    Case("policy: a missing file", lambda t: ["bench", "policy", "nope.pt", "--sizes", "4"],
         "nope.pt"),
    Case("policy: for other arms", lambda t: ["bench", "policy", P, "--arms", "3"],
         "per-arm decoders for 2 arms, --arms has 3"),
    Case("old spelling: a flag the mode does not take",
         lambda t: ["bench", "--envs", "--episodes", "3"],
         "--episodes does not apply to bench envs"),
    Case("old flag before a subcommand", lambda t: ["bench", "--targets", "5", "sim"],
         "--targets comes after the subcommand: marl-harvest bench sim --targets"),
    Case("training --against", lambda t: ["bench", "training", "--against", "HEAD"],
         "--against HEAD: bench training measures this code only"),
    Case("old --training --against", lambda t: ["bench", "--training", "multi", "--against", "v1"],
         "--against v1: bench training measures this code only; to compare with a git revision "
         "run python benchmarks/bench_training.py --against v1"),
    Case("training: a missing scenario",
         lambda t: ["bench", "training", "--scenarios", "missing.toml"], "missing.toml"),
    Case("an unknown subcommand", lambda t: ["bench", "speed"], "'speed'"),
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_bench_input_is_one_line_exit_2_and_writes_nothing(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    code, err = run_cli(case.argv(tmp_path), tmp_path, capsys, False)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert "Traceback" not in err, err
    assert 1 <= len(lines) <= 3, err
    assert "error:" in lines[-1] and case.says in lines[-1], err
    assert snapshot(tmp_path) == before


def test_cases_are_distinct():
    assert len({c.id for c in CASES}) == len(CASES)


# --------------------------------------------------------------------------- old spellings


@pytest.fixture
def calls(monkeypatch):
    """The bench functions, recording their arguments instead of measuring."""
    seen: list[tuple] = []

    def fake(name: str, out: object) -> Callable:
        def record(*args, **kwargs):
            seen.append((name, args, kwargs))
            return out

        return record

    monkeypatch.setattr(bench, "bench_sim", fake("sim", []))
    for name in ("solvers", "policy", "envs", "training"):
        monkeypatch.setattr(bench, f"bench_{name}", fake(name, f"| {name} |"))
    return seen


SPELLINGS = [
    (["bench"], ["bench", "sim"]),
    (["bench", "--batch", "16", "--targets", "5", "--arms", "3", "--episodes", "2"],
     ["bench", "sim", "--batch", "16", "--targets", "5", "--arms", "3", "--episodes", "2"]),
    (["bench", "--solvers", "4,5", "--count", "1", "--time-limit", "0.05", "--arms", "3"],
     ["bench", "solvers", "--sizes", "4,5", "--count", "1", "--time-limit", "0.05", "--arms", "3"]),
    (["bench", "--policy", P, "--solvers", "4", "--count", "2"],
     ["bench", "policy", P, "--sizes", "4", "--count", "2"]),
    (["bench", "--policy", P], ["bench", "policy", P]),
    (["bench", "--envs", "--seconds", "0.01", "--rounds", "1", "--targets", "4", "--batch", "2"],
     ["bench", "envs", "--seconds", "0.01", "--rounds", "1", "--targets", "4", "--batch", "2"]),
    (["bench", "--training", "single", "--rounds", "2", "--threads", "2", "--scenarios", "a,b"],
     ["bench", "training", "single", "--rounds", "2", "--threads", "2", "--scenarios", "a,b"]),
    (["bench", "--training", "multi"], ["bench", "training"]),
]  # fmt: skip


@pytest.mark.parametrize(
    "old,new", SPELLINGS, ids=[" ".join(o[1:]) or "bench" for o, _ in SPELLINGS]
)
@pytest.mark.slow
def test_an_old_spelling_runs_its_subcommand_and_prints_nothing_else(old, new, calls, capsys):
    assert main(old) == 0
    old_out = capsys.readouterr()
    assert main(new) == 0
    new_out = capsys.readouterr()
    assert len(calls) == 2 and calls[0] == calls[1]
    assert calls[0][0] == new[1]
    assert old_out.out == new_out.out and old_out.err == new_out.err == ""


def test_the_subcommands_get_their_defaults(calls):
    for argv in (["bench", "sim"], ["bench", "solvers"], ["bench", "envs"], ["bench", "training"]):
        assert main(argv) == 0
    sim, solvers, envs, training = calls
    assert sim[2] == {"batch": 1024, "n": 20, "m": 2, "episodes": 30}
    assert solvers[1] == ((10, 20, 50, 100),) and solvers[2]["count"] == 10
    assert envs[1] == (20, 2, 1024, 1.0, 3)
    assert training[1] == (None,) and training[2] == {"formulation": "multi", "rounds": 3,
                                                      "threads": 1}  # fmt: skip


def test_the_limits_themselves_are_accepted(calls):
    """At each bound the command runs (here without measuring), so the rows above test the
    bounds and not something else."""
    ok = [
        ["bench", "sim", "--targets", "1000", "--batch", "16", "--episodes", "10"],
        ["bench", "sim", "--targets", "128", "--batch", "1024", "--episodes", "78"],
        ["bench", "envs", "--targets", "1000", "--batch", "131"],
        ["bench", "solvers", "--sizes", "1000", "--count", "100"],
        ["bench", "policy", P, "--sizes", "1000", "--count", "100"],
    ]
    for argv in ok:
        assert main(argv) == 0, argv
    assert [c[0] for c in calls] == ["sim", "sim", "envs", "solvers", "policy"]


@pytest.mark.slow
def test_bench_solvers_prints_a_table(capsys):
    argv = ["bench", "solvers", "--sizes", "4", "--count", "1", "--time-limit", "0.05"]
    assert main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "solve time per instance, m = 2, 1 instances per n, 1 thread"
    assert out[1] == "| method | n = 4 |"
    assert {row.split(" | ")[0] for row in out[3:]} >= {"| random", "| nearest_neighbour"}


def test_bench_help_lists_the_subcommands_and_the_sizes(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    out = capsys.readouterr().out
    assert all(f"    {m} " in out for m in ("sim", "solvers", "policy", "envs", "training"))
    with pytest.raises(SystemExit):
        main(["bench", "sim", "--help"])
    assert "1..1000" in capsys.readouterr().out


# --------------------------------------------------------------------------- bench_training.py


def _script():
    spec = importlib.util.spec_from_file_location(
        "bench_training", REPO / "benchmarks/bench_training.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_training_script_extracts_a_revision(tmp_path):
    code = _script().code_at("HEAD", tmp_path)
    assert (code / "marl_harvest" / "train.py").is_file()


@pytest.mark.parametrize(
    "argv,says",
    [
        (["--against", "no-such-rev", "--scenarios", CUBE1], "--against no-such-rev: not a git "
         "revision of this checkout"),
        (["--against", "HEAD", "--scenarios", "missing.toml"], "missing.toml"),
    ],
)  # fmt: skip
def test_the_training_script_refuses_in_one_line(argv, says, capsys):
    assert _script().main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0], err
