"""``generate``, ``solve``, ``evaluate``, ``validate``: instance and plan files in, files out.

marl-harvest generate --scenario S --count N --seed K --out FILE
marl-harvest solve --instances F --method M [--time-limit S] [--improve] [--seed K] --out FILE
marl-harvest evaluate --scenario S [--count 100] [--seed K] [--methods a,b,c]
marl-harvest validate --instances F --plans P
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.argtypes import (
    budget_evals,
    instance_count,
    non_negative_int,
    seed,
    time_limit,
)
from marl_harvest.atomic import OutputGate, safe_file_name
from marl_harvest.evaluation import (
    evaluate,
    format_table,
    results_files,
    solve_with_progress,
    write_results,
)
from marl_harvest.problem import (
    HarvestError,
    Instance,
    Plan,
    read_instances,
    read_plans,
    validate,
    write_instances,
    write_plans,
)
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.solvers import SOLVERS, get_solver, method_file


def _scenario(path: str | None) -> Scenario:
    return Scenario() if path is None else load_scenario(path)


def _summary(instances: Sequence[Instance], plans: Sequence[Plan]) -> dict[str, float]:
    ms = np.array([p.makespan for p in plans])
    bad = sum(1 for i, p in zip(instances, plans, strict=True) if validate(i, p))
    return {
        "mean": float(ms.mean()),
        "std": float(ms.std()),
        "min": float(ms.min()),
        "max": float(ms.max()),
        "invalid": bad,
        "time_ms": 1e3 * float(np.mean([p.solve_time_s for p in plans])),
    }


def cmd_generate(args: argparse.Namespace) -> int:
    gate = OutputGate(args.scenario)
    gate.check(args.out, "--out")
    scenario = load_scenario(args.scenario)
    if args.count < 1:
        raise HarvestError(f"--count must be >= 1, got {args.count}")
    instances = scenario.generate(args.count, args.seed)
    with gate:
        write_instances(args.out, instances)
    print(f"wrote {len(instances)} instances of {scenario.name} (seed {args.seed}) to {args.out}")
    return 0


def cmd_solve(args: argparse.Namespace) -> int:
    method = args.method + ("+ls" if args.improve and not args.method.endswith("+ls") else "")
    gate = OutputGate(args.instances, method_file(method))
    gate.check(args.out, "--out")
    solver = get_solver(  # fails early
        method, args.time_limit, args.samples, args.augment, budget_evals=args.budget_evals
    )
    instances = read_instances(args.instances)
    plans = solve_with_progress(solver, instances, seed=args.seed)
    if getattr(solver, "valid_plans", True):  # only complete, valid plans are written
        for i, (inst, plan) in enumerate(zip(instances, plans, strict=True)):
            if broken := validate(inst, plan):
                raise HarvestError(
                    f"{args.instances}: instance {i}: {method} could not complete a valid plan "
                    f"({broken[0]}); nothing was written"
                )
    with gate:
        write_plans(args.out, method, plans)
    s = _summary(instances, plans)
    print(
        f"{method}: {len(plans)} plans, makespan {s['mean']:.4f} ± {s['std']:.4f}, "
        f"{len(plans) - s['invalid']}/{len(plans)} valid, {s['time_ms']:.2f} ms/instance, "
        f"wrote {args.out}"
    )
    return 0 if s["invalid"] == 0 or not getattr(solver, "valid_plans", True) else 1


#: Methods of ``evaluate`` by default; the exact ones only where they are fast enough.
DEFAULT_METHODS = ["random", "divide", "nearest_neighbour", "ortools", "ortools_relaxed"]


def default_methods(n: int, m: int) -> list[str]:
    out = [k for k in DEFAULT_METHODS if k in SOLVERS]
    if "exact" in SOLVERS and n <= 10 and m <= 2:
        out.append("exact")
    if "relaxed_bound" in SOLVERS and n <= 16 and m <= 2:
        out.append("relaxed_bound")
    return out


def cmd_evaluate(args: argparse.Namespace) -> int:
    gate = OutputGate(args.scenario, args.instances)
    gate.folder(args.out_dir, "--out-dir")
    if args.instances:
        instances = read_instances(args.instances)
        name = safe_file_name(Path(args.instances).stem)
    else:
        scenario = _scenario(args.scenario)
        instances = scenario.generate(args.count, args.seed)
        name = safe_file_name(f"{scenario.name}_n{args.count}_s{args.seed}")
    n, m = instances[0].n_targets, instances[0].n_arms
    methods = args.methods.split(",") if args.methods else default_methods(n, m)
    for k in methods:
        get_solver(k)  # fail early on an unknown name
    gate.add_inputs(*(method_file(k) for k in methods))
    out = Path(args.out_dir) / name  # its files, before the work, against every input
    gate.folder(out, "--out-dir", derived=True)
    files = results_files(methods)
    for file in files:
        gate.check(out / file, "--out-dir")
    twice = next((f for f in files if files.count(f) > 1), None)
    if twice is not None:  # two methods whose labels make one file name
        raise HarvestError(f"--methods: two methods would write {out / twice}; name each once")
    t0 = time.perf_counter()
    if args.resume is not None and not args.resume.strip():
        raise HarvestError("--resume: an empty path; name the folder of the finished tasks")
    rows, plans, ref = evaluate(
        instances,
        methods,
        seed=args.seed,
        time_limit=args.time_limit,
        ray=args.ray,
        resume=Path(args.resume) if args.resume else None,
    )
    meta = {"test_set": name, "instances": len(instances), "arms": m, "targets": n,
            "seed": args.seed, "methods": methods, "time_limit": args.time_limit,
            "reference": ref, "command": " ".join(["marl-harvest", *sys.argv[1:]])}  # fmt: skip
    with gate:
        write_results(out, instances, rows, plans, meta)
    print(f"{name}: {len(instances)} instances, {m} arms, {n} targets, seed {args.seed}")
    print(format_table(rows, ref))
    print(
        f"wrote {out}/summary.json, summary.csv, makespans.csv ({time.perf_counter() - t0:.1f} s)"
    )
    return 0 if all(r.valid in ("yes", "bound") for r in rows) else 1


def cmd_validate(args: argparse.Namespace) -> int:
    if (args.plans is None) == (args.trace is None):
        raise HarvestError("validate: give --plans (with --instances) or --trace")
    if args.trace is not None:
        return _validate_trace(args)
    if args.instances is None:
        raise HarvestError("validate --plans needs --instances")
    instances = read_instances(args.instances)
    method, plans = read_plans(args.plans)
    if len(plans) != len(instances):
        raise HarvestError(
            f"{args.plans}: has {len(plans)} plans, {args.instances} has {len(instances)} instances"
        )
    bad = 0
    for i, (inst, plan) in enumerate(zip(instances, plans, strict=True)):
        violations = validate(inst, plan)
        if violations:
            bad += 1
            for v in violations:
                print(f"plan {i}: {v}")
    ms = np.mean([p.makespan for p in plans])
    print(
        f"{args.plans} ({method or 'unnamed method'}): {len(plans) - bad}/{len(plans)} valid, "
        f"mean makespan {ms:.4f}"
    )
    return 0 if bad == 0 else 1


def _validate_trace(args: argparse.Namespace) -> int:
    """``validate --trace``: the trace's instance from --scenario/--seed or --instances/--index."""
    from marl_harvest.scenario import load_scenario
    from marl_harvest.traces import read_trace, validate_trace

    if (args.scenario is None) == (args.instances is None):
        raise HarvestError("validate --trace: name its instance with --scenario (and --seed) or "
                           "--instances (and --index)")  # fmt: skip
    if args.scenario is not None and args.index is not None:
        raise HarvestError("validate --trace --scenario: --index is for --instances; use --seed")
    if args.instances is not None and args.seed is not None:
        raise HarvestError("validate --trace --instances: --seed is for --scenario; use --index")
    args.seed, args.index = args.seed or 0, args.index or 0
    if args.scenario is not None:
        inst = load_scenario(args.scenario).generate(1, args.seed)[0]
        where = f"{args.scenario} seed {args.seed}"
    else:
        instances = read_instances(args.instances)
        if args.index >= len(instances):
            raise HarvestError(f"--index {args.index}: {args.instances} has {len(instances)} "
                               "instances")  # fmt: skip
        inst, where = instances[args.index], f"{args.instances} instance {args.index}"
    trace = read_trace(args.trace)
    violations = validate_trace(inst, trace)
    for v in violations:
        print(f"{args.trace}: {v}")
    fails = sum(not a.success for a in trace.attempts)
    print(
        f"{args.trace} on {where}: {'valid' if not violations else 'INVALID'}; "
        f"{len(trace.attempts)} attempts ({fails} failed), makespan {trace.makespan:.4f}"
    )
    return 0 if not violations else 1


