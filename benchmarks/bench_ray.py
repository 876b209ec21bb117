"""``--ray`` on this machine: a fixed pareto job on a local Ray with one worker, then two, and
without Ray (``--jobs 1``), in one run; the wall-time ratio and the overhead per task.

    python benchmarks/bench_ray.py [--count 10] [--budgets greedy,0.05] [--scenarios cube10_2arm,cube10_3arm]

The overhead per task is measured twice: the round trip of an empty task (one worker, 200 of
them), and, for the pareto job on one worker, its wall time less the time its tasks spent
solving, per task (starting the workers, shipping instances and results, the driver).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import ray

from marl_harvest.experiments import Options, run_experiment


def _job(args: argparse.Namespace, out: Path, use_ray: bool) -> tuple[float, dict]:
    opts = Options("pareto", count=args.count, out_dir=out, budgets=args.budgets.split(","),
                   scenarios=args.scenarios.split(","), ray="local" if use_ray else None,
                   jobs=None if use_ray else 1)  # fmt: skip
    t0 = time.perf_counter()
    run_experiment(opts)
    return time.perf_counter() - t0, json.loads((out / "pareto.json").read_text())


def _solve_seconds(data: dict) -> tuple[float, int]:
    """Wall seconds the solves took (per instance, as timed inside the tasks), and points."""
    total, points = 0.0, 0
    for case in data["scenarios"]:
        for p in case["points"]:
            total += sum(p["times_s"] or [])
            points += 1
    return total, points


def _empty(x: int) -> int:
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=10)
    ap.add_argument("--budgets", default="greedy,0.05")
    ap.add_argument("--scenarios", default="cube10_2arm,cube10_3arm")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        walls = {}
        local, data = _job(args, Path(tmp) / "local", False)
        for workers in (1, 2):
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)  # fmt: skip
            try:
                if workers == 1:
                    f = ray.remote(num_cpus=1)(_empty)
                    ray.get([f.remote(i) for i in range(20)])  # the worker is up
                    t0 = time.perf_counter()
                    ray.get([f.remote(i) for i in range(200)])
                    empty = (time.perf_counter() - t0) / 200
                walls[workers], data = _job(args, Path(tmp) / f"ray{workers}", True)
            finally:
                ray.shutdown()
    from marl_harvest.experiments.pareto import RAY_CHUNK

    solve, points = _solve_seconds(data)
    tasks = points * -(-args.count // RAY_CHUNK)
    print(f"pareto, {args.count} instances, budgets {args.budgets}, scenarios {args.scenarios}: "
          f"{points} points, {tasks} Ray tasks of up to {RAY_CHUNK} instances")  # fmt: skip
    print(f"without Ray (--jobs 1): {local:.1f} s")
    print(f"local Ray, 1 worker:   {walls[1]:.1f} s")
    print(f"local Ray, 2 workers:  {walls[2]:.1f} s  (2 workers / 1 worker: "
          f"{walls[2] / walls[1]:.2f}x the wall time, a speed-up of {walls[1] / walls[2]:.2f})")
    print(f"overhead per task: {1e3 * empty:.2f} ms (an empty task's round trip); "
          f"{1e3 * (walls[1] - solve) / tasks:.0f} ms per task of the 1-worker job beyond its "
          f"{solve:.1f} s of solves (worker start-up, first calls, shipping, the driver)")


if __name__ == "__main__":
    main()
