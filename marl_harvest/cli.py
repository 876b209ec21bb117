"""``marl-harvest``: the command line.

  marl-harvest run                      the main job: plan a seeded apple tree with the shipped
                                        policy, compare, play it in PyBullet, log MCAP, report
  marl-harvest generate --scenario S --count N --seed K --out FILE
  marl-harvest solve --instances F --method M [--time-limit S] [--improve] [--seed K] --out FILE
  marl-harvest evaluate --scenario S [--count 100] [--seed K] [--methods a,b,c]
  marl-harvest validate --instances F --plans P
  marl-harvest bench                    simulator and environment throughput

Bad input (a file, key, instance, arm or action) prints one line naming it and exits 2;
an invalid plan under ``validate`` exits 1.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from marl_harvest.argtypes import (
    ArgumentParser,
    non_negative_int,
    positive_float,
    positive_int,
)
from marl_harvest.evaluation import evaluate, format_table, solve_with_progress, write_results
from marl_harvest.experiments import add_experiment_command
from marl_harvest.main_job import add_command as add_main_job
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
from marl_harvest.solvers import SOLVERS, get_solver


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
    scenario = load_scenario(args.scenario)
    if args.count < 1:
        raise HarvestError(f"--count must be >= 1, got {args.count}")
    instances = scenario.generate(args.count, args.seed)
    write_instances(args.out, instances)
    print(f"wrote {len(instances)} instances of {scenario.name} (seed {args.seed}) to {args.out}")
    return 0


def cmd_solve(args: argparse.Namespace) -> int:
    method = args.method + ("+ls" if args.improve and not args.method.endswith("+ls") else "")
    solver = get_solver(method, args.time_limit, args.samples, args.augment)  # fails early
    instances = read_instances(args.instances)
    plans = solve_with_progress(solver, instances, seed=args.seed)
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
    if Path(args.out_dir).exists() and not Path(args.out_dir).is_dir():
        raise HarvestError(f"--out-dir {args.out_dir}: exists and is not a directory")
    if args.instances:
        instances = read_instances(args.instances)
        name = Path(args.instances).stem
    else:
        scenario = _scenario(args.scenario)
        instances = scenario.generate(args.count, args.seed)
        name = f"{scenario.name}_n{args.count}_s{args.seed}"
    n, m = instances[0].n_targets, instances[0].n_arms
    methods = args.methods.split(",") if args.methods else default_methods(n, m)
    for k in methods:
        get_solver(k)  # fail early on an unknown name
    t0 = time.perf_counter()
    rows, plans, ref = evaluate(instances, methods, seed=args.seed, time_limit=args.time_limit)
    out = Path(args.out_dir) / name
    meta = {"test_set": name, "instances": len(instances), "arms": m, "targets": n,
            "seed": args.seed, "methods": methods, "time_limit": args.time_limit,
            "reference": ref, "command": " ".join(["marl-harvest", *sys.argv[1:]])}  # fmt: skip
    write_results(out, instances, rows, plans, meta)
    print(f"{name}: {len(instances)} instances, {m} arms, {n} targets, seed {args.seed}")
    print(format_table(rows, ref))
    print(
        f"wrote {out}/summary.json, summary.csv, makespans.csv ({time.perf_counter() - t0:.1f} s)"
    )
    return 0 if all(r.valid in ("yes", "bound") for r in rows) else 1


def cmd_validate(args: argparse.Namespace) -> int:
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


def cmd_bench(args: argparse.Namespace) -> int:
    from marl_harvest import benchmark

    if args.policy:
        from marl_harvest.solvers.policy_solver import PolicySolver, check_arm_count

        check_arm_count(PolicySolver(args.policy).policy, args.policy, args.arms, "--arms")
        print(f"greedy inference per instance, m = {args.arms}, {args.count} instances, 1 thread")
        ns = tuple(int(x) for x in (args.solvers or "10,20,50,100").split(","))
        print(benchmark.bench_policy(args.policy, ns, m=args.arms, count=args.count))
        return 0
    if args.training:
        print("training throughput, default config, 1 thread")
        print(benchmark.bench_training(formulation=args.training))
        return 0
    if args.solvers:
        ns = tuple(int(x) for x in args.solvers.split(","))
        print(f"solve time per instance, m = {args.arms}, {args.count} instances per n, 1 thread")
        print(
            benchmark.bench_solvers(ns, m=args.arms, count=args.count, time_limit=args.time_limit)
        )
        return 0
    benchmark.main(batch=args.batch, n=args.targets, m=args.arms, episodes=args.episodes)
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from marl_harvest import train

    summary = train.train(train.config_from_args(args))
    print(f"{summary['updates']} updates in {summary['wall_s']:.0f} s, best validation makespan "
          f"{summary['best_val_makespan']:.4f}; files in {args.out}/")  # fmt: skip
    return 0


def cmd_plot_training(args: argparse.Namespace) -> int:
    from marl_harvest.plots import plot_training

    refs = {}
    for item in args.reference or []:
        name, _, value = item.partition("=")
        try:
            refs[name] = float(value)
        except ValueError:
            raise HarvestError(f"--reference {item!r}: expected NAME=NUMBER") from None
    for run in args.runs:
        if not (Path(run) / "metrics.csv").exists():
            raise HarvestError(f"{run}: no metrics.csv (not a training run folder)")
    labels = args.labels.split(",") if args.labels else None
    print(f"wrote {plot_training(args.runs, args.out, labels, refs)}")
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    from marl_harvest.policies.cards import publish

    dest = publish(args.run, args.name, args.out_dir, args.count)
    print(f"wrote {dest} and its model card {dest.with_suffix('.md')}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="marl-harvest", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    add_main_job(sub)

    g = sub.add_parser("generate", help="write a SPEC instances file from a scenario")
    g.add_argument("--scenario", required=True, help="scenario TOML file")
    g.add_argument("--count", type=int, required=True)
    g.add_argument("--seed", type=non_negative_int, default=0)
    g.add_argument("--out", required=True, help="instances JSON to write")
    g.set_defaults(func=cmd_generate)

    methods = ", ".join(sorted(SOLVERS))
    s = sub.add_parser("solve", help="plan every instance of a file with one method")
    s.add_argument("--instances", required=True)
    s.add_argument("--method", required=True, help=f"{methods}; append +ls for local search")
    s.add_argument(
        "--time-limit", type=positive_float, help="seconds per instance (ortools, exact, +ls)"
    )
    s.add_argument("--improve", action="store_true", help="pass the plans through local search")
    s.add_argument(
        "--samples", type=non_negative_int, default=0, help="policy: best of K sampled rollouts"
    )
    s.add_argument("--augment", action="store_true", help="policy: also decode the 8 symmetries")
    s.add_argument("--seed", type=non_negative_int, default=0)
    s.add_argument("--out", required=True, help="plans JSON to write")
    s.set_defaults(func=cmd_solve)

    e = sub.add_parser("evaluate", help="compare methods on a test set (thesis Tables 5-6)")
    e.add_argument("--scenario", help="scenario TOML (default: SPEC default, 10 targets, 2 arms)")
    e.add_argument("--instances", help="read the test set from a file instead of generating it")
    e.add_argument("--count", type=positive_int, default=100)
    e.add_argument("--seed", type=non_negative_int, default=0)
    e.add_argument("--methods", help="comma-separated (default: all that are fast enough)")
    e.add_argument(
        "--time-limit", type=positive_float, help="seconds per instance (ortools, exact, +ls)"
    )
    e.add_argument("--out-dir", default="logs/evaluate")
    e.set_defaults(func=cmd_evaluate)

    v = sub.add_parser("validate", help="check plans against their instances (exit 1 if invalid)")
    v.add_argument("--instances", required=True)
    v.add_argument("--plans", required=True)
    v.set_defaults(func=cmd_validate)

    b = sub.add_parser("bench", help="print simulator and AEC environment throughput")
    b.add_argument("--batch", type=positive_int, default=1024)
    b.add_argument("--targets", type=positive_int, default=20)
    b.add_argument("--arms", type=positive_int, default=2)
    b.add_argument("--episodes", type=positive_int, default=30, help="AEC episodes per repeat")
    b.add_argument("--solvers", metavar="N,N,...", help="instead: solve times at these n")
    b.add_argument("--count", type=positive_int, default=10, help="instances per n for --solvers")
    b.add_argument("--time-limit", type=positive_float, help="for --solvers: ortools/exact limit")
    b.add_argument("--policy", help="instead: greedy inference time of this policy file")
    b.add_argument("--training", choices=["multi", "single"], help="instead: training speed")
    b.set_defaults(func=cmd_bench)
    t = sub.add_parser("train", help="train a policy (see marl_harvest/train.py)")
    from marl_harvest.train import add_arguments

    add_arguments(t)
    t.set_defaults(func=cmd_train)
    pt = sub.add_parser("plot-training", help="PNG of training curves from run folders")
    pt.add_argument("runs", nargs="+", help="training run folders (with metrics.csv)")
    pt.add_argument("--out", default="docs/training.png")
    pt.add_argument("--labels", help="comma-separated, one per run")
    pt.add_argument("--reference", action="append", help="NAME=MAKESPAN line, repeatable")
    pt.set_defaults(func=cmd_plot_training)
    pb = sub.add_parser("publish", help="copy a run's best policy to policies/ with a model card")
    pb.add_argument("run", help="training run folder")
    pb.add_argument("--name", required=True, help="file name in policies/ (without .pt)")
    pb.add_argument("--out-dir", default="policies")
    pb.add_argument("--count", type=positive_int, default=100, help="test instances (seed 0)")
    pb.set_defaults(func=cmd_publish)
    # Commands of other subsystems register here (one import and one call each).
    from marl_harvest.logging.commands import add_commands as add_logging_commands
    from marl_harvest.sim_to_physics import add_commands as add_physics_commands

    add_logging_commands(sub)
    add_physics_commands(sub)
    add_experiment_command(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (HarvestError, OSError) as e:
        print(f"marl-harvest {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
