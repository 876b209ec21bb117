"""harvest_v0 under the habits of the PettingZoo ecosystem: the env's side, then the libraries.

The library tests run the examples' own code with small settings, and skip when their extra
(``pip install -e '.[torchrl]'`` etc.) is not installed.
"""

from __future__ import annotations

import importlib.util
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import SCENARIOS_DIR, instances, random_legal
from hypothesis import given, settings

from marl_harvest import harvest_v0
from marl_harvest.scenario import Scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCENARIOS = [None, SCENARIOS_DIR / "cube10_3arm.toml", SCENARIOS_DIR / "cube10_1arm.toml"]


def example(name: str):
    """Import examples/<name>.py (not a package) as a module."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def need(extra: str, module: str):
    return pytest.importorskip(
        module, reason=f"the {extra} extra is not installed: pip install -e '.[{extra}]'"
    )


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # library version and deprecation chatter
        yield


# ------------------------------------------------------------------ the env's habits


def aec_episode(env, rng, check):
    """Random legal play, calling ``check(env)`` after reset and after every step."""
    check(env)
    for _agent in env.agent_iter():
        obs, _, term, trunc, _ = env.last()
        env.step(None if term or trunc else random_legal(obs["action_mask"], rng))
        check(env)


@settings(max_examples=25, deadline=None)
@given(inst=instances(max_n=6, max_m=3))
def test_every_arm_ends_at_the_same_step_on_both_apis(inst):
    """No arm leaves early (MarkovVectorEnv, TorchRL done_on_any and Tianshou rely on it),
    deadlocks (margin > 0) included."""
    scenario = Scenario(name="t", arms=inst.n_arms, targets=inst.n_targets)
    env = harvest_v0.env(scenario=scenario)
    env.reset(options={"instance": inst})
    rng = np.random.default_rng(0)
    ended = False
    for _agent in env.agent_iter():
        obs, _, term, trunc, _ = env.last()
        flags = [env.terminations[a] or env.truncations[a] for a in env.agents]
        if not ended:
            assert env.agents == env.possible_agents and len(set(flags)) == 1
            ended = flags[0]
        assert term or trunc if ended else not (term or trunc)
        env.step(None if ended else random_legal(obs["action_mask"], rng))
    assert ended
    par = harvest_v0.parallel_env(scenario=scenario)
    obs, _ = par.reset(options={"instance": inst})
    while par.agents:
        assert par.agents == par.possible_agents
        obs, _, term, trunc, _ = par.step({a: random_legal(o["action_mask"], rng)
                                           for a, o in obs.items()})  # fmt: skip
        done = [term[a] or trunc[a] for a in par.possible_agents]
        assert len(set(done)) == 1 and (par.agents == []) == done[0]


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_masks_are_int8_and_flags_python_bools(scenario):
    def check(env):
        for a in env.agents:
            mask = env.observe(a)["action_mask"]
            assert mask.dtype == np.int8 and set(np.unique(mask)) <= {0, 1}
            assert type(env.terminations[a]) is bool and type(env.truncations[a]) is bool
            assert type(env.rewards[a]) in (float, int)  # PettingZoo's dead steps set int 0

    env = harvest_v0.env(scenario=scenario, max_cycles=8)
    for seed in range(3):
        env.reset(seed=seed)
        aec_episode(env, np.random.default_rng(seed), check)
    par = harvest_v0.parallel_env(scenario=scenario)
    obs, _ = par.reset(seed=0)
    rng = np.random.default_rng(0)
    while par.agents:
        assert all(o["action_mask"].dtype == np.int8 for o in obs.values())
        actions = {a: random_legal(o["action_mask"], rng) for a, o in obs.items()}
        obs, rew, term, trunc, _ = par.step(actions)
        assert all(type(v) is bool for d in (term, trunc) for v in d.values())
        assert all(type(v) is float for v in rew.values())


def test_observe_is_valid_for_every_agent_at_any_time_and_cheap():
    env = harvest_v0.env(scenario=SCENARIOS_DIR / "cube10_3arm.toml")
    env.reset(seed=1)
    sim = env.unwrapped.simulator
    calls, compute = [], sim.observations
    sim.observations = lambda *a, **k: calls.append(1) or compute(*a, **k)
    decisions = 0

    def check(env):
        nonlocal decisions
        decisions += 1
        for _ in range(5):  # repeated calls reuse the decision's cached observations
            for a in env.possible_agents:  # removed agents too
                o = env.observe(a)
                assert env.observation_space(a).contains(o)
                assert o["action_mask"].any() == (a == env.agent_selection and a in env.agents
                                                  and not env.terminations[a])  # fmt: skip

    aec_episode(env, np.random.default_rng(0), check)
    assert env.agents == [] and 0 < len(calls) <= decisions
    t = time.perf_counter()
    for _ in range(2000):
        env.observe("arm_1")
    assert time.perf_counter() - t < 0.5  # ~2 us each; generous for a loaded machine


def test_a_returned_observation_is_the_callers_to_change():
    """Wrappers and user code that normalise in place must not corrupt the env's cache."""
    env = harvest_v0.env()
    env.reset(seed=0)
    o = env.observe("arm_0")
    o["observation"][:] = -1.0
    assert not (env.observe("arm_0")["observation"] == -1.0).all()
    par = harvest_v0.parallel_env()
    obs, _ = par.reset(seed=0)
    obs["arm_1"]["observation"][:] = -1.0
    assert not (par.state() == -1.0).any() and (obs["arm_0"]["observation"] != -1.0).any()
    assert not (par._observations()["arm_1"]["observation"] == -1.0).all()


