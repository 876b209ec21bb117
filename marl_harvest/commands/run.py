"""``marl-harvest run``: the main job, start to end, on one seeded apple tree.

1. generate an apple tree (``scenarios/tree_2arm.toml``, seed 0 by default);
2. plan it with the shipped 2-arm multi-agent policy (best of sampled rollouts with the eight
   symmetries), and with ``nearest_neighbour`` and ``ortools`` for comparison; every plan is
   checked by the independent validator;
3. say what the second arm buys: the same apples with one arm (``ortools``, which is a plain
   open TSP there, so OR-Tools is at its best);
4. play the chosen plan in PyBullet (the policy acting closed loop when it is the greedy one,
   else its routes followed) and report the physical makespan and collisions;
5. write the episode (the PyBullet one, or the analytic plan with ``--backend analytic``) as an
   MCAP log under ``logs/`` for Foxglove, and print the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import time
from pathlib import Path
from typing import Any

from marl_harvest import data
from marl_harvest.argtypes import non_negative_int, seed, time_limit
from marl_harvest.atomic import OutputGate, safe_file_name
from marl_harvest.backends import BACKENDS
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Plan, validate, write_plans
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver

DEFAULT_SCENARIO = "tree_2arm"  # shipped with the package (marl_harvest.data)


def _rel(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(p)


def add_commands(subparsers: Any) -> None:
    r = subparsers.add_parser(
        "run", help="the main job: plan a seeded apple tree, compare, simulate, log, report"
    )
    r.add_argument(
        "--scenario", help=f"scenario TOML (default: the shipped {DEFAULT_SCENARIO}.toml)"
    )
    r.add_argument("--seed", type=seed, default=0, help="seed of the tree and the methods")
    r.add_argument(
        "--policy",
        help="trained multi-agent policy (.pt) for the scenario's arm count (default: the "
        "shipped <scenario name>_multi.pt, or nearest_neighbour+ls where none is shipped)",
    )
    r.add_argument(
        "--samples", type=non_negative_int, default=32, help="policy rollouts per symmetry"
    )
    r.add_argument("--time-limit", type=time_limit, default=1.0, help="seconds for ortools")
    r.add_argument(
        "--uncalibrated",
        action="store_true",
        help="plan on the scenario as given, not on its calibrated twin "
        "(<name>_calibrated.toml beside it: v, g and margin fitted to PyBullet)",
    )
    r.add_argument(
        "--backend",
        choices=BACKENDS,
        default="pybullet",
        help="where to play the chosen plan (default pybullet)",
    )
    r.add_argument("--log", default=None, help="MCAP path (default logs/run_<scenario>_s<seed>)")
    r.add_argument("--out-dir", default="logs/run", help="where the plans go")
    r.set_defaults(func=cmd_run)


def _one_arm(inst: Instance) -> Instance:
    """The same apples for a single arm, its home at the middle of the arms' homes."""
    home = inst.homes.mean(0, keepdims=True)
    return dataclasses.replace(inst, homes=home)


