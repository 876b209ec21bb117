"""Every policy shipped in policies/: it loads, plans validly on its scenario, and its model card
tells the truth about it (formulation, scenario, the training command that made it)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from marl_harvest.policies import load_policy
from marl_harvest.problem import validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "policies").glob("*.pt"))


def test_policies_are_shipped():
    names = {p.stem for p in SHIPPED}
    assert {"cube10_2arm_multi", "cube10_2arm_single", "cube10_1arm_multi"} <= names


@pytest.mark.slow
@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_policy_loads_plans_validly_and_matches_its_card(path):
    blob = torch.load(path, map_location="cpu", weights_only=True)  # plain weights and config
    assert set(blob) >= {"config", "state_dict"}
    # Small files (they ship in the wheel); one that keeps its pointer critic (its own encoder,
    # so training can go on under either baseline) is about twice an actor-only file.
    own_critic_encoder = any(k.startswith("critic.encoder.") for k in blob["state_dict"])
    assert path.stat().st_size < (8 if own_critic_encoder else 5) * 2**20
    card = json.loads(path.with_suffix(".json").read_text())
    assert path.with_suffix(".md").exists()
    assert card["file"] == path.name
    policy = load_policy(path)
    cfg = policy.cfg
    assert card["formulation"] == cfg.formulation == blob["config"]["formulation"]
    scenario = load_scenario(ROOT / card["scenario"])
    cmd = card["training_command"]
    assert cmd.startswith("marl-harvest train ") and f"--scenario {card['scenario']}" in cmd
    assert ("--formulation single" in cmd) == (cfg.formulation == "single")
    assert ("--share-decoders" in cmd) == cfg.share_decoders
    if not cfg.share_decoders and cfg.formulation == "multi":
        assert cfg.n_arms == scenario.arms
    assert card["updates"] > 0 and card["wall_time_s"] > 0
    # The commit the run started from; "+dirty": the working tree had uncommitted changes then.
    assert re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", card["git_commit"])
    assert card["wall_time_s"] <= 46 * 60  # the budget: about 45 minutes per run
    # Plans on a few fresh instances of its own scenario are valid.
    instances = scenario.generate(4, 123)
    plans = get_solver(f"policy:{path}").solve(instances, seed=0)
    assert all(validate(i, p) == [] for i, p in zip(instances, plans, strict=True))
    test = card["test_set"]["policy_greedy"]
    assert test["all_valid"] is True and test["mean"] > 0
