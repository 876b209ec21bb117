"""Policies that see the margin (``train --mix-margins``), and plans on the calibrated model:
the calibrated twin of a scenario, and ``run``/``physics-compare`` planning on it."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import SCENARIOS_DIR
from test_hostile import run_cli

from marl_harvest import data
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, default_homes
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.train import TrainConfig, margin_range, spread_margins, with_margins


@pytest.mark.parametrize("text,want", [("", None), ("0-0.15", (0.0, 0.15)), ("0.06", (0.06, 0.06))])
def test_margin_ranges_parse(text, want):
    assert margin_range(text) == want


@pytest.mark.parametrize("text", ["0.2-0.1", "-1-0", "nan-0.1", "a-b", "0-2", "0-0.1-0.2"])
def test_bad_margin_ranges_are_one_line_exit_2(text, tmp_path, capsys):
    code, err = run_cli(["train", f"--mix-margins={text}", "--updates", "1",
                         "--out", str(tmp_path / "r")], tmp_path, capsys, False)  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--mix-margins" in err, err
    assert not (tmp_path / "r").exists()


def test_a_margin_too_large_for_the_homes_names_the_flag(tmp_path, capsys):
    argv = ["train", "--scenario", str(SCENARIOS_DIR / "cube20_4arm.toml"), "--mix-margins",
            "0-0.3", "--updates", "1", "--out", str(tmp_path / "r")]  # fmt: skip
    code, err = run_cli(argv, tmp_path, capsys, False)
    assert code == 2 and "--mix-margins: key 'homes'" in err, err


def test_the_validation_set_spreads_over_the_margins():
    vs = Scenario(targets=5, arms=2).generate(5, 0)
    cfg = TrainConfig(mix_margins="0-0.1")
    assert [i.margin for i in spread_margins(cfg, vs)] == pytest.approx(
        [0, 0.025, 0.05, 0.075, 0.1]
    )
    assert spread_margins(TrainConfig(), vs) is vs
    with pytest.raises(HarvestError, match="--mix-margins"):
        with_margins([Instance(default_homes(2), np.zeros((1, 3)))], [0.6])


def test_a_tiny_run_trains_over_margins(tmp_path, capsys):
    argv = ["train", "--updates", "2", "--sample-size", "8", "--pomo", "2", "--val-size", "3",
            "--val-every", "1", "--embed-dim", "8", "--hidden-dim", "8", "--n-layers", "1",
            "--threads", "1", "--mix-margins", "0-0.15", "--out", str(tmp_path / "r")]  # fmt: skip
    code, err = run_cli(argv, tmp_path, capsys, False)
    assert code == 0, err
    assert (tmp_path / "r" / "best.pt").is_file()


def test_every_shipped_scenario_finds_its_calibrated_twin():
    for path in data.shipped_scenarios():
        twin = data.calibrated_beside(path)
        if path.stem.endswith("_calibrated"):
            assert twin == path
        elif twin is not None:
            assert twin.stem == f"{path.stem}_calibrated"
            cal, raw = load_scenario(twin), load_scenario(path)
            assert cal.arms == raw.arms and cal.targets == raw.targets and cal.margin > 0
    assert data.calibrated_beside(SCENARIOS_DIR / "tree_4arm.toml").name == (
        "tree_4arm_calibrated.toml"
    )
    assert data.calibrated_beside(SCENARIOS_DIR / "cube20_2arm.toml") is None


@pytest.mark.parametrize(
    "setup,says",
    [
        (lambda t: ["missing.pt"], "policy file not found"),
        (lambda t: [str(_write(t / "x.pt", b"x"))], "nothing in it was run"),
        (lambda t: [str(_copy_policy(t)), "--out", str(_link(t))], "is a symbolic link"),
        (lambda t: [str(_copy_policy(t)), "--out", str(_folder(t))], "is a directory"),
    ],
)
def test_upgrade_policy_refuses_bad_files_in_one_line(setup, says, tmp_path, capsys):
    argv = ["upgrade-policy", *setup(tmp_path)]
    code, err = run_cli(argv, tmp_path, capsys, False)
    assert code == 2 and len(err.strip().splitlines()) == 1 and says in err, err


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def _copy_policy(tmp):
    return _write(
        tmp / "p.pt", (SCENARIOS_DIR.parent / "policies" / "cube10_2arm_multi.pt").read_bytes()
    )


def _link(tmp):
    (tmp / "l.pt").symlink_to(tmp / "elsewhere.pt")
    return tmp / "l.pt"


def _folder(tmp):
    (tmp / "d.pt").mkdir()
    return tmp / "d.pt"