def test_infos_have_a_key_for_every_agent():
    env = harvest_v0.env(max_cycles=6)

    def check(env):
        assert set(env.infos) == set(env.agents)

    for seed in range(2):
        env.reset(seed=seed)
        aec_episode(env, np.random.default_rng(seed), check)
    par = harvest_v0.parallel_env()
    obs, infos = par.reset(seed=0)
    rng = np.random.default_rng(0)
    while par.agents:
        live = set(par.agents)
        assert set(infos) == set(obs) == live
        obs, rew, term, trunc, infos = par.step(
            {a: random_legal(o["action_mask"], rng) for a, o in obs.items()}
        )
        assert set(infos) == set(obs) == set(rew) == set(term) == set(trunc) == live


def test_infos_keep_their_keys_and_hold_numbers_only():
    """TorchRL builds its info spec from reset's infos; Tianshou's trainer rejects a buffer with
    an info key missing on some steps."""
    env = harvest_v0.env()

    def check(env):
        for info in env.infos.values():
            assert set(info) == {"makespan"} and np.asarray(info["makespan"]).dtype.kind == "f"

    env.reset(seed=0)
    aec_episode(env, np.random.default_rng(0), check)
    par = harvest_v0.parallel_env()
    obs, infos = par.reset(seed=0)
    keys = {a: set(i) for a, i in infos.items()}
    while par.agents:
        obs, *_, infos = par.step({a: random_legal(o["action_mask"], np.random.default_rng(0))
                                   for a, o in obs.items()})  # fmt: skip
        assert {a: set(i) for a, i in infos.items()} == keys


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_state_is_valid_at_any_time_for_a_centralised_critic(scenario):
    def check(env):
        s = env.state()
        assert s.dtype == np.float32 and env.state_space.contains(s)

    env = harvest_v0.env(scenario=scenario)
    env.reset(seed=0)
    aec_episode(env, np.random.default_rng(0), check)
    par = harvest_v0.parallel_env(scenario=scenario)
    obs, _ = par.reset(seed=0)
    rng = np.random.default_rng(0)
    while par.agents:
        assert par.state_space.contains(par.state())
        obs, *_ = par.step({a: random_legal(o["action_mask"], rng) for a, o in obs.items()})
    assert par.state_space.contains(par.state())


# ------------------------------------------------------------------ the libraries


@pytest.mark.slow
def test_torchrl_collector_respects_masks_and_a_ppo_update_runs():
    need("torchrl", "torchrl")
    import torch
    from torchrl.collectors import Collector

    ex = example("torchrl_mappo")
    torch.manual_seed(0)
    env = ex.make_env(seed=0)
    actor, _, loss = ex.build(env, hidden=32)
    collector = Collector(env, actor, frames_per_batch=1000, total_frames=1000,
                          auto_register_policy_transforms=False)  # fmt: skip
    data = next(iter(collector))  # an illegal action would have raised in the env
    collector.shutdown()
    g = ex.G
    assert data.numel() == 1000 and data["state"].shape == (1000, env.state_space.shape[0])
    legal = data[g, "action_mask"].gather(-1, data[g, "action"][..., None])
    assert legal.all()
    done = data["next", "done"].squeeze(-1)
    assert done.sum() >= 20 and (data["next", g, "info", "makespan"][done] > 0).all()
    before = [p.detach().clone() for p in loss.parameters()]
    stats = ex.ppo_update(loss, torch.optim.Adam(loss.parameters(), lr=1e-3), data, epochs=1)
    assert all(np.isfinite(v) for v in stats.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, loss.parameters(), strict=True))


@pytest.mark.slow
def test_torchrl_wraps_the_aec_env_with_masks():
    need("torchrl", "torchrl")
    from pettingzoo.utils.wrappers import BaseWrapper
    from torchrl.envs import PettingZooWrapper

    class MakespanInfos(BaseWrapper):
        @property
        def infos(self):
            return {a: {"makespan": i["makespan"]} for a, i in self.env.infos.items()}

    env = PettingZooWrapper(MakespanInfos(harvest_v0.env(max_cycles=9)), use_mask=True,
                            categorical_actions=True, return_state=True, seed=0)  # fmt: skip
    td = env.rollout(300, break_when_any_done=False)  # random actions within the masks
    for a in env.possible_agents:
        acting = td[a, "mask"].squeeze(-1)
        legal = td[a, "action_mask"].gather(-1, td[a, "action"][..., None]).squeeze(-1)
        assert acting.any() and legal[acting].all()
    assert td["next", "truncated"].any()  # max_cycles reaches TorchRL as truncation


@pytest.mark.slow
def test_tianshou_collector_runs_an_epoch():
    need("tianshou", "tianshou")
    before, after = example("tianshou_dqn").main(epoch_steps=300, n_envs=2, eval_episodes=4)
    assert 0 < before < 100 and 0 < after < 100


@pytest.mark.slow
def test_random_agents_under_supersuit_wrappers():
    need("supersuit", "supersuit")
    ex = example("supersuit_random")
    spans = ex.aec_random(episodes=3)
    assert len(spans) == 3 and all(s > 0 for s in spans)
    spans = ex.vector_random(steps=300)
    assert len(spans) >= 5 and all(s > 0 for s in spans)


def test_own_policy_acts_per_arm_in_the_aec_env():
    from marl_harvest.policies.model import HarvestPolicy, PolicyConfig

    policy = HarvestPolicy(PolicyConfig(embed_dim=16, hidden_dim=16, n_layers=1, n_heads=2))
    spans = example("own_policy").play(policy, episodes=2)
    assert len(spans) == 2 and all(s > 0 for s in spans)
