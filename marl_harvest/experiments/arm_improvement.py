"""Thesis Fig 14-16: how much a second arm helps, over a velocity x grasp-time grid.

The same cube test set (10 targets) is solved with one arm and with two, by the multi-agent
policies and by nearest neighbour, at every (v, g) point; the improvement is the ratio of the
mean makespans. The policies were trained at v = 1 m/s, g = 1 s only, so the rest of the grid
measures how they generalise to other time scales.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.experiments.common import (
    Options,
    PolicyRef,
    Runner,
    _pct,
    _policy_method,
    bullets,
    notes_section,
    progress_bar,
    resolve_policies,
)
from marl_harvest.experiments.plotting import heatmaps, png_path, save_figure
from marl_harvest.scenario import Scenario

VELOCITIES = [round(0.1 * k, 1) for k in range(1, 11)]
GRASP_TIMES = [0.5 * k for k in range(10)]

#: Thesis Table 5 (10 targets, v = 1 m/s, g = 1 s): mean makespans, 1 arm and 2 arms.
THESIS_TABLE5 = {"policy": (14.16, 8.03), "nearest_neighbour": (14.25, 8.10)}
THESIS_TABLE5["thesis"] = THESIS_TABLE5["policy"]  # our reproduction of that same policy

#: The thesis's own network with its training (issue 19), 1 arm and 2 arms: a "thesis" row
#: where both files are in the policies folder.
THESIS_POLICIES = ("cube10_1arm_thesis", "cube10_2arm_thesis")


@dataclass
class ArmImprovement:
    """Per method, grids indexed [velocity][grasp time] of mean makespans and improvements."""

    count: int
    velocities: list[float]
    grasp_times: list[float]
    methods: dict[str, tuple[str, str]]  # key -> (1-arm method, 2-arm method)
    one_arm: PolicyRef | None
    two_arm: PolicyRef | None
    results: dict[str, dict[str, np.ndarray]]  # key -> ms1, ms2, improvement, ratio_mean
    difference: np.ndarray  # policy improvement - nearest-neighbour improvement
    relative_2arm: np.ndarray  # policy / nearest-neighbour 2-arm makespan - 1
    invalid: dict[str, int]
    skipped: list[str]

    @property
    def at(self) -> tuple[int, int]:
        """The grid cell of the training point, v = 1 m/s, g = 1 s."""
        return self.velocities.index(1.0), self.grasp_times.index(1.0)

    @property
    def ok(self) -> bool:
        return not any(self.invalid.values())


def compute(opts: Options) -> ArmImprovement:
    """Solve the 1-arm and 2-arm test sets at every grid point."""
    count = opts.n(100, 4)
    vs, gs = ([0.5, 1.0], [0.0, 1.0]) if opts.quick else (VELOCITIES, GRASP_TIMES)
    skipped: list[str] = []
    if opts.policies:
        if len(opts.policies) > 2:
            raise HarvestError(
                "arm_improvement takes --policy ONE_ARM --policy TWO_ARM (or one "
                "shared-decoder policy for both)"
            )
        refs = resolve_policies(opts, [], skipped)
        p1, p2 = refs[0], refs[-1]
    else:
        refs = resolve_policies(opts, ["cube10_1arm_multi", "cube10_2arm_multi"], skipped)
        by = {r.label: r for r in refs}
        p1, p2 = by.get("cube10_1arm_multi"), by.get("cube10_2arm_multi")
        if (p1 is None) != (p2 is None):
            skipped.append("policy heat map needs both the 1-arm and the 2-arm policy: skipped")
            p1 = p2 = None
    for ref, m in ((p1, 1), (p2, 2)):
        if ref is not None and not ref.serves(m):
            raise HarvestError(
                f"{ref.path}: cannot act with {m} arm(s) (trained for "
                f"{ref.n_arms}, per-arm decoders)"
            )
    methods: dict[str, tuple[str, str]] = {"nearest_neighbour": ("nearest_neighbour",) * 2}
    if p1 is not None and p2 is not None:
        methods = {"policy": (_policy_method(p1), _policy_method(p2)), **methods}
    if not opts.policies:  # the thesis's own network, where both of its files are
        th = resolve_policies(opts, THESIS_POLICIES, [])
        if len(th) == 2:
            methods = {"thesis": (_policy_method(th[0]), _policy_method(th[1])), **methods}
        elif th:
            skipped.append(f"the thesis row needs both {' and '.join(THESIS_POLICIES)}: skipped")
    base = {
        m: Scenario(name=f"cube10_{m}arm", arms=m, targets=10).generate(count, opts.seed)
        for m in (1, 2)
    }
    assert all(np.array_equal(a.targets, b.targets) for a, b in zip(base[1], base[2], strict=True))
    runner = Runner(opts.limit(), opts.seed, opts.ray)
    shape = (len(vs), len(gs))
    res: dict[str, dict[str, np.ndarray]] = {
        k: {q: np.full(shape, np.nan) for q in ("ms1", "ms2", "improvement", "ratio_mean")}
        for k in methods
    }
    invalid = {k: 0 for k in methods}
    with progress_bar(len(vs) * 2 * len(methods), "arm_improvement") as bar:
        for i, v in enumerate(vs):
            insts = {
                m: [dataclasses.replace(x, velocity=v, grasp_time=g) for g in gs for x in base[m]]
                for m in (1, 2)
            }
            for key, (meth1, meth2) in methods.items():
                r1 = runner.run(meth1, insts[1])
                bar.update()
                r2 = runner.run(meth2, insts[2])
                bar.update()
                invalid[key] += r1.invalid + r2.invalid
                a = r1.makespans.reshape(len(gs), count)
                b = r2.makespans.reshape(len(gs), count)
                res[key]["ms1"][i] = a.mean(1)
                res[key]["ms2"][i] = b.mean(1)
                res[key]["improvement"][i] = a.mean(1) / b.mean(1) - 1
                res[key]["ratio_mean"][i] = (a / b).mean(1) - 1
    if "policy" in res:
        diff = res["policy"]["improvement"] - res["nearest_neighbour"]["improvement"]
        rel2 = res["policy"]["ms2"] / res["nearest_neighbour"]["ms2"] - 1
    else:
        diff = rel2 = np.full(shape, np.nan)
    return ArmImprovement(count, vs, gs, methods, p1, p2, res, diff, rel2, invalid, skipped)


def report(data: ArmImprovement, opts: Options) -> tuple[str, dict[str, Any]]:
    """The training point against thesis Table 5, the improvement grids, and the notes."""
    res, vs, gs, at = data.results, data.velocities, data.grasp_times, data.at
    spread = "; ".join(
        f"{k}: {100 * (v['ratio_mean'][at] - v['improvement'][at]):+.1f} pp at v = g = 1, "
        f"{100 * np.nanmin(v['ratio_mean'] - v['improvement']):+.1f} to "
        f"{100 * np.nanmax(v['ratio_mean'] - v['improvement']):+.1f} pp over the grid"
        for k, v in res.items()
    )
    notes = bullets(f"""
        - Improvement = mean(makespan, 1 arm) / mean(makespan, 2 arms) - 1 over the test set
          (the same targets for both arm counts): the thesis's 'relative improvement of using
          two arms instead of one', computed from the test-set performance (its Table 5 means:
          14.16 / 8.03 - 1 = 76 %); 100 % is the ideal of two arms twice as fast. The mean of
          per-instance ratios, mean(T1 / T2) - 1, is in the JSON as 'ratio_mean' (the other
          common reading); ratio_mean - improvement is {spread}.
        - The policies were trained at v = 1 m/s, g = 1 s only: every other grid point is
          generalisation. Their observations hold no v or g: targets (position, free / being
          picked / picked), arms (position, zone, busy-until), the acting arm and 'now'. The
          actor uses positions and distances, and busy-until relative to now, of itself and its
          rail neighbours. A 1-arm policy decides only when its arm is idle and has no
          neighbour, so its choices do not depend on v or g at all (the pick order is the same
          at every point; only the timing scales). The 2-arm policy sees its neighbour's
          remaining busy time, whose scale changes with v and g.
        - Time-unit invariance: an action lasts d / v + g = (d + g v) / v, so for a method whose
          choices do not change when all times are scaled (nearest neighbour, and the 1-arm
          policy), makespan(v, g) = makespan(1, g v) / v and the improvement depends on v and g
          only through g v (the grasp time as a travel distance). Only the 2-arm policy, which
          sees absolute remaining busy times, can break this.
        - Difference panel: policy improvement minus nearest-neighbour improvement (percentage
          points). Second figure (thesis Fig 15-16): 2-arm makespans and policy / NN - 1.
    """)
    if "thesis" in res:
        notes += bullets("""
        - thesis: the thesis's own network (Nazari et al.'s pointer network with a GRU decoder,
          marl_harvest/policies/thesis.py), trained with its A2C settings for 1 and for 2 arms
          (policies/cube10_1arm_thesis.pt, cube10_2arm_thesis.pt): our reproduction of the
          thesis's policy, its Table 5 figures in brackets.
        """)
    if gs[0] == 0.0:
        notes.append("g = 0 is the thesis's theoretical edge case (travel only).")
    obj = {
        "velocities": vs,
        "grasp_times": gs,
        "test_set": {
            "scenario": "cube, 10 targets, default homes z = (k + 0.5) / m",
            "instances": data.count,
            "seed": opts.seed,
        },
        "definition": "improvement = mean(T_1arm) / mean(T_2arm) - 1; ratio_mean = "
        "mean(T_1arm / T_2arm) - 1; grids are [velocity index][grasp index]",
        "methods": {k: list(v) for k, v in data.methods.items()},
        "policies": {
            "one_arm": data.one_arm.info() if data.one_arm else None,
            "two_arm": data.two_arm.info() if data.two_arm else None,
        },
        "results": {k: {q: a for q, a in v.items()} for k, v in res.items()},
        "difference_improvement_policy_minus_nn": data.difference,
        "relative_2arm_makespan_policy_vs_nn": data.relative_2arm,
        "point_v1_g1": {
            k: {
                "makespan_1arm": v["ms1"][at],
                "makespan_2arm": v["ms2"][at],
                "improvement": v["improvement"][at],
                "ratio_mean": v["ratio_mean"][at],
                "thesis_table5": THESIS_TABLE5.get(k),
                "thesis_improvement": THESIS_TABLE5[k][0] / THESIS_TABLE5[k][1] - 1,
            }
            for k, v in res.items()
        },
        "invalid_plans": data.invalid,
        "notes": notes,
        "skipped": data.skipped,
    }
    md = [
        f"## arm_improvement (thesis Fig 14-16): {data.count} cube instances (n = 10, seed "
        f"{opts.seed}) per grid point",
        "",
        "### v = 1 m/s, g = 1 s (the training point; thesis Table 5 in brackets)",
        "",
        "| method | makespan 1 arm | makespan 2 arms | improvement | thesis |",
        "|---|---|---|---|---|",
    ]
    for k, v in obj["point_v1_g1"].items():
        t1, t2 = THESIS_TABLE5[k]
        md.append(
            f"| **{k}** | {v['makespan_1arm']:.3f} ({t1}) | {v['makespan_2arm']:.3f} "
            f"({t2}) | **{_pct(v['improvement'], False)}** | "
            f"{_pct(v['thesis_improvement'], False)} |"
        )
    grids = [(f"improvement of 2 arms over 1, {k}", res[k]["improvement"], False) for k in res]
    if "policy" in res:
        grids.append(("policy minus nearest neighbour (percentage points)", data.difference, True))
    for title, grid, signed in grids:
        head = "| v \\ g | " + " | ".join(f"{g:g}" for g in gs) + " |"
        md += ["", f"### {title}", "", head, "|---|" + "---|" * len(gs)]
        for i, v in enumerate(vs):
            cells = []
            for j, _ in enumerate(gs):
                c = f"{100 * grid[i, j]:+.1f}" if signed else f"{100 * grid[i, j]:.1f}"
                cells.append(f"**{c}**" if (i, j) == at else c)
            md.append(f"| {v:g} | " + " | ".join(cells) + " |")
    return "\n".join(md) + notes_section(notes, data.skipped), obj


#: The figures' file names after the experiment's name (``NAME.png``, ``NAME_makespan.png``).
FIGURES = ("", "_makespan")


def figures(data: ArmImprovement, path_prefix: Path) -> list[Path]:
    """Fig 14 (improvement heat maps and their difference) and Fig 15-16 (2-arm makespans)."""
    res, vs, gs, at = data.results, data.velocities, data.grasp_times, data.at
    keys = [k for k in ("policy", "thesis", "nearest_neighbour") if k in res]
    improvement = heatmaps(
        vs,
        gs,
        [(f"{k}: 2 arms vs 1 (%)", 100 * res[k]["improvement"], "viridis") for k in keys]
        + [("policy − NN (percentage points)", 100 * data.difference, "RdBu")],
        at,
        "Improvement of two arms over one, 10 targets (thesis Fig 14)",
    )
    paths = [png_path(path_prefix, suffix) for suffix in FIGURES]
    save_figure(improvement, paths[0])
    makespan = heatmaps(
        vs,
        gs,
        [(f"{k}: 2-arm makespan (s)", res[k]["ms2"], "magma_r") for k in keys]
        + [("policy / NN − 1, 2 arms (%)", 100 * data.relative_2arm, "RdBu_r")],
        at,
        "Two-arm makespan (thesis Fig 15) and policy vs NN (Fig 16)",
    )
    save_figure(makespan, paths[1])
    return paths
