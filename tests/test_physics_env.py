"""harvest_v0 with backend="pybullet": the same environment, with PyBullet keeping the time."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from helpers import SCENARIOS_DIR
from pettingzoo.test import api_test

from marl_harvest import harvest_v0
from marl_harvest.backends.control import RouteFollower, RuleController, run_episode
from marl_harvest.backends.pybullet import PhysicsEpisode
from marl_harvest.physics.world import PhysicsConfig
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.solvers import get_solver

SMALL = Scenario(name="cube6_2arm", arms=2, targets=6)
TREE = load_scenario(SCENARIOS_DIR / "tree_2arm.toml")


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def test_pybullet_backend_passes_the_pettingzoo_api_test():
    env = harvest_v0.env(scenario=SMALL, backend="pybullet")
    api_test(env, num_cycles=60)
    env.close()


def test_same_spaces_observations_and_state_as_the_analytic_backend():
    a = harvest_v0.env(scenario=SMALL)
    p = harvest_v0.env(scenario=SMALL, backend="pybullet", render_mode="rgb_array")
    a.reset(seed=3)
    p.reset(seed=3)
    assert a.possible_agents == p.possible_agents
    # The same, except the margin the rules apply: PyBullet's safety margin (docs/physics.md).
    rule = float(PhysicsConfig().rule_margin)
    for agent in a.possible_agents:
        assert a.observation_space(agent) == p.observation_space(agent)
        oa, op = a.observe(agent)["observation"], p.observe(agent)["observation"]
        np.testing.assert_array_equal(oa[:-1], op[:-1])
        assert (oa[-1], op[-1]) == (0.0, np.float32(rule))
        np.testing.assert_array_equal(
            a.observe(agent)["action_mask"], p.observe(agent)["action_mask"]
        )
    np.testing.assert_array_equal(a.state()[:-1], p.state()[:-1])
    assert a.state()[-1] == 0.0 and p.state()[-1] == np.float32(rule)
    img = p.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.std() > 0
    p.close()


def _episode(inst, method: str, scenario=TREE) -> PhysicsEpisode:
    ep = PhysicsEpisode(scenario)
    ep.reset(instance=inst)
    if method == "nearest_neighbour":
        controller = RuleController(get_solver(method), seed=0)
    else:
        controller = RouteFollower(get_solver(method).solve([inst])[0])
    run_episode(ep, controller)
    return ep


def test_nearest_neighbour_picks_every_apple_of_a_tree_in_physics():
    inst = TREE.generate(1, 5)[0]
    ep = _episode(inst, "nearest_neighbour")
    assert ep.done and not ep.truncated
    plan = ep.plan()
    assert sorted(p.target for r in plan.routes for p in r) == list(range(inst.n_targets))
    ok = [mv for mv in ep.record.moves if not mv.failed]
    assert sorted(mv.target for mv in ok) == list(range(inst.n_targets))
    # The makespan is the physics' last end, and the returns add up to it.
    assert float(ep.sim.makespan[0]) == pytest.approx(max(mv.end for mv in ep.record.moves))
    # Physical moves are not the analytic d / v + g, but of the same order.
    analytic = get_solver("nearest_neighbour").solve([inst])[0].makespan
    assert 0.9 < float(ep.sim.makespan[0]) / analytic < 1.3


@pytest.mark.slow
def test_seeded_physics_episodes_repeat_exactly():
    inst = TREE.generate(1, 2)[0]
    a, b = _episode(inst, "nearest_neighbour"), _episode(inst, "nearest_neighbour")
    assert a.sim.decisions(0) == b.sim.decisions(0)
    assert [(m.arm, m.target, m.start, m.end, m.failed) for m in a.record.moves] == [
        (m.arm, m.target, m.start, m.end, m.failed) for m in b.record.moves
    ]


def test_aec_env_plays_a_full_physics_episode_with_team_rewards():
    env = harvest_v0.env(scenario=SMALL, backend="pybullet")
    env.reset(seed=1)
    total = 0.0
    rng = np.random.default_rng(0)
    for agent in env.agent_iter():
        obs, r, term, trunc, info = env.last()
        total += r if agent == "arm_0" else 0.0
        if term or trunc:
            env.step(None)
            continue
        legal = np.flatnonzero(obs["action_mask"])
        env.step(int(legal[rng.integers(legal.size)]))
    ms = env.unwrapped.simulator.makespan[0]
    assert total == pytest.approx(-float(ms), abs=1e-9)
    plan = env.unwrapped.plan()
    assert sum(len(r) for r in plan.routes) == SMALL.targets
    env.close()


def test_single_policy_env_runs_on_pybullet():
    import gymnasium as gym

    env = gym.make("marl_harvest/Harvest-v0", scenario=SMALL, backend="pybullet").unwrapped
    obs, _ = env.reset(seed=0)
    done, steps = False, 0
    while not done:
        legal = np.flatnonzero(obs["action_mask"])
        obs, r, term, trunc, info = env.step(int(legal[0]))
        done, steps = term or trunc, steps + 1
    assert term and steps >= SMALL.targets
    env.close()


def test_a_stall_under_the_safety_margin_is_broken_by_a_physical_yield():
    # The only apple lies 5 cm from both arms' heights: under the 6 cm safety margin nobody
    # can take it as they stand. The rules' yield (docs/rules.md §5) slides one rail out of
    # the way in PyBullet, and the margin is never relaxed.
    from marl_harvest.problem import Instance

    homes = np.array([[0.5, 0.0, 0.5], [0.5, 0.0, 0.6]])
    inst = Instance(homes, np.array([[0.7, 0.3, 0.55]]))
    ep = PhysicsEpisode(Scenario(name="tight", arms=2, targets=1, homes=homes))
    ep.reset(instance=inst)
    assert np.isfinite(np.asarray(ep.sim.yields())).any()
    run_episode(ep, RuleController(get_solver("nearest_neighbour")))
    assert ep.done and not ep.truncated and ep.record.relaxed == 0
    assert float(ep.sim.margin[0]) == 0.06 and ep.record.collisions == 0
    slid = [mv for mv in ep.record.moves if mv.target == -1]
    assert len(slid) == 1 and not slid[0].failed and slid[0].reason == "yielded"
    assert any(ep.sim.plans()[0].yields)
