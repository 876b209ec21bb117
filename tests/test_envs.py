"""The PettingZoo (AEC, parallel) and Gymnasium environments: library checkers and parity."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import SCENARIOS_DIR, instances, random_legal
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import api_test, parallel_api_test, seed_test

import marl_harvest  # noqa: F401  (registers marl_harvest/Harvest-v0)
from marl_harvest import harvest_v0
from marl_harvest.envs.single_policy import HarvestSingleEnv
from marl_harvest.errors import HarvestError
from marl_harvest.problem import validate
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.sim import HarvestSim

SCENARIOS = [None] + [
    SCENARIOS_DIR / f for f in ("cube10_3arm.toml", "tree_2arm.toml", "cube10_1arm.toml")
]


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checkers warn about dict observations / inf bounds
        yield


# ---------------------------------------------------------------- the libraries' own checkers


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_pettingzoo_api_test(scenario):
    api_test(harvest_v0.env(scenario=scenario), num_cycles=300)


@pytest.mark.parametrize("scenario", SCENARIOS[:2])
def test_pettingzoo_parallel_api_test(scenario):
    parallel_api_test(harvest_v0.parallel_env(scenario=scenario), num_cycles=300)


def test_pettingzoo_seed_test():
    seed_test(harvest_v0.env, num_cycles=200)


def test_parallel_env_is_deterministic_under_a_seed():
    # PettingZoo's parallel_seed_test steps unmasked random actions, which this env rejects;
    # this is the same check with masked actions.
    runs = []
    for _ in range(2):
        par = harvest_v0.parallel_env()
        obs, _ = par.reset(seed=42)
        rng = np.random.default_rng(7)
        trace = []
        while par.agents:
            actions = {a: random_legal(o["action_mask"], rng) for a, o in obs.items()}
            obs, rewards, *_ = par.step(actions)
            trace.append((actions, rewards, {a: o["observation"].copy() for a, o in obs.items()}))
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    for (a1, r1, o1), (a2, r2, o2) in zip(*runs, strict=True):
        assert a1 == a2 and r1 == r2
        assert all(np.array_equal(o1[k], o2[k]) for k in o1)


@pytest.mark.slow
def test_gymnasium_check_env():
    check_env(gym.make("marl_harvest/Harvest-v0", illegal_action="noop").unwrapped)
    check_env(HarvestSingleEnv(scenario=SCENARIOS_DIR / "cube10_3arm.toml", illegal_action="noop"))


@pytest.mark.parametrize("max_cycles", [1, 4, 7])
def test_max_cycles_truncates_every_arm_at_once(max_cycles):
    env = harvest_v0.env(max_cycles=max_cycles)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    decisions = 0
    for _agent in env.agent_iter():
        obs, _, term, trunc, _ = env.last()
        if term or trunc:
            assert not term and all(env.truncations[a] for a in env.agents)
            env.step(None)
            continue
        env.step(random_legal(obs["action_mask"], rng))
        decisions += 1
    assert decisions == max_cycles
    par = harvest_v0.parallel_env(max_cycles=max_cycles)
    obs, _ = par.reset(seed=0)
    for i in range(max_cycles):
        actions = {a: random_legal(o["action_mask"], rng) for a, o in obs.items()}
        obs, _, term, trunc, _ = par.step(actions)
        assert all(trunc.values()) == (i == max_cycles - 1) and not any(term.values())
    assert par.agents == []


# ---------------------------------------------------------------- behaviour


def play_aec(env, rng):
    """Random legal play; returns the decisions [(arm, action, now)], rewards per agent, infos."""
    decisions, returns = [], dict.fromkeys(env.possible_agents, 0.0)
    for agent in env.agent_iter():
        obs, reward, term, trunc, info = env.last()
        returns[agent] += reward
        if term or trunc:
            env.step(None)
            continue
        for other in env.agents:  # observe() is valid for every agent at any time
            o = env.observe(other)
            assert env.observation_space(other).contains(o)
            assert o["action_mask"].any() == (other == agent)
        assert env.state_space.contains(env.state())
        a = random_legal(obs["action_mask"], rng)
        decisions.append((int(agent.split("_")[1]), a, float(env.unwrapped.simulator.now[0])))
        env.step(a)
    return decisions, returns, info


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(inst=instances(max_n=7, max_m=3), seed=st.integers(0, 2**32 - 1))
def test_aec_parallel_gym_and_simulator_agree(inst, seed):
    scenario = Scenario(name="t", arms=inst.n_arms, targets=inst.n_targets)
    aec = harvest_v0.env(scenario=scenario, info_plan=True)
    aec.reset(options={"instance": inst})
    decisions, returns, info = play_aec(aec, np.random.default_rng(seed))
    plan = info["plan"]
    truncated = bool(aec.unwrapped.simulator.truncated[0])
    if not truncated:
        assert validate(inst, plan) == []
        for r in returns.values():  # every arm's return is minus the makespan
            assert r == pytest.approx(-plan.makespan, abs=1e-9)

    # The batched simulator, on both backends, in a batch of two copies.
    for backend in ("torch", "numpy"):
        sim = HarvestSim.from_instances([inst, inst], backend=backend)
        for arm, a, _ in decisions:
            assert int(sim.actor[0]) == arm
            sim.step(sim.ops.asarray([a, a], sim.ops.long))
        assert bool(sim.done.all())
        for p in sim.plans():
            assert p.routes == plan.routes or _close(p, plan)

    # The parallel view: the deciding arm sends the action, the others WAIT.
    par = harvest_v0.parallel_env(scenario=scenario, info_plan=True)
    obs, _ = par.reset(options={"instance": inst})
    n = inst.n_targets
    par_return = dict.fromkeys(par.possible_agents, 0.0)
    for arm, a, _ in decisions:
        assert [k for k, o in enumerate(obs.values()) if o["action_mask"][:n].any()] in ([arm], [])
        obs, rewards, term, trunc, infos = par.step(
            {ag: (a if k == arm else n) for k, ag in enumerate(par.agents)}
        )
        for ag, r in rewards.items():
            par_return[ag] += r
    assert par.agents == [] and _close(next(iter(infos.values()))["plan"], plan)
    if not truncated:
        assert all(r == pytest.approx(-plan.makespan, abs=1e-9) for r in par_return.values())

    # The single policy: the moves of one instant as (arm, target) pairs, then one WAIT for the
    # arms still undecided if the instant has not ended by itself.
    if truncated:
        return
    gym_env = HarvestSingleEnv(scenario=scenario)
    gym_env.reset(options={"instance": inst})
    total, i, term = 0.0, 0, False
    while i < len(decisions):
        now = decisions[i][2]
        group = []
        while i < len(decisions) and decisions[i][2] == now:
            group.append(decisions[i])
            i += 1
        for arm, a, _ in group:
            if a < n:
                _, r, term, trunc, ginfo = gym_env.step(arm * n + a)
                total += r
        if not term and float(gym_env.simulator.now[0]) == now:
            _, r, term, trunc, ginfo = gym_env.step(gym_env.wait_action)
            total += r
    assert term and not trunc and _close(ginfo["plan"], plan)
    assert total == pytest.approx(-plan.makespan, abs=1e-9)


def _close(a, b) -> bool:
    same = [[p.target for p in r] for r in a.routes] == [[p.target for p in r] for r in b.routes]
    starts = [p.start for r in a.routes for p in r], [p.start for r in b.routes for p in r]
    return same and np.allclose(*starts, rtol=1e-12, atol=1e-12)


def test_illegal_action_raises_and_leaves_the_episode_unchanged():
    env = harvest_v0.env(scenario=SCENARIOS_DIR / "cube10_2arm.toml")
    env.reset(seed=3)
    agent = env.agent_selection
    obs = env.observe(agent)
    illegal = int(np.flatnonzero(obs["action_mask"] == 0)[0])
    state = env.state()
    with pytest.raises(ValueError, match=rf"arm {agent[-1]}: action {illegal}"):
        env.step(illegal)
    with pytest.raises(ValueError, match="out of range"):
        env.step(99)
    assert env.agent_selection == agent
    np.testing.assert_array_equal(env.state(), state)
    np.testing.assert_array_equal(env.observe(agent)["action_mask"], obs["action_mask"])
    env.step(int(np.flatnonzero(obs["action_mask"])[0]))  # and it goes on


def test_parallel_env_rejects_a_non_wait_from_an_arm_out_of_turn():
    par = harvest_v0.parallel_env()
    obs, _ = par.reset(seed=0)
    assert obs["arm_1"]["action_mask"].tolist() == [0] * 10 + [1]
    legal0 = int(np.flatnonzero(obs["arm_0"]["action_mask"])[0])
    with pytest.raises(ValueError, match="arm 1 .*it is arm 0's turn"):
        par.step({"arm_0": legal0, "arm_1": 0})


def test_gym_env_raises_by_default_with_the_reason():
    env = gym.make("marl_harvest/Harvest-v0")
    obs, _ = env.reset(seed=1)
    illegal = int(np.flatnonzero(obs["action_mask"] == 0)[0])
    with pytest.raises(ValueError, match=f"single policy: action {illegal}"):
        env.step(illegal)
    assert np.array_equal(env.unwrapped.action_masks(), obs["action_mask"].astype(bool))


def test_reset_seed_reproduces_the_instance_and_instance_option_checks_the_shape():
    env = harvest_v0.env()
    env.reset(seed=5)
    a = env.unwrapped.instance.targets.copy()
    env.reset()
    assert not np.array_equal(env.unwrapped.instance.targets, a)
    env.reset(seed=5)
    assert np.array_equal(env.unwrapped.instance.targets, a)
    wrong = load_scenario(SCENARIOS_DIR / "cube20_2arm.toml").generate(1, 0)[0]
    with pytest.raises(ValueError, match="built for 2 arms and 10 targets"):
        env.reset(options={"instance": wrong})


def test_ansi_render_prints_a_status_line(capsys):
    env = harvest_v0.env(render_mode="ansi")
    env.reset(seed=0)
    line = env.render()
    assert line.startswith("t=0.000 | arm_0: idle") and "claimed 0/10" in line
    env.step(int(np.flatnonzero(env.observe(env.agent_selection)["action_mask"])[0]))
    assert "claimed 1/10" in capsys.readouterr().out


def test_gym_noop_mode_leaves_the_state_unchanged():
    env = HarvestSingleEnv(illegal_action="noop", max_cycles=2)
    obs, _ = env.reset(seed=1)
    illegal = int(np.flatnonzero(obs["action_mask"] == 0)[0])
    obs2, r, term, trunc, info = env.step(illegal)
    assert r == 0.0 and not term and not trunc and "illegal_action" in info
    np.testing.assert_array_equal(obs2["observation"], obs["observation"])
    assert env.step(illegal)[3]  # the second step reaches max_cycles


def test_rgb_array_render_of_the_analytic_backend():
    env = harvest_v0.env(scenario=SCENARIOS_DIR / "tree_2arm.toml", render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    env.step(int(np.flatnonzero(env.observe("arm_0")["action_mask"])[0]))
    second = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3
    assert first.shape == second.shape and not np.array_equal(first, second)  # a claimed apple


# ---------------------------------------------------------------- bad input (HarvestError)

BAD_ACTIONS = [
    (1.7, "1.7"),
    ("2", "'2'"),
    (True, "True"),
    (np.bool_(False), r"np.False_"),
    (float("nan"), "NaN"),
    (np.float64(2.0), r"np.float64\(2.0\)"),
    (2.0, "2.0"),
    ([2], r"\[2\]"),
    (np.array([2]), r"array\(\[2\]\)"),
]


@pytest.mark.parametrize("action,shown", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
def test_aec_refuses_non_integer_actions_naming_the_arm(action, shown):
    env = harvest_v0.env()
    env.reset(seed=0)
    agent, state = env.agent_selection, env.state()
    with pytest.raises(
        HarvestError, match=rf"^arm 0 \(arm_0\): action {shown}.* is not an integer"
    ):
        env.step(action)
    assert env.agent_selection == agent and env.num_steps == 0
    np.testing.assert_array_equal(env.state(), state)


@pytest.mark.parametrize("action,shown", BAD_ACTIONS, ids=[repr(a) for a, _ in BAD_ACTIONS])
def test_parallel_refuses_non_integer_actions_naming_the_arm(action, shown):
    par = harvest_v0.parallel_env()
    obs, _ = par.reset(seed=0)
    legal0 = int(np.flatnonzero(obs["arm_0"]["action_mask"])[0])
    with pytest.raises(HarvestError, match=rf"^arm 1 \(arm_1\): action {shown}"):
        par.step({"arm_0": legal0, "arm_1": action})
    with pytest.raises(HarvestError, match=rf"^arm 0 \(arm_0\): action {shown}"):
        par.step({"arm_0": action, "arm_1": 10})
    assert par.num_steps == 0


def test_aec_names_the_arm_for_none_and_illegal_actions_too():
    env = harvest_v0.env()
    env.reset(seed=0)
    with pytest.raises(HarvestError, match=r"^arm 0 \(arm_0\): action None is not an integer"):
        env.step(None)
    with pytest.raises(HarvestError, match=r"arm 0 \(arm_0\): action -1 is out of range"):
        env.step(-1)
    with pytest.raises(HarvestError, match=r"arm 0 \(arm_0\): action 11 is out of range"):
        env.step(np.int64(11))


@pytest.mark.parametrize("kind", [int, np.int64, np.int32, np.uint8, np.asarray])
def test_python_and_numpy_integers_are_accepted_alike(kind):
    runs = []
    for convert in (int, kind):
        env = harvest_v0.env(info_plan=True)
        env.reset(seed=4)
        for _agent in env.agent_iter():
            obs, _, term, trunc, info = env.last()
            env.step(
                None if term or trunc else convert(int(np.flatnonzero(obs["action_mask"])[-1]))
            )
        runs.append(info["plan"].routes)
    assert runs[0] == runs[1]


@pytest.mark.parametrize("max_cycles", [0, -3, 2.5, True, "4"])
@pytest.mark.parametrize("make", [harvest_v0.env, harvest_v0.parallel_env])
def test_max_cycles_must_be_a_positive_integer(make, max_cycles):
    with pytest.raises(HarvestError, match=r"^max_cycles must be a positive integer or None, got"):
        make(max_cycles=max_cycles)
    assert make(max_cycles=np.int64(3)).max_cycles == 3


@pytest.mark.parametrize("seed", [-1, 1.5, "3", True, np.float64(2.0), [1]])
@pytest.mark.parametrize("make", [harvest_v0.env, harvest_v0.parallel_env])
def test_seed_must_be_a_non_negative_integer(make, seed):
    env = make()
    with pytest.raises(HarvestError, match=r"^seed must be a non-negative integer or None, got"):
        env.reset(seed=seed)
    env.reset(seed=np.uint32(7))
    a = env.unwrapped.instance.targets.copy()
    env.reset(seed=7)
    assert np.array_equal(env.unwrapped.instance.targets, a)


def test_call_order_is_enforced_without_a_wrapper():
    env = harvest_v0.env()
    assert env.unwrapped is env  # no PettingZoo wrapper layer around raw_env
    for call in (lambda: env.step(0), lambda: env.observe("arm_0"), env.state, env.agent_iter):
        with pytest.raises(HarvestError, match=r"^reset\(\) must be called before"):
            call()
    with pytest.raises(AttributeError, match="agents cannot be accessed before reset"):
        _ = env.agents
    with pytest.raises(AttributeError, match="cannot be accessed before reset"):
        _ = env.num_agents
    env.reset(seed=0)
    it = iter(env.agent_iter())
    next(it)
    with pytest.raises(HarvestError, match="step.* must be called in a loop over agent_iter"):
        next(it)  # no step() between two iterations
    par = harvest_v0.parallel_env()
    with pytest.raises(HarvestError, match=r"^reset\(\) must be called before step\(\)"):
        par.step({})


def test_parallel_refuses_actions_for_agents_that_are_not_live():
    par = harvest_v0.parallel_env()
    obs, _ = par.reset(seed=0)
    legal0 = int(np.flatnonzero(obs["arm_0"]["action_mask"])[0])
    with pytest.raises(HarvestError, match="not live: arm_7"):
        par.step({"arm_0": legal0, "arm_1": 10, "arm_7": 10})
    assert par.num_steps == 0
