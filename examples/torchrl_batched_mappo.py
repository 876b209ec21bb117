"""MAPPO on the batched TorchRL env: one masked actor shared by the arms, a critic on ``state``.

Unlike ``examples/torchrl_mappo.py`` (one decision per step through ``PettingZooWrapper``),
this collects B sub-environments per step from :class:`HarvestTorchRLEnv`. The actor scores
each target from its own features, its offset to the deciding arm and every arm's features
(one small network shared by targets, so it generalises over target order), plus a WAIT
score; ``MaskedCategorical`` keeps it to legal actions. The centralised critic reads the
global state. At the end it decodes the test set greedily (100 instances of the scenario,
seed 0) and prints the mean makespan next to nearest neighbour's.

Run: ``python examples/torchrl_batched_mappo.py [--minutes 10] [--batch 512]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import MaskedCategorical, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from marl_harvest.envs.torchrl_env import GROUP, HarvestTorchRLEnv
from marl_harvest.problem import validate
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import split_observation
from marl_harvest.solvers import get_solver

SCENARIO = "scenarios/cube10_2arm.toml"


class TargetScorer(nn.Module):
    """Logits (..., n + 1) from one arm's observation (..., obs_dim): a score per target, WAIT."""

    def __init__(self, n: int, m: int, hidden: int = 64) -> None:
        super().__init__()
        self.n, self.m = n, m
        d = 6 + 4 + 6 * m + 6 + 1  # target, offset and distance, all arms, me, now
        self.embed = nn.Sequential(nn.Linear(d, hidden), nn.Tanh(), nn.Linear(hidden, hidden))
        self.score = nn.Sequential(nn.Tanh(), nn.Linear(2 * hidden, hidden), nn.Tanh(),
                                   nn.Linear(hidden, 1))  # fmt: skip
        self.wait = nn.Sequential(nn.Tanh(), nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        p = split_observation(obs, self.n, self.m)
        tg, arms, me = p["targets"], p["arms"], p["me"]
        mine = (arms * me[..., None]).sum(-2)  # (..., 6): the observing arm
        off = tg[..., :3] - mine[..., None, :3]
        dist = off.norm(dim=-1, keepdim=True)
        ctx = torch.cat([arms.flatten(-2), mine, p["now"]], -1)[..., None, :]
        ctx = ctx.expand(*tg.shape[:-1], ctx.shape[-1])
        h = self.embed(torch.cat([tg, off, dist, ctx], -1))  # (..., n, hidden)
        g = h.mean(-2)
        scores = self.score(torch.cat([h, g[..., None, :].expand_as(h)], -1)).squeeze(-1)
        return torch.cat([scores, self.wait(g)], -1)


class CentralCritic(nn.Module):
    """V(state), repeated for every arm (the team reward is the same for all)."""

    def __init__(self, state_dim: int, n_agents: int, hidden: int = 128) -> None:
        super().__init__()
        self.n = n_agents
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
            nn.Linear(hidden, 1),
        )  # fmt: skip

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state).unsqueeze(-2).expand(*state.shape[:-1], self.n, 1)


def build(env: HarvestTorchRLEnv):
    """The masked actor, the critic and the clipped-PPO loss (GAE, gamma 1) over them."""
    n, m = env.n_targets, env.n_agents
    actor = ProbabilisticActor(
        TensorDictModule(
            TargetScorer(n, m), in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")]
        ),  # fmt: skip
        in_keys={"logits": (GROUP, "logits"), "mask": (GROUP, "action_mask")},
        out_keys=[(GROUP, "action")],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
        log_prob_key=(GROUP, "action_log_prob"),
    )
    critic = TensorDictModule(
        CentralCritic(env.observation_spec["state"].shape[-1], m),
        in_keys=["state"],
        out_keys=[(GROUP, "state_value")],
    )
    loss = ClipPPOLoss(
        actor, critic, clip_epsilon=0.2, entropy_coeff=0.003,
        normalize_advantage=True, normalize_advantage_exclude_dims=(-2,),
    )  # fmt: skip
    loss.set_keys(
        reward=(GROUP, "reward"), action=(GROUP, "action"),
        sample_log_prob=(GROUP, "action_log_prob"), value=(GROUP, "state_value"),
        done=(GROUP, "done"), terminated=(GROUP, "terminated"),
    )  # fmt: skip
    loss.make_value_estimator(ValueEstimators.GAE, gamma=1.0, lmbda=0.95)
    return actor, critic, loss


