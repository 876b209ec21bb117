"""The learned decision itself (issue 28's goals): greedy decoding of the shipped policies
against the proven optimum, the planner's 5 s plan and nearest neighbour.

    python benchmarks/bench_learned.py [--count 30] [--policies policies] [--baseline DIR]

Prints, for each policy folder (``--policies``, and ``--baseline`` to compare, e.g. the files
before a retraining: ``git show REV:policies/X.pt``), on the same instances (the test seed 0):

1. greedy against the optimum the exact solver proves (``--exact-limit`` s each; unproven
   instances are left out and counted) at n = 10 with m = 2, 3, 4 and n = 20 with m = 2, and
   ``+search`` at 100 ms against it at n = 20, m = 2;
2. greedy against ``+search`` at 5 s (``--planner-s``) at n = 20 with m = 3 and m = 4;
3. ``general_multi`` against nearest neighbour at n = 30 with m = 5 and 6, and against each
   specialist on that specialist's scenario.

One thread; the planner's budgets are wall clock, so run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from marl_harvest.problem import validate
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver
from marl_harvest.solvers.exact import ExactSolver

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "scenarios"

#: (scenario, specialist) of the exact part; cube10_4arm has no specialist of its own.
EXACT_CASES = [("cube10_2arm", "cube10_2arm_multi"), ("cube10_3arm", "cube10_3arm_multi"),
               ("cube10_4arm", "cube20_4arm_multi"), ("cube20_2arm", "cube20_2arm_multi")]  # fmt: skip
PLANNER_CASES = [("cube20_3arm", "cube20_3arm_multi"), ("cube20_4arm", "cube20_4arm_multi")]
GENERAL_SPECIALISTS = [("cube10_2arm", "cube10_2arm_multi"), ("cube10_3arm", "cube10_3arm_multi"),
                       ("cube20_2arm", "cube20_2arm_multi"), ("cube20_3arm", "cube20_3arm_multi"),
                       ("cube20_4arm", "cube20_4arm_multi")]  # fmt: skip


def scenario(name: str):
    path = SCEN / f"{name}.toml"
    if path.is_file():
        return load_scenario(path)
    base, arms = name.split("_")
    return load_scenario(SCEN / "cube10_2arm.toml").sized(int(arms[:-3]), int(base[4:]))


def makespans(method: str, insts, time_limit: float | None = None) -> np.ndarray:
    """One plan per instance (one at a time: a budget is per instance), each validated."""
    solver = get_solver(method, time_limit=time_limit)
    out = []
    for i, inst in enumerate(insts):
        plan = solver.solve([inst], seed=i)[0]
        if validate(inst, plan):
            sys.exit(f"bench_learned: {method} made an invalid plan on instance {i}")
        out.append(plan.makespan)
    return np.array(out)


def gap(a: np.ndarray, ref: np.ndarray) -> str:
    return f"{100 * float(np.mean(a / ref - 1)):+.2f} %"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=30, help="instances per scenario")
    ap.add_argument("--policies", default=str(ROOT / "policies"))
    ap.add_argument("--baseline", default="", help="another policy folder, on the same instances")
    ap.add_argument("--exact-limit", type=float, default=20.0)
    ap.add_argument("--planner-s", type=float, default=5.0)
    ap.add_argument("--parts", default="1,2,3", help="which parts to run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    folders = [("new", Path(args.policies))] + (
        [("baseline", Path(args.baseline))] if args.baseline else []
    )
    parts = set(args.parts.split(","))
    t0 = time.perf_counter()
    if "1" in parts:
        print(f"## 1. greedy against the proven optimum ({args.count} instances, seed 0)")
        exact = ExactSolver(time_limit=args.exact_limit, on_limit="return", progress=False)
        for name, spec in EXACT_CASES:
            insts = scenario(name).generate(args.count, 0)
            opt, proven = [], []
            for inst in insts:
                opt.append(exact.solve([inst])[0].makespan)
                proven.append(bool(exact.last_proven[0]))
            keep = np.array(proven)
            opt_a = np.array(opt)[keep]
            for label, folder in folders:
                for pol in dict.fromkeys([spec, "general_multi"]):
                    g = makespans(f"policy:{folder / (pol + '.pt')}", insts)[keep]
                    line = f"{name} {label} {pol}: greedy {gap(g, opt_a)}"
                    if name == "cube20_2arm" and pol == spec:
                        s = makespans(f"policy:{folder / (pol + '.pt')}+search", insts, 0.1)
                        line += f", +search 100 ms {gap(s[keep], opt_a)}"
                    print(f"  {line} ({int(keep.sum())}/{len(insts)} proven)", flush=True)
    if "2" in parts:
        print(f"## 2. greedy against the planner's {args.planner_s:g} s plan "
              f"({min(args.count, 20)} instances)")  # fmt: skip
        for name, spec in PLANNER_CASES:
            insts = scenario(name).generate(min(args.count, 20), 0)
            for label, folder in folders:
                path = folder / f"{spec}.pt"
                plan = makespans(f"policy:{path}+search", insts, args.planner_s)
                for pol in (spec, "general_multi"):
                    g = makespans(f"policy:{folder / (pol + '.pt')}", insts)
                    print(f"  {name} {label} {pol}: greedy {gap(g, plan)} from "
                          f"{spec}+search {args.planner_s:g} s", flush=True)  # fmt: skip
    if "3" in parts:
        print("## 3. general_multi against nearest neighbour and the specialists (100 instances)")
        for label, folder in folders:
            gen = f"policy:{folder / 'general_multi.pt'}"
            for m in (5, 6):
                insts = scenario(f"cube30_{m}arm").generate(100, 0)
                g, nn = makespans(gen, insts), makespans("nearest_neighbour", insts)
                print(f"  cube30_{m}arm {label}: general {100 * (1 - g.mean() / nn.mean()):.2f} % "
                      "better than nearest neighbour", flush=True)  # fmt: skip
            for name, spec in GENERAL_SPECIALISTS:
                insts = scenario(name).generate(100, 0)
                g = makespans(gen, insts)
                s = makespans(f"policy:{folder / (spec + '.pt')}", insts)
                print(f"  {name} {label}: general {gap(g, s)} from {spec}", flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
