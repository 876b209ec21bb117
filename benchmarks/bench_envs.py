"""Environment steps per second and one-instance planning time, as Markdown tables.

    PYTHONPATH=. python benchmarks/bench_envs.py [--seconds 1.0] [--rounds 3]

Table 1: agent-steps per second of ``harvest_v0`` (AEC and parallel, n = 10 and 20 targets,
2 arms) and of PettingZoo's ``tictactoe_v3`` and ``connect_four_v3`` (when
``pettingzoo[classic]`` imports; it needs ``pygame``), all with random legal actions drawn
from the action mask, in one process, one thread. An AEC agent-step is one ``step`` call
(dead-agent steps included), a parallel one is one ``step`` call (one decision: the arm to
act chooses, the others send WAIT). The envs run in turns, ``--rounds`` times
``--seconds`` each, and each keeps its best round, so a noisy machine hurts all alike.

``marl-harvest bench envs`` prints the same kind of table for every env API (the TorchRL
and Gymnasium batched envs too), with the same runners.

Table 2: planning one instance greedily with ``policy:policies/cube20_2arm_multi.pt``
through the public solver API (new: the batch-of-one fast path) and through the batched
``rollout`` (old), median of 10 instances after a warm-up, one thread, the two in turns.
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

from marl_harvest import harvest_v0  # noqa: E402
from marl_harvest.commands.bench import aec_runner, parallel_runner  # noqa: E402
from marl_harvest.scenario import Scenario  # noqa: E402

POLICY = ROOT / "policies" / "cube20_2arm_multi.pt"


def env_table(seconds: float, rounds: int) -> str:
    runs = {}
    for n in (20, 10):
        sc = Scenario(name=f"bench{n}", arms=2, targets=n)
        runs[f"harvest_v0 (n = {n}, m = 2)", "AEC"] = aec_runner(
            lambda sc=sc: harvest_v0.env(scenario=sc)
        )
        runs[f"harvest_v0 (n = {n}, m = 2)", "parallel"] = parallel_runner(
            lambda sc=sc: harvest_v0.parallel_env(scenario=sc)
        )
    try:
        from pettingzoo.classic import connect_four_v3, tictactoe_v3

        runs["tictactoe_v3", "AEC"] = aec_runner(tictactoe_v3.env)
        runs["connect_four_v3", "AEC"] = aec_runner(connect_four_v3.env)
    except ImportError as e:  # pettingzoo[classic] needs pygame
        print(f"(PettingZoo classic envs not measured: {e})", file=sys.stderr)
    best = dict.fromkeys(runs, 0.0)
    for _ in range(rounds):
        for key, run in runs.items():
            best[key] = max(best[key], run(seconds))
    ref = best["harvest_v0 (n = 20, m = 2)", "AEC"]
    lines = ["| env | API | agent-steps/s | ratio to harvest_v0 AEC |", "|---|---|---:|---:|"]
    for (name, api), rate in best.items():
        lines.append(f"| {name} | {api} | {rate:,.0f} | {rate / ref:.2f} |")
    return "\n".join(lines)


def plan_table(repeats: int = 10) -> str:
    from marl_harvest.policies import load_policy
    from marl_harvest.policies.decoding import solve_batched
    from marl_harvest.solvers import get_solver

    solver = get_solver(f"policy:{POLICY}")
    policy = load_policy(POLICY)
    lines = [
        "| targets n (m = 2) | old: batched rollout, ms | new: fast path, ms | speed-up |",
        "|---:|---:|---:|---:|",
    ]
    for n in (20, 50):
        insts = Scenario(name=f"bench{n}", arms=2, targets=n).generate(repeats + 1, 0)

        def batched(i, insts=insts):
            with torch.inference_mode():
                return solve_batched(policy, [insts[i]])[0]

        def fast(i, insts=insts):
            return solver.solve([insts[i]], 0)[0]

        times: dict[str, list[float]] = {"old": [], "new": []}
        batched(repeats)  # warm-up on an instance outside the timed ones
        fast(repeats)
        for i in range(repeats):  # in turns, so a load change hits both alike
            for name, f in (("old", batched), ("new", fast)):
                t0 = time.perf_counter()
                f(i)
                times[name].append(time.perf_counter() - t0)
        t_old, t_new = (statistics.median(times[k]) * 1e3 for k in ("old", "new"))
        lines.append(f"| {n} | {t_old:.1f} | {t_new:.1f} | {t_old / t_new:.1f}x |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="per env and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--skip-envs", action="store_true")
    parser.add_argument("--skip-planning", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if not args.skip_envs:
        print(env_table(args.seconds, args.rounds))
        print()
    if not args.skip_planning:
        print(plan_table())


if __name__ == "__main__":
    main()
