"""Plans at the margins the physical arms need: complete, valid, and how far from the optimum.

    python benchmarks/bench_margins.py [--count 20] [--seed 20261222] [--time-limit 1]
        [--margins 0.06,0.15] [--arms 2,4] [--quick]

Part 1: for each margin and arm count, ``--count`` uniform instances (n = 20, the cube
scenarios' homes and timing, seed ``--seed``: not the seeds of training or validation) are
planned by nearest neighbour, the shipped greedy policy of that arm count
(``policies/cube20_<m>arm_multi.pt``), ``nearest_neighbour+ls`` and the policy's ``+search``
(``--time-limit`` s each). Every plan is checked by the independent validator
(:func:`marl_harvest.problem.validate`). Prints, per cell: valid plans out of count, complete
plans (every target picked), the mean makespan, and the yields the plans hold (docs/rules.md
§5: each is a stall the old rules ended in a deadlock).

Part 2: at margin 0.06, n = 10, m = 2, the exact solver proves the optimum of each instance,
and ``+search`` with ``policies/cube10_2arm_multi.pt`` gets ``--time-limit`` s: the mean and
the worst gap.

Part 3 (``--compare SCENARIO:OLD.pt:NEW.pt,...``): the greedy mean makespan of two policy
files on the same ``--count`` instances of a shipped scenario at margins 0, 0.06 and 0.15, e.g.
a policy before and after ``train --mix-margins`` (an old file from git:
``git show REV:policies/X.pt > /tmp/X_old.pt``). Parts 1 and 2 are skipped then.

``--quick``: two instances and 0.05 s (a check that it runs, not the figures).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_harvest.argtypes import positive_int  # noqa: E402
from marl_harvest.problem import validate  # noqa: E402
from marl_harvest.scenario import Scenario  # noqa: E402
from marl_harvest.solvers import get_solver  # noqa: E402


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",")]


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",")]


def part_one(args: argparse.Namespace) -> None:
    print(f"Part 1: n = 20, {args.count} instances (seed {args.seed}), +search/+ls "
          f"{args.time_limit:g} s each; valid / complete / mean makespan / yields")  # fmt: skip
    print("| margin | arms | method | valid | complete | makespan | yields |")
    print("|---|---|---|---|---|---|---|")
    for margin in args.margins:
        for m in args.arms:
            sc = Scenario(name=f"cube20_{m}arm", arms=m, targets=20, margin=margin)
            insts = sc.generate(args.count, args.seed)
            policy = f"policy:{ROOT / 'policies' / f'cube20_{m}arm_multi.pt'}"
            for method in ("nearest_neighbour", policy, "nearest_neighbour+ls", policy + "+search"):
                solver = get_solver(method, time_limit=args.time_limit)
                plans = [solver.solve([inst], i)[0] for i, inst in enumerate(insts)]
                valid = sum(not validate(i, p) for i, p in zip(insts, plans, strict=True))
                complete = sum(sum(map(len, p.routes)) == 20 for p in plans)
                ms = np.mean([p.makespan for p in plans])
                ylds = sum(sum(map(len, p.yields)) for p in plans)
                name = method.replace(str(ROOT / "policies") + "/", "")
                print(f"| {margin:g} | {m} | {name} | {valid}/{len(insts)} | "
                      f"{complete}/{len(insts)} | {ms:.4f} | {ylds} |", flush=True)  # fmt: skip


def part_two(args: argparse.Namespace) -> None:
    sc = Scenario(name="cube10_2arm", arms=2, targets=10, margin=0.06)
    insts = sc.generate(args.count, args.seed)
    exact = get_solver("exact", time_limit=60.0)
    search = get_solver(
        f"policy:{ROOT / 'policies' / 'cube10_2arm_multi.pt'}+search", time_limit=args.time_limit
    )
    gaps, proven, t0 = [], 0, time.perf_counter()
    for i, inst in enumerate(insts):
        best = exact.solve([inst], i)[0]
        proven += bool(getattr(best, "proven_optimal", False))
        found = search.solve([inst], i)[0]
        assert not validate(inst, found) and not validate(inst, best)
        gaps.append(found.makespan / best.makespan - 1)
    g = 100 * np.array(gaps)
    print(f"\nPart 2: margin 0.06, n = 10, m = 2, {len(insts)} instances: exact proved "
          f"{proven}/{len(insts)}; +search {args.time_limit:g} s: mean gap {g.mean():+.3f} %, "
          f"worst {g.max():+.3f} %, {int((g > 1e-9).sum())} above the optimum "
          f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip


def part_three(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from marl_harvest import data
    from marl_harvest.scenario import load_scenario

    print(f"Part 3: greedy mean makespan, {args.count} instances (seed {args.seed}) per cell")
    print("| scenario | margin | old | new | change |\n|---|---|---|---|---|")
    for item in args.compare.split(","):
        name, old, new = item.split(":")
        base = load_scenario(data.scenario_path(name))
        for margin in (0.0, 0.06, 0.15):
            insts = replace(base, margin=margin).generate(args.count, args.seed)
            ms = []
            for path in (old, new):
                plans = get_solver(f"policy:{path}").solve(insts, 0)
                assert all(not validate(i, p) for i, p in zip(insts, plans, strict=True))
                ms.append(float(np.mean([p.makespan for p in plans])))
            print(f"| {name} | {margin:g} | {ms[0]:.4f} | {ms[1]:.4f} | "
                  f"{100 * (ms[1] / ms[0] - 1):+.2f} % |", flush=True)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=positive_int, default=20)
    ap.add_argument("--seed", type=int, default=20261222)
    ap.add_argument("--time-limit", type=float, default=1.0)
    ap.add_argument("--margins", type=_floats, default=[0.06, 0.15])
    ap.add_argument("--arms", type=_ints, default=[2, 4])
    ap.add_argument("--compare", default="", help="SCENARIO:OLD.pt:NEW.pt,... (part 3 only)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.count, args.time_limit = 2, 0.05
    torch.set_num_threads(1)
    if args.compare:
        part_three(args)
        return
    part_one(args)
    part_two(args)


if __name__ == "__main__":
    main()
