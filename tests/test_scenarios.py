"""Scenario files: shipped ones load; bad ones are rejected naming file, key and what is allowed."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import SCENARIOS_DIR

from marl_harvest.problem import default_homes
from marl_harvest.scenario import Scenario, ScenarioError, load_scenario

SHIPPED = sorted(SCENARIOS_DIR.glob("*.toml"))


def test_required_scenarios_are_shipped():
    names = {p.stem for p in SHIPPED}
    assert {"cube10_2arm", "cube10_1arm", "cube20_2arm", "cube20_1arm", "tree_2arm"} <= names


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_scenarios_generate_valid_instances(path):
    sc = load_scenario(path)
    assert sc.name == path.stem
    insts = sc.generate(3, seed=0)
    assert all(i.n_arms == sc.arms and i.n_targets == sc.targets for i in insts)


def test_cube_defaults_follow_the_spec():
    sc = load_scenario(SCENARIOS_DIR / "cube10_2arm.toml")
    assert (sc.arms, sc.targets, sc.velocity, sc.grasp_time, sc.margin) == (2, 10, 1.0, 1.0, 0.0)
    np.testing.assert_array_equal(sc.homes, default_homes(2))
    t = np.concatenate([i.targets for i in sc.generate(50, seed=1)])
    assert t.min() >= 0 and t.max() <= 1


def test_tree_scenario_carries_the_skeleton():
    inst = load_scenario(SCENARIOS_DIR / "tree_2arm.toml").generate(1, seed=0)[0]
    assert inst.n_targets == 30 and inst.skeleton.shape[1:] == (2, 3)


def test_generation_is_reproducible_and_prefix_stable():
    sc = Scenario()
    a, b = sc.generate(10, seed=3), sc.generate(100, seed=3)
    assert all(np.array_equal(x.targets, y.targets) for x, y in zip(a, b[:10], strict=False))
    assert not np.array_equal(sc.generate(1, seed=4)[0].targets, a[0].targets)


BAD = [
    ("colour = 'red'", "colour", "unknown key"),
    ("arms = 'two'", "arms", "expected an integer >= 1"),
    ("arms = 0", "arms", "must be an integer >= 1"),
    ("targets = 0", "targets", "must be an integer >= 1"),
    ("targets = 2.5", "targets", "expected an integer"),
    ("velocity = -1.0", "velocity", "must be a number > 0"),
    ("velocity = 0", "velocity", "must be a number > 0"),
    ("grasp_time = -0.5", "grasp_time", "must be a number >= 0"),
    ("margin = true", "margin", "expected a number >= 0"),
    ("homes = [[0.5, 0.0, 0.75], [0.5, 0.0, 0.25]]", "homes", "strictly increasing"),
    ("homes = [[0.5, 0.0, 0.75]]", "homes", "list of 2 points"),
    ("homes = [[0.5, 0.0], [0.5, 0.0, 0.25]]", "homes[0]", "3 numbers"),
    ("margin = 0.6", "homes", "more than margin"),
    ("[distribution]\nkind = 'gauss'", "distribution.kind", "one of ['apple_tree', 'uniform']"),
    ("[distribution]\nkind = 'uniform'\nradius = 1", "distribution.radius", "unknown key"),
    ("[distribution]\nlow = [1, 1, 1]\nhigh = [0, 0, 0]", "distribution.high", ">= low"),
]


@pytest.mark.parametrize("line,key,allowed", BAD, ids=[b[1] + ":" + b[0][:20] for b in BAD])
def test_bad_scenarios_name_file_key_and_what_is_allowed(tmp_path, line, key, allowed):
    path = tmp_path / "bad.toml"
    path.write_text(f"arms = 2\n{line}\n" if not line.startswith("arms") else f"{line}\n")
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert str(path) in msg and f"key '{key}'" in msg and allowed in msg, msg


def test_unreadable_scenarios(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "nope.toml")
    (tmp_path / "x.toml").write_text("arms = [")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(tmp_path / "x.toml")