def greedy_makespans(actor, instances) -> np.ndarray:
    """Masked-argmax decoding of ``instances`` in one batch; the plans are validated."""
    env = HarvestTorchRLEnv(load_scenario(SCENARIO), batch_size=len(instances),
                            instances=instances)  # fmt: skip
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(env.sim.max_steps):
            if bool(td["done"].all()):
                break
            td = env.step(actor(td))["next"]
    for inst, plan in zip(instances, env.plans(), strict=True):
        if validate(inst, plan):
            raise RuntimeError(f"invalid plan: {validate(inst, plan)[0]}")
    return env.sim.makespan.numpy()


def ppo_update(loss, optim, data, epochs: int, minibatch: int) -> float:
    """GAE on the batch, then ``epochs`` passes of clipped-PPO minibatch steps."""
    nxt = data["next"]
    for k in ("done", "terminated"):
        nxt.set((GROUP, k), nxt[k].unsqueeze(-1).expand(*nxt[GROUP, "reward"].shape))
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params,
                             target_params=loss.target_critic_network_params)  # fmt: skip
    data = data.reshape(-1)
    for _ in range(epochs):
        for idx in torch.randperm(data.numel()).split(minibatch):
            out = loss(data[idx])
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optim.step()
    return float(out["loss_critic"].detach())


def main(minutes: float = 10.0, batch: int = 512, steps: int = 16, epochs: int = 4,
         minibatch: int = 2048, lr: float = 1e-3, seed: int = 0, test: int = 100,
         iterations: int | None = None) -> tuple[float, float]:  # fmt: skip
    """Train for ``minutes`` (or ``iterations``); return (greedy makespan, nearest neighbour)."""
    torch.manual_seed(seed)
    sc = load_scenario(SCENARIO)
    env = HarvestTorchRLEnv(sc, batch_size=batch, seed=seed)
    actor, _, loss = build(env)
    optim = torch.optim.Adam(loss.parameters(), lr=lr)
    test_set = sc.generate(test, 0)
    nn_ms = float(np.mean([p.makespan for p in get_solver("nearest_neighbour").solve(test_set)]))
    print(f"before: greedy {greedy_makespans(actor, test_set).mean():.3f}, "
          f"nearest neighbour {nn_ms:.3f}", flush=True)  # fmt: skip
    collector = Collector(env, actor, frames_per_batch=batch * steps, total_frames=-1,
                          auto_register_policy_transforms=False)  # fmt: skip
    t0 = time.perf_counter()
    for i, data in enumerate(collector):
        critic_loss = ppo_update(loss, optim, data, epochs, minibatch)
        collector.update_policy_weights_()
        elapsed = time.perf_counter() - t0
        last = i + 1 == iterations or (iterations is None and elapsed > 60 * minutes)
        if i % 10 == 0 or last:
            done = data["next", "done"].squeeze(-1)
            train = data["next", "makespan"][done].mean()
            print(f"iter {i} {elapsed:.0f}s: {int(done.sum())} episodes, train makespan "
                  f"{float(train):.3f}, critic loss {critic_loss:.4f}", flush=True)  # fmt: skip
        if last:
            break
    collector.shutdown()
    ms = float(greedy_makespans(actor, test_set).mean())
    print(f"greedy makespan on {SCENARIO} test set ({test} instances, seed 0): {ms:.3f}; "
          f"nearest neighbour {nn_ms:.3f}")  # fmt: skip
    return ms, nn_ms


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="training time")
    p.add_argument("--iterations", type=int, default=None, help="instead: this many updates")
    p.add_argument("--batch", type=int, default=512, help="sub-environments")
    p.add_argument("--steps", type=int, default=16, help="steps per sub-env per update")
    p.add_argument("--lr", type=float, default=1e-3)
    a = p.parse_args()
    torch.set_num_threads(1)
    main(a.minutes, a.batch, a.steps, lr=a.lr, iterations=a.iterations)
