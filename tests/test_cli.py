"""Tiny end-to-end runs of every command, through the installed console script's entry point."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from helpers import SCENARIOS_DIR, VECTORS

from marl_harvest.cli import main
from marl_harvest.problem import read_instances, read_plans, validate


def test_generate_writes_a_spec_instances_file(tmp_path, capsys):
    out = tmp_path / "i.json"
    args = ["generate", "--scenario", str(SCENARIOS_DIR / "cube10_2arm.toml")]
    assert main([*args, "--count", "100", "--seed", "0", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["format"] == "marl-harvest/instances@1" and len(doc["instances"]) == 100
    assert "wrote 100 instances" in capsys.readouterr().out
    out2 = tmp_path / "j.json"
    main([*args, "--count", "100", "--seed", "0", "--out", str(out2)])
    assert out.read_bytes() == out2.read_bytes()  # same seed, same file


@pytest.mark.parametrize("method", ["random", "nearest_neighbour"])
def test_solve_then_validate(tmp_path, method):
    plans = tmp_path / "p.json"
    inst = VECTORS / "n8_m2_instances.json"
    assert main(["solve", "--instances", str(inst), "--method", method, "--out", str(plans)]) == 0
    name, ps = read_plans(plans)
    assert name == method
    assert all(validate(i, p) == [] for i, p in zip(read_instances(inst), ps, strict=True))
    assert main(["validate", "--instances", str(inst), "--plans", str(plans)]) == 0


def test_validate_reports_invalid_plans_with_exit_1(tmp_path, capsys):
    data = json.loads((VECTORS / "n6_m2_invalid_plans.json").read_text())
    entry = next(e for e in data["plans"] if e["breaks"] == "collision")
    insts = json.loads((VECTORS / "n6_m2_instances.json").read_text())
    one = tmp_path / "i.json"
    one.write_text(json.dumps(insts | {"instances": [insts["instances"][entry["instance_index"]]]}))
    plans = tmp_path / "p.json"
    plans.write_text(json.dumps({"format": "marl-harvest/plans@1", "plans": [entry["plan"]]}))
    assert main(["validate", "--instances", str(one), "--plans", str(plans)]) == 1
    out = capsys.readouterr().out
    assert "plan 0: collision: arms 0 and 1" in out and "0/1 valid" in out


@pytest.mark.parametrize(
    "argv,message",
    [
        (["generate", "--scenario", "missing.toml", "--count", "1", "--out", "x"], "missing.toml"),
        (["solve", "--instances", "nope.json", "--method", "random", "--out", "x"], "nope.json"),
        (["generate", "--scenario", str(SCENARIOS_DIR / "cube10_2arm.toml"), "--count", "0",
          "--out", "x"], "--count"),
    ],
)  # fmt: skip
def test_bad_input_exits_2_with_a_message(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "error:" in err and message in err


def test_bad_instance_file_exits_2_naming_instance_and_key(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    doc = {
        "format": "marl-harvest/instances@1",
        "instances": [
            {"homes": [[0, 0, 0.5]], "targets": [[0, 0, 0]], "velocity": -1, "grasp_time": 1}
        ],
    }
    bad.write_text(json.dumps(doc))  # fmt: skip
    out = tmp_path / "p.json"
    assert main(["solve", "--instances", str(bad), "--method", "random", "--out", str(out)]) == 2
    assert "instance 0: key 'velocity'" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_run_is_the_main_job(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    argv = ["run", "--samples", "2", "--time-limit", "0.2", "--out-dir", str(tmp_path)]
    assert main([*argv, "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert "planning on the calibrated model" in out  # what PyBullet executes (the issue)
    assert "tree_2arm_calibrated, seed 0: 30 apples, 2 arms" in out and "margin 0.0721 m" in out
    assert " x analytic), 0 collisions" in out
    assert "| nearest_neighbour |" in out and "| ortools |" in out and "arm_1:" in out
    assert "arms are" in out and "PyBullet: makespan" in out and str(log) in out
    _, plans = read_plans(tmp_path / "plan.json")
    from marl_harvest.logging.replay import check_log, read_log

    assert check_log(read_log(log)) == []
    assert len(plans) == 1 and sum(len(r) for r in plans[0].routes) == 30


@pytest.mark.slow
def test_run_picks_the_shipped_policy_of_its_scenario(tmp_path, capsys):
    argv = ["run", "--samples", "1", "--time-limit", "0.1", "--out-dir", str(tmp_path)]
    argv += ["--backend", "analytic", "--log", str(tmp_path / "r.mcap")]
    assert main([*argv, "--scenario", str(SCENARIOS_DIR / "cube10_3arm.toml")]) == 0
    out = capsys.readouterr().out
    assert "cube10_3arm_multi.pt" in out and "3 arms" in out
    assert (tmp_path / "r.layout.json").is_file()
    one = tmp_path / "one.toml"  # a scenario no policy is shipped for
    text = (SCENARIOS_DIR / "cube10_3arm.toml").read_text()
    one.write_text(text.replace('name = "cube10_3arm"', 'name = "mine"'))
    assert main([*argv, "--scenario", str(one)]) == 0
    out = capsys.readouterr().out
    assert "no policy is shipped for mine" in out and "nearest_neighbour+ls" in out


def test_bench_prints_figures(capsys):
    assert main(["bench", "--batch", "16", "--targets", "5", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "simulator  B=16" in out and "with rule" in out and "AEC env" in out


@pytest.mark.slow
def test_console_script_and_module_run(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "marl_harvest.cli", "validate", "--instances", "x", "--plans", "y"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert r.returncode == 2 and "x: file not found" in r.stderr
