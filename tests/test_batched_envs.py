"""The batched envs: TorchRL's HarvestTorchRLEnv and the Gymnasium vector env.

Both must play the same plans as harvest_v0 / Harvest-v0 for the same actions, keep to
their masks, restart only the sub-environments asked for, and be deterministic under a seed.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import assert_same_plan

from marl_harvest import harvest_v0
from marl_harvest.envs.single_policy import HarvestSingleEnv
from marl_harvest.envs.vector import HarvestVectorEnv
from marl_harvest.errors import HarvestError
from marl_harvest.problem import validate
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim

torchrl = pytest.importorskip("torchrl")
from torchrl.envs.utils import check_env_specs  # noqa: E402

from marl_harvest.envs.torchrl_env import GROUP, HarvestTorchRLEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SC = Scenario(name="t8", arms=3, targets=8)


def random_legal(td, gen: torch.Generator) -> torch.Tensor:
    """(B, m): a uniform random legal action per arm, from the mask."""
    mask = td[GROUP, "action_mask"]
    noise = torch.rand(mask.shape, generator=gen)
    return torch.where(mask, noise, -1.0).argmax(-1)


@pytest.mark.slow
def test_check_env_specs() -> None:
    check_env_specs(HarvestTorchRLEnv(SC, batch_size=4, seed=0), seed=0)


def test_same_plans_as_aec_env_and_simulator() -> None:
    insts = SC.generate(6, seed=1)
    env = HarvestTorchRLEnv(SC, batch_size=6, instances=insts)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    history = []  # per step: (actor, chosen action, live) of every row
    for _ in range(env.sim.max_steps):
        if bool(td["done"].all()):
            break
        live, actor = ~td["done"].squeeze(-1), env.sim.actor.clone()
        obs = td[GROUP, "observation"].clone()
        td["agents", "action"] = random_legal(td, gen)
        chosen = td[GROUP, "action"].gather(1, actor[:, None]).squeeze(1)
        history.append((actor, chosen, live, obs))
        td = env.step(td)["next"]
    assert bool(td["done"].all())
    plans = env.plans()
    sim = HarvestSim.from_instances(insts)
    for _, chosen, _, _ in history:
        sim.step(chosen)
    assert sim.plans() == plans
    for b, inst in enumerate(insts):
        aec = harvest_v0.env(scenario=SC)
        aec.reset(options={"instance": inst})
        for actor, chosen, live, obs in history:
            if not live[b]:
                break
            agent = aec.agent_selection
            assert agent == f"arm_{int(actor[b])}"
            np.testing.assert_allclose(aec.observe(agent)["observation"], obs[b, int(actor[b])])
            aec.step(int(chosen[b]))
        # The AEC env runs the numpy simulator: equal up to rounding (a last-bit difference).
        assert_same_plan(aec.unwrapped._episode.plan(), plans[b])
        assert validate(inst, plans[b]) == []


@pytest.mark.slow
def test_masks_over_10000_random_steps_and_illegal_actions_refused() -> None:
    env = HarvestTorchRLEnv(SC, batch_size=100, seed=0, check_actions=True)
    gen = torch.Generator().manual_seed(1)
    td = env.reset()
    episodes = 0
    for _ in range(100):  # 100 x 100 decisions, every one checked by check_actions
        mask = td[GROUP, "action_mask"]
        turn = env.sim.actor
        assert bool((mask.sum(-1) >= 1).all())
        others = torch.arange(SC.arms)[None] != turn[:, None]
        assert bool((mask[..., -1] | ~others).all()) and bool((mask[others].sum(-1) == 1).all())
        td[GROUP, "action"] = random_legal(td, gen)
        out, td = env.step_and_maybe_reset(td)
        episodes += int(out["next", "done"].sum())
    assert episodes > 100
    td = env.reset()
    a = torch.full((100, SC.arms), SC.targets)
    a[:, 1] = 0  # arm 1 is never the first actor
    td[GROUP, "action"] = a
    with pytest.raises(HarvestError, match="sub-env 0: arm 1: .*arm 0's turn"):
        env.step(td)
    a[:, 1] = SC.targets
    a[:, 0] = SC.targets + 1
    td[GROUP, "action"] = a
    with pytest.raises(HarvestError, match="out of range"):
        env.step(td)


@pytest.mark.slow
def test_reset_restarts_only_the_marked_sub_envs() -> None:
    insts = SC.generate(4, seed=2)
    env = HarvestTorchRLEnv(SC, batch_size=4, instances=insts)
    ref = HarvestTorchRLEnv(SC, batch_size=4, instances=insts)
    gen = torch.Generator().manual_seed(3)
    td, td_ref = env.reset(), ref.reset()
    while not bool(td["done"][0]):  # play until sub-env 0 ends
        td[GROUP, "action"] = td_ref[GROUP, "action"] = random_legal(td, gen)
        td, td_ref = env.step(td)["next"], ref.step(td_ref)["next"]
    assert not bool(td["done"][1:].all())
    finished = env.plans()[0]
    td["_reset"] = torch.tensor([[True], [False], [False], [False]])
    td = env.reset(td)
    assert float(td["makespan"][0]) == 0.0 and not bool(td["done"][0])
    assert env.plans()[0].routes == [[] for _ in range(SC.arms)]
    torch.testing.assert_close(td["state"][1:], td_ref["state"][1:])
    torch.testing.assert_close(td[GROUP, "observation"][1:], td_ref[GROUP, "observation"][1:])
    for _ in range(env.sim.max_steps):  # both go on; the others' plans must not change
        td[GROUP, "action"] = td_ref[GROUP, "action"] = random_legal(td, gen)
        td, td_ref = env.step(td)["next"], ref.step(td_ref)["next"]
    assert bool(td["done"].all())
    assert env.plans()[1:] == ref.plans()[1:]
    assert validate(insts[0], env.plans()[0]) == [] and finished == ref.plans()[0]


@pytest.mark.slow
def test_long_runs_keep_valid_plans_and_seeds_are_deterministic() -> None:
    insts = SC.generate(8, seed=4)
    env = HarvestTorchRLEnv(SC, batch_size=8, instances=insts)
    gen = torch.Generator().manual_seed(5)
    td = env.reset()
    for _ in range(5 * env.sim.max_steps):  # restarts and log compaction many times over
        td[GROUP, "action"] = random_legal(td, gen)
        out, td = env.step_and_maybe_reset(td)
    done = out["next", "done"].squeeze(-1)
    for b in np.flatnonzero(done.numpy()):
        assert validate(insts[b], env.plans()[b]) == []
    states = [HarvestTorchRLEnv(SC, batch_size=3, seed=s).reset()["state"] for s in (7, 7, 8)]
    assert torch.equal(states[0], states[1]) and not torch.equal(states[0], states[2])
    env = HarvestTorchRLEnv(SC, batch_size=3)
    env.set_seed(7)
    assert torch.equal(env.reset()["state"], states[0])


def test_vector_env_matches_sync_vector_env_of_the_single_env() -> None:
    B = 6
    sync = gym.vector.SyncVectorEnv([lambda: HarvestSingleEnv(SC) for _ in range(B)])
    assert sync.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    obs_s, _ = sync.reset(seed=3)
    vec = HarvestVectorEnv(SC, num_envs=B)
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    insts = [e.unwrapped._episode.instance for e in sync.envs]
    obs_v, _ = vec.reset(seed=0, options={"instances": insts})
    assert vec.observation_space.contains(obs_v)
    rng = np.random.default_rng(0)
    restarted = np.zeros(B, dtype=bool)  # sub-envs on their second episode: instances differ
    ended = np.zeros(B, dtype=bool)
    for _ in range(100):
        same = ~restarted
        assert np.array_equal(obs_s["action_mask"][same], obs_v["action_mask"][same])
        np.testing.assert_allclose(obs_s["observation"][same], obs_v["observation"][same])
        a_v, a_s = (
            np.array([rng.choice(np.flatnonzero(r)) if r.any() else 0 for r in o["action_mask"]])
            for o in (obs_v, obs_s)
        )
        a_s[same] = a_v[same]
        obs_s, r_s, term_s, trunc_s, _ = sync.step(a_s)
        obs_v, r_v, term_v, trunc_v, info = vec.step(a_v)
        np.testing.assert_allclose(r_s[same], r_v[same])
        assert np.array_equal(term_s[same], term_v[same])
        assert np.array_equal(trunc_s[same], trunc_v[same])
        restarted |= ended  # this step restarted the sub-envs that had ended
        assert (r_v[ended] == 0).all() and not term_v[ended].any()
        ended = term_v | trunc_v
        if restarted.all():
            break
    assert restarted.all()
    with pytest.raises(HarvestError, match="sub-env 0: action"):
        vec.reset(seed=1)
        bad = np.full(B, SC.arms * SC.targets)  # WAIT at the start: no arm is busy
        vec.step(bad)


@pytest.mark.slow
def test_tiny_batched_mappo_runs() -> None:
    spec = importlib.util.spec_from_file_location(
        "torchrl_batched_mappo", ROOT / "examples" / "torchrl_batched_mappo.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ms, nn_ms = mod.main(iterations=2, batch=32, steps=8, minibatch=128, test=5)
    assert 2.0 < ms < 30.0 and 2.0 < nn_ms < 15.0  # validated plans of the 5 test instances
