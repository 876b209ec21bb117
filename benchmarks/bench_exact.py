"""Seconds per instance of the exact solver, as a Markdown table (one thread).

Instances come from ``scenarios/cube20_2arm.toml`` (targets uniform in the unit cube, SPEC
timing) with its arm and target counts replaced by each size, so n = 20, m = 2 is that
scenario itself. Each row: mean and max seconds per instance (everything included: incumbent,
tables, search), the mean CPU seconds of this process (the wall time of a loaded machine
overstates it), mean nodes expanded, and how many instances were proven optimal within the
time limit.

    PYTHONPATH=. python benchmarks/bench_exact.py --count 10 --sizes 20x2
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from marl_harvest.problem import validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers.exact import ExactSolver

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "cube20_2arm.toml"
SIZES = "10x2,12x2,14x2,16x2,20x2,10x3,12x3,10x4"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--count", type=int, default=3, help="instances per size")
    p.add_argument("--sizes", default=SIZES, help="comma-separated NxM (targets x arms)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-limit", type=float, default=None, help="seconds per instance")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    base = load_scenario(SCENARIO)
    ExactSolver()  # compile (or load) the kernels outside the timings
    print(f"exact solver, {args.count} instances per size, seed {args.seed}, 1 thread")
    print(f"time limit: {args.time_limit or 'none'} s per instance\n")
    print(
        "| n | m | instances | mean s | max s | mean CPU s | mean nodes | proven | mean makespan |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes.split(","):
        n, m = (int(x) for x in size.lower().split("x"))
        sc = dataclasses.replace(base, arms=m, targets=n, homes=None)
        insts = sc.generate(args.count, seed=args.seed)
        solver = ExactSolver(time_limit=args.time_limit)
        times, cpu, nodes, proven, ms = [], [], [], 0, []
        for inst in insts:
            t0, c0 = time.perf_counter(), time.process_time()
            plan = solver.solve([inst])[0]
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            res = solver.results[0]
            assert validate(inst, plan) == [], "exact returned an invalid plan"
            nodes.append(res.nodes)
            proven += res.optimal
            ms.append(plan.makespan)
        print(
            f"| {n} | {m} | {len(insts)} | {np.mean(times):.2f} | {np.max(times):.2f} | "
            f"{np.mean(cpu):.2f} | {np.mean(nodes):.0f} | {proven}/{len(insts)} | "
            f"{np.mean(ms):.4f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
