"""The thesis's sim-to-physics experiment (its section 7.4.3), and the duration-model calibration.

  marl-harvest physics-compare --scenario S [--count 20] [--seed 0] [--methods a,b,c]
  marl-harvest calibrate --scenario S [--moves 200] [--encounters 1000] [--seed 0] [--out FILE.toml]

``physics-compare``: for each method, every instance is solved in the analytic model (its plan's
makespan) and played in PyBullet by the method's closed-loop controller
(:mod:`marl_harvest.backends.control`): makespans in both, their ratio, the collisions the physics
detected and the moves it rejected, as a Markdown table (and JSON beside it with ``--out``).

``calibrate``: fit ``d / v + g`` to single-arm moves in PyBullet, and the least margin at which
the physical arms never touch while the rule keeps them that far apart (two-arm encounters,
times a safety factor: :func:`marl_harvest.physics.calibrate.fit_margin`), and write the
calibrated scenario (the same scenario with the fitted velocity, grasp time and margin).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest import data
from marl_harvest.argtypes import (
    instance_count,
    move_count,
    non_negative_float,
    seed,
    time_limit,
)
from marl_harvest.atomic import OutputGate, plain_name
from marl_harvest.backends.control import is_online, play_in_physics
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_TEXT_BYTES, read_file
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.solvers import get_solver, is_valid_plan_method, method_file


@dataclasses.dataclass
class EpisodeOutcome:
    """One instance played by one method, analytically and in physics."""

    method: str
    instance: int
    analytic: float
    physics: float
    collisions: int
    failed: int
    picks: list[int]
    waits: list[int]
    truncated: bool
    wall_s: float
    relaxed: int = 0  # decisions where the safety margin was relaxed to avoid a deadlock

    @property
    def ratio(self) -> float:
        return self.physics / self.analytic


def compare(
    scenario: Scenario,
    methods: Sequence[str],
    count: int = 20,
    seed: int = 0,
    time_limit: float | None = None,
    physics: Any = None,
    progress: bool = True,
) -> list[EpisodeOutcome]:
    """Every method on ``count`` instances (seed ``seed``), analytic and physical."""
    from tqdm import tqdm

    instances = scenario.generate(count, seed)
    out = []
    for method in methods:
        solver = get_solver(method, time_limit)
        if not is_valid_plan_method(solver):
            raise HarvestError(f"method {method!r} ignores the collision rule: it cannot be played")
        plans = solver.solve(instances, seed=seed)
        for i, (inst, plan) in enumerate(
            tqdm(list(zip(instances, plans, strict=True)), desc=method, disable=not progress)
        ):
            t0 = time.perf_counter()
            ep = play_in_physics(scenario, inst, method, seed, time_limit, physics, plan=plan)
            decs = ep.sim.decisions(0)
            n = inst.n_targets
            out.append(
                EpisodeOutcome(
                    method=method,
                    instance=i,
                    analytic=plan.makespan,
                    physics=float(ep.sim.makespan[0]),
                    collisions=ep.record.collisions,
                    failed=ep.record.failed,
                    picks=[len(r) for r in ep.plan().routes],
                    waits=[
                        sum(1 for k, a, _ in decs if k == arm and a == n) for arm in range(ep.m)
                    ],
                    truncated=ep.truncated,
                    wall_s=time.perf_counter() - t0,
                    relaxed=ep.record.relaxed,
                )
            )
            ep.close()
    return out


def format_compare(rows: Sequence[EpisodeOutcome]) -> str:
    lines = [
        "| method | control | analytic makespan | PyBullet makespan | ratio | collisions "
        "| failed picks | relaxed | truncated | wall / episode |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for method in dict.fromkeys(r.method for r in rows):
        rs = [r for r in rows if r.method == method]
        a, p = np.array([r.analytic for r in rs]), np.array([r.physics for r in rs])
        ratio = np.array([r.ratio for r in rs])
        control = "closed loop" if is_online(method) else "follows its plan"
        lines.append(
            f"| {method} | {control} | {a.mean():.3f} ± {a.std():.3f} | {p.mean():.3f} ± "
            f"{p.std():.3f} | {ratio.mean():.3f} | {sum(r.collisions for r in rs)} | "
            f"{sum(r.failed for r in rs)} | {sum(r.relaxed for r in rs)} | "
            f"{sum(r.truncated for r in rs)} | "
            f"{np.mean([r.wall_s for r in rs]):.2f} s |"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------- command line


def add_commands(subparsers: Any) -> None:
    c = subparsers.add_parser(
        "physics-compare", help="makespans of methods analytically and in PyBullet (thesis 7.4.3)"
    )
    c.add_argument("--scenario", help="scenario TOML (default: the shipped tree_2arm.toml)")
    c.add_argument("--count", type=instance_count, default=20, help="instances (default 20)")
    c.add_argument("--seed", type=seed, default=0)
    c.add_argument(
        "--methods",
        help="comma-separated methods; policy files that do not exist are skipped with a note "
        "(default: nearest_neighbour, ortools and the shipped <scenario>_multi.pt, else the "
        "general policy)",
    )
    c.add_argument("--time-limit", type=time_limit, help="seconds per instance for ortools and +ls")
    c.add_argument(
        "--rule-margin",
        type=non_negative_float,
        help="margin of the safety mask in physics (default PhysicsConfig.rule_margin, 0.06 m; "
        "0 keeps the instance's zones; collisions count where the rule and the arms disagree)",
    )
    c.add_argument("--out", help="also write the rows as JSON here")
    c.add_argument(
        "--uncalibrated",
        action="store_true",
        help="plan on the scenario as given, not on its calibrated twin (<name>_calibrated.toml "
        "beside it, when there is one)",
    )
    c.set_defaults(func=cmd_physics_compare)

    k = subparsers.add_parser(
        "calibrate", help="fit d / v + g to PyBullet moves; write the calibrated scenario"
    )
    k.add_argument("--scenario", help="scenario TOML (default: the shipped tree_2arm.toml)")
    k.add_argument("--moves", type=move_count, default=200, help="moves to time")
    k.add_argument(
        "--moves-from",
        choices=("episodes", "random"),
        default="episodes",
        help="episodes (default): the picks of nearest-neighbour episodes in PyBullet, the "
        "moves plans are made of; random: single-arm moves from random points, the others "
        "parked",
    )
    k.add_argument(
        "--encounters",
        type=move_count,
        default=1000,
        help="two-arm encounters the margin is measured on (default 1000)",
    )
    k.add_argument("--seed", type=seed, default=0)
    k.add_argument("--out", help="calibrated scenario TOML (default: print only)")
    k.set_defaults(func=cmd_calibrate)


def _methods(spec: str) -> list[str]:
    out = []
    for m in (s.strip() for s in spec.split(",") if s.strip()):
        path = method_file(m)
        if path is not None and not Path(path).exists():
            print(f"note: {path} does not exist; skipping {m}")
            continue
        out.append(m)
    return out


def cmd_physics_compare(args: argparse.Namespace) -> int:
    source = args.scenario or data.scenario_path("tree_2arm")
    twin = None if args.uncalibrated else data.calibrated_beside(source)
    if twin is not None and Path(twin) != Path(source):
        print(f"planning on the calibrated model {twin} (--uncalibrated: on {source} itself)")
        source = twin
    scenario = load_scenario(source)
    base = scenario.name.removesuffix(data.CALIBRATED)  # one policy serves both
    shipped = data.policy_path(f"{base}_multi") or data.policy_path("general_multi")
    default = "nearest_neighbour,ortools" + (f",policy:{shipped}" if shipped else "")
    methods = _methods(args.methods or default)
    gate = OutputGate(source, *(method_file(m) for m in methods))
    if args.out:  # before the work, against every input
        gate.check(args.out, "--out")
    t0 = time.perf_counter()
    from marl_harvest.physics.world import PhysicsConfig

    config = PhysicsConfig()
    if args.rule_margin is not None:
        config = dataclasses.replace(config, rule_margin=args.rule_margin)
    rows = compare(scenario, methods, args.count, args.seed, args.time_limit, config)
    print(
        f"{scenario.name}: {args.count} instances (seed {args.seed}), PyBullet with the analytic "
        f"rule as safety mask (margin {max(scenario.margin, config.rule_margin):g} m); "
        f"{time.perf_counter() - t0:.0f} s"
    )
    print(format_compare(rows))
    if args.out:
        gate.text(args.out, json.dumps([dataclasses.asdict(r) for r in rows], indent=1) + "\n")
        print(f"wrote {args.out}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from marl_harvest.physics.calibrate import calibrate, fit_margin
    from marl_harvest.physics.world import PhysicsConfig, PhysicsWorld

    source = args.scenario or str(data.scenario_path("tree_2arm"))
    gate = OutputGate(source)
    if args.out:
        gate.check(args.out, "--out")
        plain_name(Path(args.out).stem, f"--out {args.out}: the calibrated scenario's name")
    scenario = load_scenario(source)
    inst = scenario.generate(1, args.seed)[0]
    t0 = time.perf_counter()

    def world() -> PhysicsWorld:
        return PhysicsWorld(inst, PhysicsConfig(), skeleton=inst.skeleton)

    if args.moves_from == "episodes":
        from marl_harvest.backends.control import episode_moves

        cal = episode_moves(scenario, args.moves, args.seed, progress=True)
        what = "picks of nearest-neighbour episodes"
    else:
        cal = calibrate(world, args.moves, args.seed)
        what = "single-arm moves"
    print(
        f"{scenario.name}: {args.moves} {what} in PyBullet "
        f"({time.perf_counter() - t0:.0f} s): duration = d / {cal.velocity:.4f} + "
        f"{cal.grasp_time:.4f}  "
        f"(R^2 {cal.r2:.4f}, mean abs error "
        f"{cal.mae:.4f} s, mean rel error {100 * cal.mre:.2f} %); scenario has v = "
        f"{scenario.velocity:g}, g = {scenario.grasp_time:g}"
    )
    fit = None
    if inst.n_arms > 1:  # one arm meets nobody: its margin stays
        t0 = time.perf_counter()
        fit = fit_margin(world, args.encounters, args.seed, progress=True)
        print(
            f"{scenario.name}: {fit.encounters} two-arm encounters ({time.perf_counter() - t0:.0f}"
            f" s, {fit.touching} touching at equal heights): the arms touch up to "
            f"{fit.touch:.4f} m apart in height; margin = {fit.safety:g} x that = "
            f"{fit.margin:g} m; scenario has margin {scenario.margin:g}"
        )
    if args.out:
        with gate:
            write_calibrated_scenario(source, args.out, cal, fit, what, args.moves_from)
        print(f"wrote {args.out}")
    return 0


def write_calibrated_scenario(
    src: str,
    out: str,
    cal: Any,
    fit: Any = None,
    what: str = "single-arm moves",
    moves_from: str = "random",
) -> None:
    """Copy the scenario TOML with velocity and grasp_time replaced by the fit ``cal``, and the
    margin raised to the fitted one ``fit.margin`` (a :class:`MarginFit`; None keeps it), so
    plans made on it keep the physical arms apart."""
    text = read_file(src, MAX_TEXT_BYTES, "a scenario").decode("utf-8", errors="replace")
    lines, done = [], set()
    has_dwell = any(ln.split("=")[0].strip() == "physics_dwell" for ln in text.splitlines())
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        if key == "name":
            line = f'name = "{Path(out).stem}"'
        elif key in ("velocity", "grasp_time"):
            if key == "grasp_time" and not has_dwell:  # the fit replaces the model's g only
                dwell = float(line.split("=")[1].split("#")[0])
                lines.append(f"physics_dwell = {dwell:g}  # PyBullet's grasp hold (s), as in {src}")
            line = f"{key} = {cal.velocity if key == 'velocity' else cal.grasp_time:.6g}"
            done.add(key)
        elif key == "margin":
            if fit is not None:
                line = f"margin = {max(float(line.split('=')[1].split('#')[0]), fit.margin):g}"
            done.add(key)
        lines.append(line)
    if done != {"velocity", "grasp_time", "margin"}:
        raise HarvestError(f"{src}: needs velocity, grasp_time and margin lines to calibrate")
    if fit is None:
        why = "margin kept (one arm)"
    else:
        why = (
            f"margin at least {fit.margin:g} m =\n# {fit.safety:g} (safety factor) x "
            f"{fit.touch:.4f} m, the largest height difference at which the arms touched in "
            f"{fit.encounters} two-arm encounters"
        )
    head = (
        f"# Calibrated against PyBullet by `marl-harvest calibrate --scenario {src} --moves-from "
        f"{moves_from} --out {out}`:\n# d / v + g fit to {len(cal.durations)} timed {what}, "
        f"R^2 {cal.r2:.4f}, mean abs error "
        f"{cal.mae:.4f} s; {why}.\n"
    )
    OutputGate(src).text(out, head + "\n".join(lines) + "\n")  # never over its source
