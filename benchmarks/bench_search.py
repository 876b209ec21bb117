"""``policy:PATH+search`` against the classical methods at equal time per instance.

    python benchmarks/bench_search.py --scenario scenarios/cube20_2arm.toml \\
        --policy policies/cube20_2arm_multi.pt [--count 20] [--budgets 0.1,1] [--exact]

For ``--count`` instances of the scenario (seed ``--seed``, default 0, the README's test sets
start with these), prints a Markdown table of the mean makespan and the mean wall time per
instance of: nearest_neighbour; nearest_neighbour+ls and ortools at each budget; the policy
greedy; policy+search at each budget. ``--exact`` adds the proven optimum (``exact``, fast
for n = 10) and every row's mean gap to it; otherwise the gap is to the best plan any row
found for the instance. ``--arms`` / ``--targets`` override the scenario's (e.g. n = 10 with
4 arms, for which no scenario file exists). One thread; every plan is validated.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_harvest.problem import validate  # noqa: E402
from marl_harvest.scenario import load_scenario  # noqa: E402
from marl_harvest.solvers import get_solver  # noqa: E402
from marl_harvest.solvers.exact import ExactSolver  # noqa: E402


def run(method: str, instances: list, seed: int, budget: float | None) -> tuple[np.ndarray, float]:
    """Makespans and mean wall time per instance of one method; fails on an invalid plan."""
    solver = get_solver(method, time_limit=budget)
    t0 = time.perf_counter()
    plans = solver.solve(instances, seed=seed)
    dt = (time.perf_counter() - t0) / len(instances)
    for i, (inst, plan) in enumerate(zip(instances, plans, strict=True)):
        if bad := validate(inst, plan):
            raise SystemExit(f"{method}: instance {i}: invalid plan: {bad[0]}")
    return np.array([p.makespan for p in plans]), dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--policy", required=True)
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--budgets", default="0.1,1", help="seconds per instance, comma-separated")
    ap.add_argument("--arms", type=int, help="override the scenario's number of arms")
    ap.add_argument("--targets", type=int, help="override the scenario's number of targets")
    ap.add_argument("--exact", action="store_true", help="gaps to the proven optimum")
    ap.add_argument(
        "--exact-limit", type=float, default=60.0, help="seconds per instance for exact"
    )
    ap.add_argument("--skip", default="", help="methods to leave out, comma-separated")
    args = ap.parse_args()
    torch.set_num_threads(1)

    scen = load_scenario(args.scenario)
    if args.arms or args.targets:
        arms, targets = args.arms or scen.arms, args.targets or scen.targets
        name = f"{scen.name} with n = {targets}, m = {arms}"
        scen = dataclasses.replace(scen, name=name, arms=arms, targets=targets, homes=None)
    instances = scen.generate(args.count, args.seed)
    budgets = [float(b) for b in args.budgets.split(",")]
    pol = f"policy:{args.policy}"
    rows: list[tuple[str, str, float | None]] = [("nearest_neighbour", "nearest_neighbour", None)]
    rows += [(f"nearest_neighbour+ls {b:g} s", "nearest_neighbour+ls", b) for b in budgets]
    rows += [(f"ortools {b:g} s", "ortools", b) for b in budgets]
    rows += [(f"{Path(args.policy).name} greedy", pol, None)]
    rows += [(f"{Path(args.policy).name}+search {b:g} s", f"{pol}+search", b) for b in budgets]
    skip = {s for s in args.skip.split(",") if s}
    rows = [r for r in rows if r[1] not in skip]

    results = {label: run(method, instances, args.seed, b) for label, method, b in rows}
    ref_name = "best found"
    note = ""
    if args.exact:
        exact = ExactSolver(time_limit=args.exact_limit, on_limit="return")
        t0 = time.perf_counter()
        plans = exact.solve(instances)
        t_exact = (time.perf_counter() - t0) / len(instances)
        proven = sum(r.optimal for r in exact.results)
        found = np.min([ms for ms, _ in results.values()], axis=0)
        ref = np.minimum([p.makespan for p in plans], found)  # an unproven one may be beaten
        results["exact"] = (np.array([p.makespan for p in plans]), t_exact)
        ref_name = "exact"
        note = f"\nexact: {proven}/{len(instances)} proven optimal within {args.exact_limit:g} s"
        if proven < len(instances):
            note += " (the others: the best plan of any row is the reference)"
    else:
        ref = np.min([ms for ms, _ in results.values()], axis=0)

    print(
        f"{scen.name}: n = {scen.targets}, m = {scen.arms}, {args.count} instances, "
        f"seed {args.seed}, policy {args.policy}, one thread\n"
    )
    print(f"| method | mean makespan | gap to {ref_name} | time / instance |")
    print("|---|---|---|---|")
    for label, (ms, dt) in results.items():
        gap = 100 * float(np.mean(ms / ref - 1))
        t = f"{dt * 1e3:.2f} ms" if dt < 1 else f"{dt:.2f} s"
        print(f"| {label} | {ms.mean():.4f} | {gap:+.2f} % | {t} |")
    print(note)


if __name__ == "__main__":
    main()
