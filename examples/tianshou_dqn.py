"""Masked DQN per arm on harvest_v0 with Tianshou 2's multi-agent dispatcher, one epoch.

``PettingZooEnv`` wraps the AEC env: each step is one decision of the arm to act, with its
``action_mask`` as ``obs.mask``; ``MultiAgentOffPolicyAlgorithm`` hands each arm's transitions
to that arm's DQN. Known limits of that design: an arm is credited only on its own turns
(with n_step=1 it sees only its own decision's reward, so WAIT looks free), and its target
bootstraps from the next observation in turn order, usually another arm's. Here n-step
returns span a whole episode, so each decision gets the team reward that follows it.
Episode returns are right (the team reward of every step): -return is the makespan.
Needs ``pip install 'marl-harvest[tianshou]'``.
Run: ``python examples/tianshou_dqn.py [--epoch-steps 2000]``.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np
import torch
from tianshou.algorithm import DQN, MultiAgentOffPolicyAlgorithm
from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector, CollectStats, VectorReplayBuffer
from tianshou.env import DummyVectorEnv
from tianshou.env.pettingzoo_env import PettingZooEnv
from tianshou.trainer import OffPolicyTrainerParams
from tianshou.utils.net.common import Net

from marl_harvest import harvest_v0


def make_env(scenario=None) -> PettingZooEnv:
    return PettingZooEnv(harvest_v0.env(scenario=scenario))


def build(env: PettingZooEnv, hidden: int = 64, n_step: int = 64) -> MultiAgentOffPolicyAlgorithm:
    """One masked DQN (epsilon-greedy over legal actions only) per arm."""
    shape = env.observation_space["observation"].shape
    algorithms = []
    for _ in env.agents:
        net = Net(state_shape=shape, action_shape=env.action_space.n, hidden_sizes=[hidden] * 2)
        policy = DiscreteQLearningPolicy(
            model=net, action_space=env.action_space, eps_training=0.2, eps_inference=0.0
        )
        # n-step returns as long as an episode: each transition gets the team's remaining return.
        dqn = DQN(policy=policy, optim=AdamOptimizerFactory(lr=1e-3), gamma=1.0,
                  n_step_return_horizon=n_step, target_update_freq=100)  # fmt: skip
        algorithms.append(dqn)
    return MultiAgentOffPolicyAlgorithm(algorithms=algorithms, env=env)


def mean_makespan(collector: Collector, episodes: int = 16, seed: int = 123) -> float:
    """Greedy makespan over the same ``episodes`` instances every call."""
    collector.env.seed(seed)
    stats = collector.collect(n_episode=episodes, reset_before_collect=True)
    return float(-np.mean(stats.returns[:, 0]))


def main(
    epoch_steps: int = 2000, n_envs: int = 4, scenario=None, seed: int = 0, eval_episodes: int = 16
):
    logging.getLogger("tianshou.data.stats").setLevel(logging.ERROR)  # per-arm return columns
    torch.manual_seed(seed)
    np.random.seed(seed)
    algorithm = build(make_env(scenario))
    train_envs = DummyVectorEnv([lambda: make_env(scenario)] * n_envs)
    test_envs = DummyVectorEnv([lambda: make_env(scenario)] * 2)
    train_envs.seed(seed)
    buffer = VectorReplayBuffer(20_000, n_envs)
    train = Collector[CollectStats](algorithm, train_envs, buffer, exploration_noise=True)
    test = Collector[CollectStats](algorithm, test_envs)
    before = mean_makespan(test, eval_episodes)
    train.reset()
    train.collect(n_step=256)  # warm-up transitions
    result = algorithm.run_training(
        OffPolicyTrainerParams(
            training_collector=train,
            max_epochs=1,
            epoch_num_steps=epoch_steps,
            collection_step_num_env_steps=16,
            update_step_num_gradient_steps_per_sample=0.5,
            batch_size=64,
            multi_agent_return_reduction=lambda r: r[:, 0],  # the team return
            show_progress=False,
            verbose=False,
        )
    )
    after = mean_makespan(test, eval_episodes)
    print(f"{result.train_step} env steps, {result.update_step} update steps, "
          f"{result.train_episode} training episodes")  # fmt: skip
    print(f"mean greedy makespan: before {before:.3f}, after {after:.3f}")
    return before, after


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--epoch-steps", type=int, default=2000)
    p.add_argument("--scenario", default=None, help="a scenario TOML (default: the unit cube)")
    a = p.parse_args()
    torch.set_num_threads(1)
    main(a.epoch_steps, scenario=a.scenario)
