"""Greedy test makespan of policy files, at margin 0 and with margins spread over 0-0.15 m.

    python benchmarks/bench_greedy_test.py SCENARIO.toml POLICY.pt [POLICY.pt ...]

The figures behind the "test, margin 0" and "test, margins 0-0.15" columns of
docs/policies.md (self-improvement): 100 instances of the test seed 0, greedy decoding, one
torch thread; the same instances with margins evenly from 0 to 0.15 m (as training's
``--mix-margins 0-0.15`` validates). Deterministic.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from marl_harvest.policies import load_policy
from marl_harvest.policies.decoding import rollout
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.train import with_margins


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__.splitlines()[2].strip())
    torch.set_num_threads(1)
    tests = load_scenario(sys.argv[1]).generate(100, 0)
    spread = with_margins(tests, np.linspace(0.0, 0.15, len(tests)))
    for path in sys.argv[2:]:
        policy = load_policy(path, upgrade=True)
        a, b = (float(rollout(policy, HarvestSim.from_instances(s, dtype=torch.float32)).mean())
                for s in (tests, spread))  # fmt: skip
        print(f"{path}: margin 0 {a:.4f}  margins 0-0.15 {b:.4f}")


if __name__ == "__main__":
    main()
