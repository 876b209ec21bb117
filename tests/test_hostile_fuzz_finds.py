"""What the fuzzer's long run (2,000 cases) still found after the hardening pass, one row each:
a one-line error, exit 2, and the working folder unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import VECTORS

from marl_harvest.cli import main


def _metrics_cut(tmp: Path) -> list[str]:
    run = tmp / "run"
    run.mkdir()
    (run / "metrics.csv").write_text("update,wall_s,cpu_s,train_makespan,val_makespan\n1,0.5")
    return ["plot-training", str(run), "--out", str(tmp / "fig.png")]


def _metrics_no_column(tmp: Path) -> list[str]:
    run = tmp / "run"
    run.mkdir()
    (run / "metrics.csv").write_text(
        "update,wall_s,cpu_s,tr@in_makespan,val_makespan\n1,0.5,0.4,7,\n"
    )
    return ["plot-training", str(run), "--out", str(tmp / "fig.png")]


def _summary_nested(tmp: Path) -> list[str]:
    run = tmp / "run"
    run.mkdir()
    (run / "best.pt").write_bytes(b"")
    summary = {"config": {"formulation": "multi", "seed": 0, "val_size": 2, "val_seed": 1},
               "updates": 1, "episodes": 4, "wall_s": [[1.0]], "best_val_makespan": 7.0,
               "git_commit": "x"}  # fmt: skip
    (run / "summary.json").write_text(json.dumps(summary))
    return ["publish", str(run), "--name", "p", "--out-dir", str(tmp / "pol")]


ROWS = {
    "plot-training: metrics.csv cut short": (_metrics_cut, "metrics.csv"),
    "plot-training: metrics.csv without a column": (_metrics_no_column, "metrics.csv"),
    "publish: a summary number that is a list": (_summary_nested, "'wall_s'"),
    "train --threads too many": (
        lambda t: ["train", "--threads", "1" + "0" * 29, "--updates", "1", "--out", str(t / "o")],
        "--threads",
    ),
    "solve --budget-evals beyond the limit": (
        lambda t: [
            "solve",
            "--instances",
            str(VECTORS / "n6_m2_instances.json"),
            "--method",
            "nearest_neighbour",
            "--budget-evals",
            str(2**63 - 1),
            "--out",
            str(t / "p.json"),
        ],
        "--budget-evals",
    ),  # fmt: skip
    "calibrate --moves beyond the limit": (
        lambda t: ["calibrate", "--moves", str(10**15), "--out", str(t / "c.toml")],
        "--moves",
    ),
}


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("row", list(ROWS))
def test_what_the_long_fuzz_run_found_is_one_line_exit_2(row, tmp_path, capsys):
    make, says = ROWS[row]
    argv = make(tmp_path)
    before = _tree(tmp_path)
    try:
        code = main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert err and "Traceback" not in "\n".join(err) and len(err) <= 2, err
    assert says in err[-1], err
    assert _tree(tmp_path) == before
