"""Planning one instance greedily, in milliseconds per instance, at n = 20 and 50 targets.

    PYTHONPATH=. python benchmarks/bench_greedy_one.py [--instances 15] [--rounds 3]

``get_solver("policy:policies/cube20_2arm_multi.pt").solve([inst], 0)`` (the batch-of-one
decoder, :class:`marl_harvest.policies.decoding.GreedyOne`) on 2-arm instances, one thread,
after a warm-up. Each round plans every instance once; an instance keeps its fastest round
and the figure is the median over the instances. It prints this code's figure only: to
compare two versions, run it from each checkout in turns.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import marl_harvest  # noqa: E402
from marl_harvest.scenario import Scenario  # noqa: E402
from marl_harvest.solvers import get_solver  # noqa: E402

POLICY = ROOT / "policies" / "cube20_2arm_multi.pt"


def ms_per_instance(n: int, instances: int, rounds: int) -> float:
    """The median over ``instances`` of each one's fastest planning time (ms)."""
    solver = get_solver(f"policy:{POLICY}")
    insts = Scenario(name=f"bench{n}", arms=2, targets=n).generate(instances + 1, 0)
    solver.solve([insts[-1]], 0)  # warm-up
    best = [float("inf")] * instances
    for _ in range(rounds):
        for i in range(instances):
            t0 = time.perf_counter()
            solver.solve([insts[i]], 0)
            best[i] = min(best[i], time.perf_counter() - t0)
    return statistics.median(best) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=15)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"code: {Path(marl_harvest.__file__).parent}")
    for n in (20, 50):
        print(f"n = {n}: {ms_per_instance(n, args.instances, args.rounds):.2f} ms per instance")


if __name__ == "__main__":
    main()
