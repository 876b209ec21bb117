"""``marl-harvest simulate``: one episode with a method, analytic or in PyBullet, logged.

marl-harvest simulate --scenario S --method M [--seed N] [--log [PATH]] [--plan-out FILE]
                      [--backend pybullet [--gif OUT.gif] [--no-safety-mask]]
marl-harvest simulate --scenario S --method M --seed K --outcome-seed J [--trace FILE]

With ``--outcome-seed`` the episode runs under the scenario's outcome model (its
``[uncertainty]`` table, docs/rules.md §8; without one every grasp succeeds at its nominal
time): the outcomes of instance K come from ``outcome_rng(J, K)``, the same for every method.
Policies (greedy) and decision rules act closed loop; a method that makes a plan (``exact``,
``ortools``, ``+search``, ...) plans on the nominal instance and its plan is executed open
loop (each arm its route, a failed grasp retried at once, the plan's order of conflicting
actions kept). ``--trace`` writes every attempt, which ``validate --trace`` checks.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from typing import Any

from marl_harvest.argtypes import seed, time_limit
from marl_harvest.atomic import OutputGate
from marl_harvest.backends import BACKENDS
from marl_harvest.errors import HarvestError
from marl_harvest.problem import arm_actions, validate, write_plans
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import HarvestSim, follow_plans
from marl_harvest.solvers import get_solver, is_valid_plan_method, method_file


def add_commands(subparsers: Any) -> None:
    s = subparsers.add_parser("simulate", help="run one episode with a method; --log writes MCAP")
    s.add_argument("--scenario", required=True, help="scenario TOML file")
    s.add_argument("--method", required=True, help="a method of 'solve' (e.g. nearest_neighbour)")
    s.add_argument("--seed", type=seed, default=0, help="seed of the instance and the method")
    s.add_argument("--time-limit", type=time_limit, help="seconds for the methods that search")
    s.add_argument(
        "--log",
        nargs="?",
        const="",
        metavar="PATH",
        help="write the episode as MCAP (no PATH: logs/<scenario>_<method>_s<seed>.mcap); with "
        "--backend pybullet the PyBullet episode (logs/<scenario>_<method>_pybullet_s<seed>.mcap)",
    )
    s.add_argument("--plan-out", metavar="FILE", help="also write the plan (plans JSON)")
    s.add_argument(
        "--outcome-seed",
        type=seed,
        help="run under the scenario's outcome model ([uncertainty]), outcomes drawn from this "
        "seed (docs/rules.md §8); analytic backend",
    )
    s.add_argument("--trace", metavar="FILE", help="with --outcome-seed: write the trace (JSON)")
    s.add_argument(
        "--backend",
        choices=BACKENDS,
        default="analytic",
        help="pybullet: also play the episode with SCARA arms in PyBullet (closed loop)",
    )
    s.add_argument("--gif", metavar="OUT.gif", help="pybullet: an animation, a frame per decision")
    s.add_argument(
        "--no-safety-mask",
        action="store_true",
        help="pybullet: let arms take any free target; only the physics keeps them apart",
    )
    s.set_defaults(func=cmd_simulate)


def cmd_simulate(args: argparse.Namespace) -> int:
    from marl_harvest.logging.episodes import default_log_path, play_and_record
    from marl_harvest.logging.layout import layout_beside

    if args.backend != "pybullet" and (args.gif or args.no_safety_mask):  # before the work
        raise HarvestError("--gif and --no-safety-mask need --backend pybullet")
    for flag, value in (("--trace", args.trace), ("--plan-out", args.plan_out)):
        if value is not None and not value.strip():
            raise HarvestError(f"{flag}: an empty path; name the file to write")
    if args.trace and args.outcome_seed is None:
        raise HarvestError("--trace needs --outcome-seed (the trace of a deterministic episode "
                           "is its plan: use --plan-out)")  # fmt: skip
    if args.outcome_seed is not None:
        return _simulate_outcomes(args)
    for wanted, module, package in (
        (args.backend == "pybullet", "pybullet", "pybullet"),
        (bool(args.gif), "PIL", "Pillow"),
    ):
        if wanted and importlib.util.find_spec(module) is None:
            raise HarvestError(
                f"--backend pybullet / --gif: needs {package}, which is not installed"
            )
    scenario = load_scenario(args.scenario)
    # Every output is checked before the work starts, against every input (the scenario, the
    # method's policy file) and against each other.
    gate = OutputGate(args.scenario, method_file(args.method))
    path = None
    if args.log is not None:
        backend = args.backend
        path = args.log or default_log_path(scenario.name, args.method, args.seed, backend=backend)
        gate.check(path, "--log")
        gate.check(layout_beside(path), "--log")
    for flag, out in (("--plan-out", args.plan_out), ("--gif", args.gif)):
        if out:
            gate.check(out, flag)
    solver = get_solver(args.method, args.time_limit)
    if not is_valid_plan_method(solver):
        raise HarvestError(
            f"method {args.method!r} ignores the collision rule, so its plan cannot be played; "
            "choose a method whose plans are valid"
        )
    inst = scenario.generate(1, args.seed)[0]
    t0 = time.perf_counter()
    plan = solver.solve([inst], seed=args.seed)[0]
    t1 = time.perf_counter()
    sim = HarvestSim.from_instances([inst], backend="numpy")
    follow_plans(sim, [plan])
    decisions = sim.decisions(0, raw=True)
    played = sim.plans(plan.solve_time_s)[0]
    t2 = time.perf_counter()
    n = inst.n_targets
    print(
        f"{scenario.name}, seed {args.seed}: {inst.n_arms} arms, {n} targets; method {args.method}"
    )
    for k, route in enumerate(played.routes):
        waits = sum(1 for arm, a, _, _ in decisions if arm == k and a == n)
        slides = len(played.yields_of(k))
        end = max((e for _, e, _, _, _ in arm_actions(inst, k, route, played.yields_of(k))),
                  default=0.0)  # fmt: skip
        order = " ".join(str(pk.target) for pk in route)
        also = f", {slides} yields" if slides else ""
        print(f"  arm_{k}: {len(route)} picks, {waits} waits{also}, done at {end:.3f} s: {order}")
    if [[q.target for q in r] for r in played.routes] != [
        [q.target for q in r] for r in plan.routes
    ]:
        print("  note: the simulator did not reproduce the method's routes; showing what it played")
    violations = validate(inst, played)
    print(
        f"makespan {played.makespan:.4f} s, {'valid' if not violations else 'INVALID'}; "
        f"solve {1e3 * (t1 - t0):.1f} ms, simulate {1e3 * (t2 - t1):.1f} ms"
    )
    for v in violations:
        print(f"  {v}")
    if path is not None and args.backend == "analytic":  # before anything is written
        from marl_harvest.logging.recorder import check_log_length

        check_log_length(played.makespan, path)
    with gate:  # every write below is held to the inputs too
        if args.plan_out:
            write_plans(args.plan_out, args.method, [played])
            print(f"wrote {args.plan_out}")
        frames: list | None = [] if args.gif else None
        out, write_s = play_and_record(
            path, scenario, inst, args.method, played if args.backend == "analytic" else plan,
            backend=args.backend, seed=args.seed, time_limit=args.time_limit,
            safety_mask=not args.no_safety_mask, frames=frames, plan_path=args.plan_out,
            report=lambda ep, wall: _report_physics(args, ep, inst, plan, wall, frames),
        )  # fmt: skip
    if out is not None:
        print(f"wrote {out} ({out.stat().st_size / 1024:.1f} KiB in {1e3 * write_s:.1f} ms)")
        print(f"wrote {layout_beside(out)} (its Foxglove layout)")
    return 0 if not violations else 1


def _report_physics(
    args: argparse.Namespace, ep: Any, inst: Any, plan: Any, wall: float, frames: list | None
) -> None:
    from marl_harvest.backends.control import is_online

    n, decisions = inst.n_targets, ep.sim.decisions(0, raw=True)
    control = "closed loop" if is_online(args.method) else "following its plan's routes"
    print(f"PyBullet ({control}, safety mask {'off' if args.no_safety_mask else 'on'}):")
    ends = {mv.arm: mv.end for mv in ep.record.moves}
    for k, route in enumerate(ep.plan().routes):
        waits = sum(1 for arm, a, _, _ in decisions if arm == k and a == n)
        fails = [mv for mv in ep.record.moves if mv.arm == k and mv.failed]
        print(
            f"  arm_{k}: {len(route)} picks, {waits} waits, {len(fails)} failed moves, "
            f"done at {ends.get(k, 0.0):.3f} s"
        )
    physics_ms = float(ep.sim.makespan[0])
    rec = ep.record
    print(
        f"makespan {physics_ms:.4f} s in PyBullet vs {plan.makespan:.4f} s analytic "
        f"(ratio {physics_ms / plan.makespan:.3f}); {rec.collisions} collisions, {rec.failed} "
        f"failed moves {rec.reasons() or ''}; {'TRUNCATED; ' if ep.truncated else ''}"
        f"{wall:.1f} s wall ({physics_ms / wall:.0f}x real time)"
    )
    if frames is not None:
        from PIL import Image

        from marl_harvest.atomic import atomic_write

        images = [Image.fromarray(f) for f in frames]
        atomic_write(
            args.gif,
            lambda fh: images[0].save(
                fh, format="GIF", save_all=True, append_images=images[1:], duration=200
            ),
            binary=True,
        )
        print(f"wrote {args.gif} ({len(images)} frames)")


def _simulate_outcomes(args: argparse.Namespace) -> int:
    """``--outcome-seed``: one episode under the outcome model (module doc)."""
    from marl_harvest.backends.control import is_online
    from marl_harvest.experiments.uncertainty import closed_loop_policy, closed_loop_rule, open_loop
    from marl_harvest.problem import Uncertainty, draw_outcomes, outcome_rng
    from marl_harvest.traces import validate_trace, write_trace

    if args.backend != "analytic" or args.log is not None or args.plan_out:
        raise HarvestError("--outcome-seed runs the analytic backend and writes --trace only "
                           "(no --backend pybullet, --log or --plan-out)")  # fmt: skip
    scenario = load_scenario(args.scenario)
    gate = OutputGate(args.scenario, method_file(args.method))
    if args.trace:
        gate.check(args.trace, "--trace")
    model = scenario.uncertainty or Uncertainty()
    inst = scenario.generate(1, args.seed)[0]
    luck = [draw_outcomes(model, inst.n_targets, outcome_rng(args.outcome_seed, args.seed))]
    t0 = time.perf_counter()
    if args.method.startswith("policy:") and is_online(args.method):
        sim = closed_loop_policy(args.method.removeprefix("policy:"), [inst], luck)
        how = "closed loop"
    elif is_online(args.method):
        sim = closed_loop_rule(args.method, [inst], luck, args.seed)
        how = "closed loop"
    else:
        solver = get_solver(args.method, args.time_limit)
        if not is_valid_plan_method(solver):
            raise HarvestError(
                f"method {args.method!r} ignores the collision rule, so its plan cannot be "
                "played; choose a method whose plans are valid"
            )
        plan = solver.solve([inst], seed=args.seed)[0]
        sim = open_loop([inst], [plan], luck)
        how = f"its plan (nominal makespan {plan.makespan:.4f} s) open loop"
    wall = time.perf_counter() - t0
    trace = sim.trace(0, meta={"scenario": scenario.name, "method": args.method,
                               "seed": args.seed, "outcome_seed": args.outcome_seed,
                               "uncertainty": model.to_json()})  # fmt: skip
    violations = validate_trace(inst, trace)
    fails = sum(not a.success for a in trace.attempts)
    print(f"{scenario.name}, seed {args.seed}, outcome seed {args.outcome_seed} (grasp failure "
          f"{model.grasp_failure:g}, duration noise {model.duration_noise:g}): method "
          f"{args.method}, {how}")  # fmt: skip
    print(
        f"makespan {trace.makespan:.4f} s; {len(trace.attempts)} attempts, {fails} failed; "
        f"trace {'valid' if not violations else 'INVALID'}; {1e3 * wall:.1f} ms"
    )
    for v in violations:
        print(f"  {v}")
    if args.trace:
        with gate:
            write_trace(args.trace, trace)
        print(f"wrote {args.trace}")
    return 0 if not violations else 1
