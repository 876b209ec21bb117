"""``+search``'s budget split: the default schedule against fixed splits, at equal time.

    python benchmarks/bench_search_schedule.py --scenario cube20_4arm [--count 20] [--seed 1]
        [--budget 1] [--splits 0.2:0.6,0.6:0.7] [--exact]

For ``--count`` instances of a pareto scenario (``marl-harvest experiment pareto``'s names;
seed ``--seed``, default 1, so the pareto test sets, seed 0, are not the ones tuned on), runs
``policy:P+search`` with the default schedule (:meth:`SearchConfig.fractions`) and with each
fixed split ``SAMPLE:SEARCH`` (sampling ends at SAMPLE of the budget, SGBS at SEARCH, the local
search has the rest), and nearest_neighbour+ls, all at ``--budget`` seconds per instance, one
thread, interleaved per instance. Prints a Markdown row per method: the mean gap to the best
plan of the instance over the methods (``--exact``: to the proven optimum, n <= 12) and the mean
and max time. The policy is the one the pareto experiment picks for the scenario.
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

from marl_harvest.experiments.common import Options, resolve_policies  # noqa: E402
from marl_harvest.experiments.pareto import (  # noqa: E402
    POLICIES,
    SCENARIOS,
    load_case,
    pick_policy,
)
from marl_harvest.problem import validate  # noqa: E402
from marl_harvest.solvers.local_search import ImprovedSolver  # noqa: E402
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver  # noqa: E402
from marl_harvest.solvers.policy_search import PolicySearchSolver, SearchConfig  # noqa: E402


def split(text: str) -> tuple[float, float]:
    """``SAMPLE:SEARCH``, two fractions with 0 <= SAMPLE <= SEARCH <= 1."""
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not SAMPLE:SEARCH") from None
    if not 0 <= a <= b <= 1:
        raise argparse.ArgumentTypeError(f"{text!r}: need 0 <= SAMPLE <= SEARCH <= 1")
    return a, b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", required=True, choices=[s[0] for s in SCENARIOS])
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--budget", type=float, default=1.0, help="seconds per instance")
    ap.add_argument(
        "--splits",
        type=lambda t: [split(x) for x in t.split(",")],
        default="0.2:0.2,0.2:0.6,0.6:0.7",
        help="SAMPLE:SEARCH,... (fractions of the budget)",
    )
    ap.add_argument("--exact", action="store_true", help="gaps to the proven optimum")
    args = ap.parse_args()
    if args.count < 1 or not args.budget > 0:
        ap.error("--count must be >= 1 and --budget > 0")
    torch.set_num_threads(1)
    scen, _ = load_case(args.scenario)
    policy = pick_policy(scen, resolve_policies(Options("pareto"), POLICIES, []))
    insts = scen.generate(args.count, args.seed)
    methods: dict[str, object] = {
        "default": PolicySearchSolver(policy.path, time_limit=args.budget),
        "nearest_neighbour+ls": ImprovedSolver(NearestNeighbourSolver(), args.budget),
    }
    for a, b in args.splits:
        cfg = SearchConfig(sample_frac=a, search_frac=b)
        methods[f"split {a:g}:{b:g}"] = PolicySearchSolver(policy.path, args.budget, config=cfg)
    ms = {k: np.zeros(len(insts)) for k in methods}
    ts = {k: np.zeros(len(insts)) for k in methods}
    for i, inst in enumerate(insts):  # interleaved: every method meets the same load
        for k, solver in methods.items():
            t = time.perf_counter()
            plan = solver.solve([inst], seed=i)[0]
            ts[k][i] = time.perf_counter() - t
            if bad := validate(inst, plan):
                raise SystemExit(f"{k}: instance {i}: invalid plan: {bad[0]}")
            ms[k][i] = plan.makespan
    ref, what = np.min(list(ms.values()), axis=0), "the best plan of these methods"
    if args.exact:
        from marl_harvest.solvers.exact import ExactSolver

        ref = np.array([p.makespan for p in ExactSolver(progress=False).solve(insts)])
        what = "the proven optimum"
    default = SearchConfig().fractions(scen.targets, scen.arms)
    print(
        f"{args.scenario} (n = {scen.targets}, m = {scen.arms}), policy `{policy.label}`, "
        f"{args.count} instances, seed {args.seed}, {args.budget:g} s per instance; gap to {what}; "
        f"default split here {default[0]:g}:{default[1]:g}\n"
    )
    print("| method | mean gap | mean time | max time |\n|---|---|---|---|")
    for k in methods:
        gap = 100 * np.mean(ms[k] / ref - 1)
        print(f"| {k} | {gap:+.3f} % | {1e3 * ts[k].mean():.0f} ms | {1e3 * ts[k].max():.0f} ms |")


if __name__ == "__main__":
    main()
