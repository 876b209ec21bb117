"""What the fuzzer's long runs (2,000 cases of seed 0; 1,500 of seed 11) still found after the
hardening pass, one row each:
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


def _pool_of_two_shapes(tmp: Path) -> list[str]:
    doc = json.loads((VECTORS / "n6_m2_instances.json").read_text())
    doc["instances"] = doc["instances"][:2]
    del doc["instances"][1]["targets"][5]  # seed 11 case 461: a folder was left behind
    (tmp / "inst.json").write_text(json.dumps(doc))
    return ["train", "--instances", str(tmp / "inst.json"), "--updates", "1", "--out",
            str(tmp / "out")]  # fmt: skip


def _a_log_of_a_day(tmp: Path) -> list[str]:
    text = (Path(__file__).parents[1] / "scenarios" / "cube10_3arm.toml").read_text()
    (tmp / "s.toml").write_text(text.replace("grasp_time = 1.0", "grasp_time = 100000.0"))
    return [
        "simulate",
        "--scenario",
        str(tmp / "s.toml"),
        "--method",
        "nearest_neighbour",
        "--log",
        str(tmp / "l.mcap"),
    ]  # fmt: skip (seed 11 case 341: 528 MB in 95 s)


def _plot_over_a_hard_link(tmp: Path) -> list[str]:
    run = tmp / "run"
    run.mkdir()
    (run / "metrics.csv").write_text(
        "update,wall_s,cpu_s,train_makespan,val_makespan\n1,0.5,0.4,7,\n"
    )
    (run / "summary.json").write_text("{}")
    (tmp / "fig.png").hardlink_to(run / "summary.json")  # seed 11 case 1265
    return ["plot-training", str(run), "--out", str(tmp / "fig.png")]


ROWS = {
    "train --instances of two shapes": (_pool_of_two_shapes, "instance 1 has 2 arms and 5"),
    "simulate --log of a 400,000 s episode": (_a_log_of_a_day, "a log holds at most 3600 s"),
    "plot-training over a hard link to summary.json": (
        _plot_over_a_hard_link,
        "output is the input",
    ),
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
