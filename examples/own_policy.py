"""Our own trained policy acting inside ``harvest_v0.env()``, one PolicyAgent per arm.

Decentralised execution: each arm decides from its own observation dict only. The policy is
the first ``policies/*.pt`` that fits the scenario, or else a tiny one trained here for a few
seconds (so the example runs on a fresh clone). Run: ``python examples/own_policy.py
[--policy FILE] [--episodes 5]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from marl_harvest import harvest_v0
from marl_harvest.errors import HarvestError
from marl_harvest.policies.agent import PolicyAgent
from marl_harvest.policies.model import HarvestPolicy, load_policy
from marl_harvest.scenario import Scenario, load_scenario

POLICIES = Path(__file__).resolve().parents[1] / "policies"


def fits(policy: HarvestPolicy, arms: int) -> bool:
    cfg = policy.cfg
    return cfg.formulation == "multi" and (cfg.share_decoders or cfg.n_arms == arms)


def find_policy(arms: int) -> tuple[HarvestPolicy, str] | None:
    """The first policy file of policies/ that can act for ``arms`` arms."""
    for path in sorted(POLICIES.glob("*.pt")):
        try:
            policy = load_policy(path)
        except HarvestError:
            continue
        if fits(policy, arms):
            return policy, str(path)
    return None


def train_tiny(scenario: str | None) -> tuple[HarvestPolicy, str]:
    """A few seconds of training: enough to show the plumbing, not to plan well."""
    from marl_harvest.train import TrainConfig, train

    with tempfile.TemporaryDirectory(prefix="harvest_tiny_") as out:
        cfg = TrainConfig(scenario=scenario or "", updates=3, sample_size=64, pomo=8,
                          embed_dim=32, hidden_dim=32, n_layers=1, out=out)  # fmt: skip
        train(cfg)
        return load_policy(Path(out) / "best.pt"), "a tiny policy trained just now"


def play(policy: HarvestPolicy, scenario=None, episodes: int = 5, seed: int = 0) -> list[float]:
    """Makespans of ``episodes`` instances played in the AEC env by one PolicyAgent per arm."""
    env = harvest_v0.env(scenario=scenario)
    n = env.unwrapped.scenario.targets
    agents = {a: PolicyAgent(policy, n_targets=n) for a in env.possible_agents}
    spans = []
    for ep in range(episodes):
        env.reset(seed=seed + ep)
        for agent in env.agent_iter():
            obs, _, term, trunc, info = env.last()
            env.step(None if term or trunc else agents[agent].act(obs))
        spans.append(info["makespan"])
    return spans


def main(policy_file: str | None = None, scenario: str | None = None, episodes: int = 5):
    arms = (load_scenario(scenario) if scenario else Scenario()).arms
    if policy_file:
        found = load_policy(policy_file), policy_file
    else:
        found = find_policy(arms) or train_tiny(scenario)
    policy, source = found
    spans = play(policy, scenario, episodes)
    print(f"policy {source}")
    print(f"makespans {np.round(spans, 3).tolist()}, mean {np.mean(spans):.3f}")
    return spans


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default=None, help="a policy file (default: policies/*.pt)")
    p.add_argument("--scenario", default=None, help="a scenario TOML (default: the unit cube)")
    p.add_argument("--episodes", type=int, default=5)
    a = p.parse_args()
    main(a.policy, a.scenario, a.episodes)