def add_commands(sub: Any) -> None:
    g = sub.add_parser("generate", help="write an instances file from a scenario")
    g.add_argument("--scenario", required=True, help="scenario TOML file")
    g.add_argument("--count", type=int, required=True)
    g.add_argument("--seed", type=seed, default=0)
    g.add_argument("--out", required=True, help="instances JSON to write")
    g.set_defaults(func=cmd_generate)

    methods = ", ".join(sorted(SOLVERS))
    s = sub.add_parser("solve", help="plan every instance of a file with one method")
    s.add_argument("--instances", required=True)
    s.add_argument("--method", required=True, help=f"{methods}; append +ls for local search")
    s.add_argument(
        "--time-limit",
        type=time_limit,
        help="seconds per instance (ortools, exact, +ls, +search)",
    )
    s.add_argument("--improve", action="store_true", help="pass the plans through local search")
    s.add_argument(
        "--samples", type=non_negative_int, default=0, help="policy: best of K sampled rollouts"
    )
    s.add_argument("--augment", action="store_true", help="policy: also decode the 8 symmetries")
    s.add_argument(
        "--budget-evals",
        type=budget_evals,
        help="+search: simulator evaluations per instance instead of --time-limit (reproducible)",
    )
    s.add_argument("--seed", type=seed, default=0)
    s.add_argument("--out", required=True, help="plans JSON to write")
    s.set_defaults(func=cmd_solve)

    e = sub.add_parser("evaluate", help="compare methods on a test set (thesis Tables 5-6)")
    e.add_argument("--scenario", help="scenario TOML (default: the unit cube, 10 targets, 2 arms)")
    e.add_argument("--instances", help="read the test set from a file instead of generating it")
    e.add_argument("--count", type=instance_count, default=100)
    e.add_argument("--seed", type=seed, default=0)
    e.add_argument("--methods", help="comma-separated (default: all that are fast enough)")
    e.add_argument(
        "--time-limit",
        type=time_limit,
        help="seconds per instance (ortools, exact, +ls, +search)",
    )
    e.add_argument("--out-dir", default="logs/evaluate")
    e.add_argument(
        "--ray",
        nargs="?",
        const="local",
        metavar="ADDRESS",
        help="solve on Ray (pip install 'marl-harvest[ray]'): alone, a local Ray on this "
        "machine's CPUs; 'auto', the cluster `ray start` made; or HOST:PORT of a head",
    )
    e.add_argument(
        "--resume", metavar="DIR", help="--ray: keep each finished task in DIR; skip those there"
    )
    e.set_defaults(func=cmd_evaluate)

    v = sub.add_parser(
        "validate", help="check plans, or a trace, against their instances (exit 1 if invalid)"
    )
    v.add_argument("--instances", help="instances JSON (for --plans, or a --trace's instance)")
    v.add_argument("--plans", help="plans JSON, one plan per instance")
    v.add_argument("--trace", help="a trace JSON (simulate --trace): checked on its instance")
    v.add_argument("--index", type=non_negative_int, default=None,
                   help="--trace --instances: which instance of the file (default 0)")  # fmt: skip
    v.add_argument("--scenario", help="--trace: the instance is this scenario's --seed draw")
    v.add_argument("--seed", type=seed, default=None, help="--trace --scenario: its seed (0)")
    v.set_defaults(func=cmd_validate)
