"""Whether every timed method keeps its ``--time-limit``: measured seconds per instance.

    python benchmarks/bench_budgets.py [--count 20] [--budgets 0.01,0.1,1] [--sizes 20,50]
        [--methods a,b] [--seed 0] [--quick]

For each size n (the pareto experiment's cube scenarios with 2 arms: ``cube20_2arm``, and
``cube50_2arm`` built in code), ``--count`` instances (seed ``--seed``) are planned one at a
time by every method at every budget, as ``marl-harvest solve --time-limit S`` would (one
solver per method and budget, built before the timings: its warm-up is not timed, and a full
garbage collection follows the building, as the solver's own constructor does in a process
that builds one). Each call ``solver.solve([instance])`` is timed on the wall clock,
everything included; OR-Tools' routing cache is emptied before each, so every routing is
solved afresh (``ortools`` and ``ortools_relaxed`` would otherwise share one). Prints one
Markdown table: per method and column (n, budget) the mean and max seconds per instance and
the share of instances within the rule of ``marl_harvest/solvers/base.py``, at most
``1.1 * budget + 0.05`` s. A refused budget (``ortools`` below its minimum) shows as
"refused". Runs on one thread, interleaved per instance so that every method meets the same
load; the load average and this process's CPU share (CPU time over wall time of the timed
calls) come with the table, since a loaded machine stretches every time. ``--quick``: one
instance (a check that it runs; the figures need a quiet machine and ``--count 20``).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_harvest.argtypes import non_negative_int, positive_int  # noqa: E402
from marl_harvest.experiments.pareto import load_case  # noqa: E402
from marl_harvest.problem import HarvestError, Instance, validate  # noqa: E402
from marl_harvest.solvers import Solver, get_solver  # noqa: E402
from marl_harvest.solvers.ortools_solver import clear_route_cache  # noqa: E402
from marl_harvest.solvers.policy_search import PolicySearchSolver, SearchConfig  # noqa: E402

POLICY = ROOT / "policies" / "cube20_2arm_multi.pt"
#: Every method that takes a time limit (``marl-harvest solve --help``): the classical ones,
#: ``+ls`` on a constructive, a timed and a learned method, and the learned planner with and
#: without its search (``policy sampled``: sampling on the 8 images for the whole budget).
METHODS = [
    "nearest_neighbour+ls",
    "divide+ls",
    "ortools",
    "ortools_relaxed",
    "ortools+ls",
    "exact",
    "exact+ls",
    "policy+ls",
    "policy+search",
    "policy sampled",
]
BUDGETS = "0.01,0.1,1"
SIZES = {20: "cube20_2arm", 50: "cube50_2arm"}


def within(budget: float) -> float:
    """The most seconds a budget may take: 10 % + 50 ms over it."""
    return 1.1 * budget + 0.05


def make(method: str, budget: float, policy: str) -> Solver:
    if method == "policy sampled":
        only = SearchConfig(sample_frac=1.0, search_frac=1.0, beam=0, polish=0)
        return PolicySearchSolver(policy, time_limit=budget, config=only)
    if method.startswith("policy"):
        method = method.replace("policy", f"policy:{policy}", 1)
    return get_solver(method, time_limit=budget)


def seconds_list(text: str) -> list[float]:
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated seconds") from None
    if not out or not all(0 < x <= 3600 for x in out):
        raise argparse.ArgumentTypeError(f"{text!r}: each budget must be in (0, 3600] seconds")
    return sorted(set(out))


def sizes_list(text: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated sizes") from None
    bad = [n for n in out if n not in SIZES]
    if not out or bad:
        raise argparse.ArgumentTypeError(f"{text!r}: sizes are {', '.join(map(str, SIZES))}")
    return out


def methods_list(text: str) -> list[str]:
    out = [x.strip() for x in text.split(",") if x.strip()]
    bad = [m for m in out if m not in METHODS]
    if not out or bad:
        raise argparse.ArgumentTypeError(f"{', '.join(bad) or text!r}: methods are {METHODS}")
    return out


def _cell(times: list[float] | None, budget: float) -> str:
    if times is None:
        return "refused"
    t = np.array(times)
    share = float(np.mean(t <= within(budget)))
    return f"{_s(t.mean())} / {_s(t.max())}, {share:.0%}"


def _s(x: float) -> str:
    return f"{x * 1e3:.0f} ms" if x < 1 else f"{x:.2f} s"


def run(
    insts: dict[int, list[Instance]],
    methods: list[str],
    budgets: list[float],
    policy: str,
    seed: int,
    tick: Callable[[], None],
) -> tuple[dict[tuple[str, int, float], list[float] | None], float, float]:
    """Seconds per instance of every (method, n, budget); the wall and CPU seconds timed."""
    out: dict[tuple[str, int, float], list[float] | None] = {}
    wall = cpu = 0.0
    for n, group in insts.items():
        solvers: dict[tuple[str, float], Solver | None] = {}
        for m in methods:
            for b in budgets:
                try:
                    solvers[m, b] = make(m, b, policy)
                    out[m, n, b] = []
                except HarvestError:  # refused up front: the method says it cannot keep it
                    solvers[m, b] = None
                    out[m, n, b] = None
        gc.collect()  # what the solvers' building left to collect, before the clocks start
        for i, inst in enumerate(group):  # interleaved: every method meets the same load
            for (m, b), solver in solvers.items():
                if solver is None:
                    continue
                clear_route_cache()
                t0, c0 = time.perf_counter(), time.process_time()
                plan = solver.solve([inst], seed=seed + i)[0]
                dt = time.perf_counter() - t0
                wall, cpu = wall + dt, cpu + time.process_time() - c0
                if m != "ortools_relaxed" and validate(inst, plan):
                    raise SystemExit(f"{m} at {b} s: an invalid plan for instance {i}")
                out[m, n, b].append(dt)
                tick()
    return out, wall, cpu


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=positive_int, default=20, help="instances per size")
    ap.add_argument("--budgets", type=seconds_list, default=seconds_list(BUDGETS))
    ap.add_argument("--sizes", type=sizes_list, default=list(SIZES), help="20 and/or 50")
    ap.add_argument("--methods", type=methods_list, default=METHODS)
    ap.add_argument("--seed", type=non_negative_int, default=0)
    ap.add_argument("--quick", action="store_true", help="one instance per size")
    args = ap.parse_args(argv)
    if args.count > 1000:
        ap.error("--count: at most 1000")
    count = 1 if args.quick else args.count
    torch.set_num_threads(1)
    insts = {n: load_case(SIZES[n])[0].generate(count, args.seed) for n in args.sizes}
    total = len(args.methods) * len(args.budgets) * count * len(args.sizes)
    done = [0]

    def tick() -> None:
        done[0] += 1
        if sys.stderr.isatty():
            print(f"\r{done[0]}/{total} solves", end="", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    out, wall, cpu = run(insts, args.methods, args.budgets, str(POLICY), args.seed, tick)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    cols = [(n, b) for n in args.sizes for b in args.budgets]
    print(
        f"{count} instances per size (seed {args.seed}), one at a time, one thread; policy "
        f"{POLICY.name}; {time.perf_counter() - t0:.0f} s; load average {load}; CPU share "
        f"{cpu / wall:.0%}. Cells: mean / max wall time per instance, and the share within "
        f"1.1 x budget + 50 ms.\n"
    )
    print("| method | " + " | ".join(f"n = {n}, {_s(b)}" for n, b in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for m in args.methods:
        cells = [_cell(out[m, n, b], b) for n, b in cols]
        print(f"| {m} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
