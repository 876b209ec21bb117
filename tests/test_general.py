"""One policy for any rail: training on a mix of arm and target counts, the relative arm
context, the warm start from an arm-id decoder, the shipped general policy, and the training
benchmark that measured the speed-up."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from marl_harvest.cli import main
from marl_harvest.commands.bench import bench_training
from marl_harvest.policies import HarvestPolicy, PolicyConfig, load_policy, save_policy
from marl_harvest.policies.decoding import solve
from marl_harvest.policies.model import ARM_IN, RAIL_IN, widen_to_relative
from marl_harvest.problem import validate
from marl_harvest.scenario import Scenario
from marl_harvest.train import TrainConfig, train, validation_grid

ROOT = Path(__file__).resolve().parents[1]
GENERAL = ROOT / "policies" / "general_multi.pt"
TINY = {"embed_dim": 16, "hidden_dim": 16, "n_layers": 1}


def _mixed(tmp_path: Path, name: str, **kw) -> TrainConfig:
    base = {"updates": 3, "sample_size": 16, "pomo": 4, "val_every": 3, "val_size": 3,
            "share_decoders": True, "arm_context": "relative", "critic": "pooled",
            "mix_arms": "1-3", "mix_targets": "4-8", "threads": 1, **TINY}  # fmt: skip
    return TrainConfig(**(base | kw | {"out": str(tmp_path / name)}))


def test_the_validation_grid_covers_every_arm_count_at_three_sizes():
    cfg = TrainConfig(mix_arms="1-4", mix_targets="10-50", share_decoders=True)
    grid = validation_grid(cfg, Scenario(name="cube20_2arm", arms=2, targets=20))
    assert [(s.arms, s.targets) for s in grid] == [
        (m, n) for m in range(1, 5) for n in (10, 30, 50)
    ]
    assert grid[0].name == "cube10_1arm"
    # Homes are the default ones of each arm count.
    assert grid[-1].homes.tolist() == Scenario(arms=4).homes.tolist()


@pytest.mark.slow
def test_a_mixed_run_validates_on_the_grid_as_a_ratio_and_resumes_exactly(tmp_path):
    summary = train(_mixed(tmp_path, "a"))
    rows = list(csv.DictReader(open(tmp_path / "a" / "metrics.csv")))
    ratio = float(rows[-1]["val_makespan"])
    assert 0.5 < ratio < 2.0 and summary["best_val_makespan"] == pytest.approx(ratio)
    png = tmp_path / "curve.png"
    assert main(["plot-training", str(tmp_path / "a"), "--ratio", "--out", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    # Resuming continues the same draws of sizes and instances: two runs of 2 + 1 updates and
    # one of 3 end with the same weights.
    train(_mixed(tmp_path, "b", updates=2, val_every=1))
    train(_mixed(tmp_path, "b", updates=3, val_every=1, resume=str(tmp_path / "b")))
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_different_sizes_are_drawn_per_update(tmp_path):
    # The train makespans of a 1-arm, 4-target update and a 3-arm, 8-target one differ a lot;
    # over 8 updates the spread of the per-update means shows the sizes change.
    train(_mixed(tmp_path, "c", updates=8, val_every=8))
    ms = [float(r["train_makespan"]) for r in csv.DictReader(open(tmp_path / "c" / "metrics.csv"))]
    assert max(ms) > 1.5 * min(ms), ms


def test_init_from_an_arm_id_decoder_warm_starts_a_relative_one(tmp_path):
    torch.manual_seed(0)
    src = HarvestPolicy(PolicyConfig(share_decoders=True, n_arms=2, critic="pooled", **TINY))
    save_policy(tmp_path / "src.pt", src)
    widened = widen_to_relative(src.state_dict(), 2)
    w = widened["decoders.0.ctx.0.weight"]
    assert w.shape[1] == src.state_dict()["decoders.0.ctx.0.weight"].shape[1] + RAIL_IN
    assert torch.count_nonzero(w[:, ARM_IN : ARM_IN + RAIL_IN]) == 0
    assert not any("arm_id" in k for k in widened)
    ids, roles = src.state_dict()["decoders.0.arm_id.weight"], widened["decoders.0.role.weight"]
    # two arms: bottom is arm 0, top arm 1 (alone starts as arm 0, between as their mean)
    assert torch.equal(roles[2], ids[0]) and torch.equal(roles[1], ids[1])
    train(_mixed(tmp_path, "w", updates=1, lr=0.0, init=str(tmp_path / "src.pt")))
    got = torch.load(tmp_path / "w" / "last.pt", weights_only=False)["model"]
    for k, v in widened.items():
        assert torch.equal(got[k], v), k  # lr 0: exactly the widened weights


@pytest.mark.slow
def test_the_shipped_general_policy_plans_valid_routes_for_one_to_six_arms():
    policy = load_policy(GENERAL)
    assert policy.cfg.arm_context == "relative" and policy.cfg.share_decoders
    for m in range(1, 7):
        for n in (10, 30) if m > 4 else (20,):
            insts = Scenario(arms=m, targets=n).generate(2, seed=100 + m)
            plans = solve(policy, insts)
            assert all(validate(i, p) == [] for i, p in zip(insts, plans, strict=True)), (m, n)
    insts = Scenario(arms=2, targets=100).generate(1, seed=5)  # 100 targets, never trained on
    assert validate(insts[0], solve(policy, insts)[0]) == []


def test_the_general_policy_card_lists_its_grid():
    card = json.loads(GENERAL.with_suffix(".json").read_text())
    assert "--mix-arms 1-6 --mix-targets 10-100" in card["training_command"]  # issue 28's mix
    assert {(g["arms"], g["targets"]) for g in card["test_grid"]} >= {(1, 10), (6, 100)}
    # the card says where it started: stage 1 (the command), or, fine-tuned over margins, the
    # previous general policy (copied beside the run, the note names it)
    started = card["training_command"].split("--init ")[1].split()[0]
    assert started == "policies/general_multi_stage1.pt" or (
        started.startswith("logs/train/") and "previous general_multi.pt" in card["note"]
    )
    assert (ROOT / "policies" / "general_multi_stage1.pt").is_file()


@pytest.mark.slow
def test_the_training_benchmark_runs():
    """The comparison with a git revision is benchmarks/bench_training.py (tests/test_bench.py)."""
    table = bench_training(("scenarios/cube10_1arm.toml",), updates=1, sample_size=64)
    assert table.splitlines()[0] == "| scenario | episodes / s | s / update |"
    assert table.splitlines()[2].startswith("| cube10_1arm | ")