def cmd_run(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    gate = OutputGate()
    gate.folder(args.out_dir, "--out-dir")
    if args.backend == "pybullet" and importlib.util.find_spec("pybullet") is None:
        raise HarvestError(
            "--backend pybullet: pybullet is not installed (or use --backend analytic)"
        )
    scenario_path = args.scenario or data.scenario_path(DEFAULT_SCENARIO)
    twin = None if args.uncalibrated else data.calibrated_beside(scenario_path)
    if twin is not None and Path(twin) != Path(scenario_path):
        print(f"planning on the calibrated model {_rel(Path(twin))} (--uncalibrated: on "
              f"{_rel(Path(scenario_path))} itself)")  # fmt: skip
        scenario_path = twin
    scenario = load_scenario(scenario_path)
    backend = args.backend
    base = scenario.name.removesuffix(data.CALIBRATED)  # one policy serves both
    policy = args.policy or data.policy_path(f"{base}_multi")
    if policy is not None and not Path(policy).is_file():
        raise HarvestError(f"--policy {policy}: no such policy file")
    # Every output, before the work, against every input: the scenario and the policy.
    gate.add_inputs(scenario_path, policy)
    default = safe_file_name(
        f"run_{scenario.name}{'_pybullet' if backend == 'pybullet' else ''}_s{args.seed}"
    )
    log = gate.check(Path(args.log) if args.log else Path("logs") / f"{default}.mcap", "--log")
    from marl_harvest.logging.layout import layout_beside

    gate.check(layout_beside(log), "--log")
    out = Path(args.out_dir)
    gate.check(out / "plan.json", "--out-dir")
    inst = scenario.generate(1, args.seed)[0]
    print(
        f"{scenario.name}, seed {args.seed}: {inst.n_targets} apples, {inst.n_arms} arms, "
        f"v = {inst.velocity:g} m/s, g = {inst.grasp_time:g} s, margin {inst.margin:g} m"
    )
    methods = []
    if policy is not None:
        methods.append(f"policy:{_rel(Path(policy))}+s{args.samples}+aug")
    else:
        print(f"note: no policy is shipped for {scenario.name}; planning with nearest_neighbour+ls")
        methods.append("nearest_neighbour+ls")
    methods += ["nearest_neighbour", "ortools"]
    plans: dict[str, Plan] = {}
    print("\n| method | makespan | valid | solve time |\n|---|---|---|---|")
    for m in methods:
        plan = get_solver(m, args.time_limit).solve([inst], seed=args.seed)[0]
        bad = validate(inst, plan)
        plans[m] = plan
        print(
            f"| {m} | {plan.makespan:.3f} s | {'yes' if not bad else f'NO ({len(bad)})'} | "
            f"{1e3 * plan.solve_time_s:.0f} ms |"
        )
        if bad:
            raise HarvestError(f"method {m} made an invalid plan: {bad[0]}")
    print(
        "(ortools: OR-Tools' min-max routes executed under the collision rule, where the arms "
        "wait for each other; see the README)"
    )
    chosen = methods[0]
    plan = plans[chosen]
    with gate:
        write_plans(out / "plan.json", chosen, [plan])
    others = {m: p.makespan for m, p in plans.items() if m != chosen}
    best_other = min(others, key=others.get)
    gain = 100 * (1 - plan.makespan / others[best_other])
    print(f"\nchosen: {chosen}, {gain:+.1f} % against the better baseline ({best_other})")
    for k, route in enumerate(plan.routes):
        print(f"  arm_{k}: {len(route)} picks: {' '.join(str(p.target) for p in route)}")

    single = get_solver("ortools", args.time_limit).solve([_one_arm(inst)], seed=args.seed)[0]
    improvement = 100 * (single.makespan / plan.makespan - 1)
    print(
        f"one arm alone (ortools): {single.makespan:.3f} s, so {inst.n_arms} arms are "
        f"{improvement:.1f} % faster (ideal {100 * (inst.n_arms - 1)} %)"
    )

    from marl_harvest.logging.episodes import play_and_record

    def report(ep: Any, wall: float) -> None:
        phys = float(ep.sim.makespan[0])
        print(
            f"PyBullet: makespan {phys:.3f} s ({phys / plan.makespan:.3f} x analytic), "
            f"{ep.record.collisions} collisions, {ep.record.failed} failed moves, picks per arm "
            f"{[len(r) for r in ep.plan().routes]}, {wall:.1f} s wall"
        )

    with gate:  # the log and its layout are held to the inputs when written, too
        play_and_record(
            log, scenario, inst, chosen, plan, backend=backend, seed=args.seed,
            time_limit=args.time_limit, plan_path=out / "plan.json", report=report,
        )  # fmt: skip
    print(
        f"log ({backend}): {log} ({log.stat().st_size / 1024:.0f} KiB; open it in Foxglove with "
        f"{layout_beside(log)}); plan: {out / 'plan.json'}"
    )
    print(f"done in {time.perf_counter() - t_start:.1f} s")
    return 0
