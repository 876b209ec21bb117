"""MAPPO on harvest_v0 with TorchRL: one masked actor shared by the arms, a critic on state().

TorchRL groups ``arm_0 .. arm_{m-1}`` of the parallel env into one group ``"arm"``, so the
actor acts for every arm at once from its own observation (the out-of-turn arms' masks allow
only WAIT) and the centralised critic reads the global state. Needs ``pip install
'marl-harvest[torchrl]'``. Run: ``python examples/torchrl_mappo.py [--iterations 5]``.
"""

from __future__ import annotations

import argparse
import warnings

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, PettingZooWrapper, set_exploration_type
from torchrl.modules import MaskedCategorical, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from marl_harvest import harvest_v0

G = "arm"  # TorchRL's group of arm_0 .. arm_{m-1}


def make_env(scenario=None, seed: int = 0) -> PettingZooWrapper:
    par = harvest_v0.parallel_env(scenario=scenario)
    kw = dict(use_mask=True, categorical_actions=True, return_state=True, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "tested with PettingZoo 1.24.3"
        return PettingZooWrapper(par, **kw)


class CentralCritic(nn.Module):
    """V(state), repeated for every arm (the team reward is the same for all)."""

    def __init__(self, state_dim: int, n_agents: int, hidden: int = 64) -> None:
        super().__init__()
        self.n = n_agents
        self.net = nn.Sequential(
            nn.Linear(state_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
            nn.Linear(hidden, 1),
        )  # fmt: skip

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(state).unsqueeze(-2).repeat_interleave(self.n, dim=-2)


def build(env: PettingZooWrapper, hidden: int = 64):
    """The masked categorical actor, the critic and the ClipPPOLoss (GAE) over them."""
    n_obs = env.observation_spec[G, "observation", "observation"].shape[-1]
    n_act = env.full_action_spec[G, "action"].space.n
    net = nn.Sequential(
        nn.Linear(n_obs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
        nn.Linear(hidden, n_act),
    )  # fmt: skip
    actor = ProbabilisticActor(
        TensorDictModule(
            net, in_keys=[(G, "observation", "observation")], out_keys=[(G, "logits")]
        ),
        in_keys={"logits": (G, "logits"), "mask": (G, "action_mask")},
        out_keys=[(G, "action")],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
        log_prob_key=(G, "action_log_prob"),
    )
    n_agents = len(env.group_map[G])
    critic = TensorDictModule(
        CentralCritic(env.observation_spec["state"].shape[-1], n_agents, hidden),
        in_keys=["state"],
        out_keys=[(G, "state_value")],
    )
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01)
    loss.set_keys(
        reward=(G, "reward"), action=(G, "action"), sample_log_prob=(G, "action_log_prob"),
        value=(G, "state_value"), done=(G, "done"), terminated=(G, "terminated"),
    )  # fmt: skip
    loss.make_value_estimator(ValueEstimators.GAE, gamma=1.0, lmbda=0.95)
    return actor, critic, loss


def mean_makespan(actor, scenario=None, episodes: int = 16, seed: int = 123) -> float:
    """Greedy (masked argmax) makespan over the same ``episodes`` instances every call."""
    env = make_env(scenario, seed=seed)
    spans = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(10_000, actor, break_when_any_done=True)
            spans.append(float(td["next", G, "info", "makespan"][-1, 0]))
    return sum(spans) / len(spans)


def ppo_update(loss, optim, data, epochs: int = 4, minibatches: int = 4) -> dict[str, float]:
    """GAE on the batch, then a few epochs of clipped-PPO minibatch steps."""
    with torch.no_grad():
        loss.value_estimator(data, params=loss.critic_network_params,
                             target_params=loss.target_critic_network_params)  # fmt: skip
    data = data.reshape(-1)
    for _ in range(epochs):
        for idx in torch.randperm(data.numel()).chunk(minibatches):
            out = loss(data[idx])
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            optim.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(loss.parameters(), 1.0)
            optim.step()
    return {k: round(v.item(), 4) for k, v in out.items() if k.startswith("loss")}


def main(iterations: int = 5, frames_per_batch: int = 1000, scenario=None, seed: int = 0):
    torch.manual_seed(seed)
    env = make_env(scenario, seed=seed)
    actor, _, loss = build(env)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    before = mean_makespan(actor, scenario)
    collector = Collector(env, actor, frames_per_batch=frames_per_batch,
                          total_frames=frames_per_batch * iterations,
                          auto_register_policy_transforms=False)  # fmt: skip
    for i, data in enumerate(collector):
        stats = ppo_update(loss, optim, data)
        collector.update_policy_weights_()
        done = data["next", "done"].squeeze(-1)
        train = data["next", G, "info", "makespan"][done][:, 0].mean()
        print(f"iter {i}: {int(done.sum())} episodes, train makespan {float(train):.3f}, {stats}")
    collector.shutdown()
    after = mean_makespan(actor, scenario)
    print(f"mean greedy makespan: before {before:.3f}, after {after:.3f}")
    return before, after


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--frames-per-batch", type=int, default=1000)
    p.add_argument("--scenario", default=None, help="a scenario TOML (default: the unit cube)")
    a = p.parse_args()
    torch.set_num_threads(1)
    main(a.iterations, a.frames_per_batch, a.scenario)
