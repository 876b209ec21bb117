"""The observation layout registry (marl_harvest/sim/features.py) against what the simulator
really emits, and the layout version that every policy file carries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_harvest import cli
from marl_harvest.errors import HarvestError
from marl_harvest.policies import HarvestPolicy, PolicyConfig, load_policy, save_policy
from marl_harvest.policies.decoding import plan_greedy
from marl_harvest.policies.model import ARM_IN
from marl_harvest.problem import write_instances
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.sim import features as feat

#: The margin's column in a decoder's context input (the last of the arm context).
ARM_IN_MARGIN = ARM_IN - 1

BACKENDS = ["torch", "numpy"]
SHAPES = [(1, 1, 0.0), (5, 1, 0.0), (7, 2, 0.0), (9, 3, 0.05), (12, 4, 0.0), (6, 5, 0.02)]
ROOT = Path(__file__).resolve().parents[1]


def episode(n: int, m: int, margin: float, backend: str, seed: int = 0):
    """(sim, insts) at every decision of 3 random legal episodes run as one batch."""
    insts = Scenario(targets=n, arms=m, margin=margin).generate(3, seed)
    sim = HarvestSim.from_instances(insts, backend=backend)
    rng = np.random.default_rng(seed)
    while not bool(sim.done.all()):
        yield sim, insts
        mask = np.asarray(sim.action_mask())
        a = [rng.choice(np.flatnonzero(r)) if r.any() else n for r in mask]
        sim.step(sim.ops.asarray(np.array(a), sim.ops.long))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,m,margin", SHAPES)
def test_registry_widths_match_what_the_simulator_emits(n, m, margin, backend):
    dim_o, dim_s = feat.observation_dim(n, m), feat.state_dim(n, m)
    at_o, at_s = feat.observation_slices(n, m), feat.state_slices(n, m)
    # The blocks tile the vectors, in the registry's order, with no gap.
    for at, blocks, dim in (
        (at_o, feat.OBSERVATION_BLOCKS, dim_o),
        (at_s, feat.STATE_BLOCKS, dim_s),
    ):
        assert list(at) == [name for name, _, _ in blocks]
        stops = [0] + [s.stop for s in at.values()]
        assert [s.start for s in at.values()] == stops[:-1] and stops[-1] == dim
    assert feat.arms_in_observation(dim_o, n) == m
    steps = 0
    for sim, _ in episode(n, m, margin, backend):
        obs, state = np.asarray(sim.observations()), np.asarray(sim.state())
        assert obs.shape == (3, m, dim_o) and state.shape == (3, dim_s)
        o, s = feat.split_observation(obs, n, m), feat.split_state(state, n, m)
        assert o["targets"].shape == (3, m, n, feat.TARGET_FEATURES)
        assert o["arms"].shape == (3, m, m, feat.ARM_FEATURES)
        assert o["me"].shape == (3, m, m) and o["now"].shape == (3, m, 1)
        assert s["arms"].shape == (3, m, feat.ARM_FEATURES) and s["now"].shape == (3, 1)
        assert s["waiting"].shape == s["actor"].shape == (3, m)
        steps += 1
    assert steps >= n


def test_arm_count_from_an_observation_width():
    for n in (1, 4, 50):
        for m in range(1, 9):
            assert feat.arms_in_observation(feat.observation_dim(n, m), n) == m
    with pytest.raises(ValueError, match="does not fit 4 targets"):
        feat.arms_in_observation(feat.observation_dim(4, 2) + 1, 4)
    with pytest.raises(ValueError, match="does not fit"):
        feat.arms_in_observation(3, 4)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n,m,margin", [(7, 2, 0.0), (9, 3, 0.05), (6, 5, 0.02)])
def test_named_slices_pick_the_right_values(n, m, margin, backend):
    seen_busy = seen_picked = False
    for sim, insts in episode(n, m, margin, backend, seed=4):
        np_ = sim.ops.numpy
        o = feat.split_observation(np.asarray(sim.observations()), n, m)
        s = feat.split_state(np.asarray(sim.state()), n, m)
        t, a = o["targets"], o["arms"]
        xyz = np.stack([i.targets for i in insts])
        np.testing.assert_array_equal(t[..., feat.TARGET_XYZ], np.repeat(xyz[:, None], m, 1))
        free, picking, picked = (np_(x) for x in sim.target_status())
        for idx, flag in ((feat.TARGET_FREE, free), (feat.TARGET_BEING_PICKED, picking),
                          (feat.TARGET_PICKED, picked)):  # fmt: skip
            np.testing.assert_array_equal(t[..., idx], np.repeat(flag[:, None], m, 1))
        busy, lo, hi = (np_(x) for x in sim.zones())
        now = np_(sim.now)
        every_arm = lambda x: np.repeat(x[:, None], m, 1)  # noqa: E731 (same row for every arm)
        np.testing.assert_array_equal(a[..., feat.ARM_XYZ], every_arm(np_(sim.pos)))
        np.testing.assert_array_equal(a[..., feat.ARM_ZONE_LOW], every_arm(lo))
        np.testing.assert_array_equal(a[..., feat.ARM_ZONE_HIGH], every_arm(hi))
        until = np.maximum(np_(sim.clock), now[:, None])
        np.testing.assert_array_equal(a[..., feat.ARM_BUSY_UNTIL], every_arm(until))
        np.testing.assert_array_equal(o["me"], np.broadcast_to(np.eye(m), (3, m, m)))
        np.testing.assert_array_equal(o["now"][..., 0], every_arm(now))
        # The state: the same targets and arms, then who waits, who acts, and the time.
        np.testing.assert_array_equal(s["targets"], t[:, 0])
        np.testing.assert_array_equal(s["arms"], a[:, 0])
        np.testing.assert_array_equal(s["waiting"], np_(sim.waiting))
        np.testing.assert_array_equal(s["actor"], np.eye(m)[np_(sim.actor)])
        np.testing.assert_array_equal(s["now"][:, 0], now)
        seen_busy |= bool(busy.any() & (lo < hi).any())
        seen_picked |= bool(picked.any())
    assert seen_busy and seen_picked  # the episodes reached the states the flags describe


def tiny_policy(**kw) -> HarvestPolicy:
    torch.manual_seed(0)
    cfg = {"embed_dim": 16, "hidden_dim": 16, "n_layers": 1, "n_heads": 2, "n_arms": 2}
    return HarvestPolicy(PolicyConfig(**(cfg | kw))).eval()


def rewrite(path: Path, **changes) -> None:
    """Change (value) or drop (None) top-level keys of a saved policy file."""
    blob = torch.load(path, weights_only=True)
    for k, v in changes.items():
        if v is None:
            blob.pop(k)
        else:
            blob[k] = v
    torch.save(blob, path)


def test_policy_files_record_the_layout_version(tmp_path):
    save_policy(tmp_path / "p.pt", tiny_policy())
    blob = torch.load(tmp_path / "p.pt", weights_only=True)
    assert blob["observation_layout"] == feat.OBSERVATION_LAYOUT_VERSION == 2
    assert load_policy(tmp_path / "p.pt").cfg == tiny_policy().cfg


@pytest.mark.parametrize("other", [feat.OBSERVATION_LAYOUT_VERSION + 1, 0, "2"])
def test_a_policy_of_another_layout_is_refused_in_one_line(tmp_path, other):
    path = tmp_path / "p.pt"
    save_policy(path, tiny_policy())
    rewrite(path, observation_layout=other)
    with pytest.raises(HarvestError) as e:
        load_policy(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    assert f"observation layout {other!r}" in msg
    assert f"this code has layout {feat.OBSERVATION_LAYOUT_VERSION}" in msg


def test_the_command_line_refuses_it_with_exit_2(tmp_path, capsys):
    path = tmp_path / "p.pt"
    save_policy(path, tiny_policy(n_arms=2))
    rewrite(path, observation_layout=feat.OBSERVATION_LAYOUT_VERSION + 1)
    insts = tmp_path / "i.json"
    write_instances(insts, Scenario(targets=5, arms=2).generate(1, 0))
    argv = ["solve", "--instances", str(insts), "--method", f"policy:{path}"]
    argv += ["--out", str(tmp_path / "plans.json")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "observation layout" in err[0]


def _as_layout_1(path):
    """Rewrite a layout-2 policy file as the layout-1 file it upgrades from: without the
    version key, and without the margin's column in each decoder's context weights."""
    from marl_harvest.policies.model import ARM_IN

    blob = torch.load(path, weights_only=True)
    del blob["observation_layout"]
    for k, v in blob["state_dict"].items():
        if k.endswith(".ctx.0.weight"):
            blob["state_dict"][k] = torch.cat([v[:, : ARM_IN - 1], v[:, ARM_IN:]], 1)
    torch.save(blob, path)


@pytest.mark.parametrize("formulation", ["multi", "single"])
def test_a_layout_1_file_is_refused_naming_the_upgrade(tmp_path, formulation):
    path = tmp_path / "old.pt"
    save_policy(path, tiny_policy(formulation=formulation))
    _as_layout_1(path)
    with pytest.raises(HarvestError) as e:
        load_policy(path)
    msg = str(e.value)
    assert "\n" not in msg and "before the margin feature" in msg
    assert f"marl-harvest upgrade-policy {path}" in msg


@pytest.mark.parametrize("formulation", ["multi", "single"])
def test_an_upgraded_policy_decides_as_its_layout_1_self(tmp_path, formulation, capsys):
    from marl_harvest.cli import main

    policy = tiny_policy(formulation=formulation)
    with torch.no_grad():  # the margin's weights at zero: what layout 1 could not see
        for dec in policy.decoders:
            dec.ctx[0].weight[:, ARM_IN_MARGIN] = 0.0
    path = tmp_path / "old.pt"
    save_policy(path, policy)
    _as_layout_1(path)
    (tmp_path / "old.json").write_text('{"file": "old.pt"}')
    (tmp_path / "old.md").write_text("# old\n")
    assert main(["upgrade-policy", str(path)]) == 0
    assert "observation layout 2" in capsys.readouterr().out
    back = load_policy(path)
    for margin in (0.0, 0.1):
        inst = Scenario(targets=8, arms=2, margin=margin).generate(1, 3)[0]
        assert plan_greedy(back, inst).to_json() == plan_greedy(policy, inst).to_json()
    assert "upgraded" in json.loads((tmp_path / "old.json").read_text())
    assert "**Upgraded**" in (tmp_path / "old.md").read_text()
    assert main(["upgrade-policy", str(path)]) == 0  # a second time: nothing to do
    assert "nothing to do" in capsys.readouterr().out


def test_shipped_policies_are_the_current_layout():
    for path in sorted((ROOT / "policies").glob("*.pt")):
        blob = torch.load(path, map_location="cpu", weights_only=True)
        assert blob.get("observation_layout", 1) == feat.OBSERVATION_LAYOUT_VERSION, path.name


#: Layout 2, spelled out: layout 1 (every policy file without a version) plus the margin.
LAYOUT_2 = {
    "TARGET_FIELDS": ("x", "y", "z", "free", "being_picked", "picked"),
    "TARGET_XYZ": slice(0, 3),
    "TARGET_FREE": 3,
    "TARGET_BEING_PICKED": 4,
    "TARGET_PICKED": 5,
    "TARGET_STATUS": slice(3, 6),
    "ARM_FIELDS": ("x", "y", "z", "zone_low", "zone_high", "busy_until"),
    "ARM_XYZ": slice(0, 3),
    "ARM_ZONE_LOW": 3,
    "ARM_ZONE_HIGH": 4,
    "ARM_BUSY_UNTIL": 5,
    "OBSERVATION_BLOCKS": (
        ("targets", "n", 6),
        ("arms", "m", 6),
        ("me", "m", 1),
        ("now", 1, 1),
        ("margin", 1, 1),
    ),
    "STATE_BLOCKS": (
        ("targets", "n", 6),
        ("arms", "m", 6),
        ("waiting", "m", 1),
        ("actor", "m", 1),
        ("now", 1, 1),
        ("margin", 1, 1),
    ),
}


@pytest.mark.skipif(feat.OBSERVATION_LAYOUT_VERSION != 2, reason="a later layout")
def test_layout_2_is_frozen():
    for name, value in LAYOUT_2.items():
        assert getattr(feat, name) == value, f"{name} changed: bump OBSERVATION_LAYOUT_VERSION"
    assert feat.observation_dim(10, 2) == 6 * 10 + 7 * 2 + 2
    assert feat.state_dim(10, 2) == 6 * 10 + 8 * 2 + 2
