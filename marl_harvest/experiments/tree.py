"""Thesis 7.4.2: the realistic apple-tree distribution, 30 apples, 2 arms.

The baselines against the cube-trained policies (as they are, and seeing the tree in the
length unit of its height, an exact change of unit) and the tree-trained ones: whether a
policy trained on the unit cube transfers to a real tree's layout, and what the unit buys.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.experiments.common import (
    REPO,
    Options,
    PolicyRef,
    Run,
    Runner,
    ScaledPolicySolver,
    _policy_method,
    _repaired,
    bullets,
    format_time,
    notes_section,
    progress_bar,
    resolve_policies,
)
from marl_harvest.experiments.plotting import png_path, pyplot, save_figure
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.solvers import Solver

TREE_CUBE_POLICIES = [
    "cube10_2arm_multi",
    "cube10_2arm_single",
    "cube20_2arm_multi",
    "cube20_2arm_single",
]
TREE_POLICIES = ["tree_2arm_multi", "tree_2arm_single"]
BASELINES = ["nearest_neighbour", "nearest_neighbour+ls", "ortools", "ortools_relaxed"]


@dataclass
class Tree:
    """Per method (label): its kind, mean and std makespan, relative makespans and validity."""

    count: int
    scenario: Scenario
    low: np.ndarray  # the test set's target bounding box
    high: np.ndarray
    scale: float  # the '(scaled)' length unit: the largest extent of that box
    centre: np.ndarray
    policies: list[PolicyRef]
    rows: dict[str, dict[str, Any]]
    skipped: list[str]

    @property
    def ok(self) -> bool:
        return all(r["valid"] in ("yes", "bound") for r in self.rows.values())


def compute(opts: Options) -> Tree:
    """Solve the tree test set with the baselines and each policy (cube ones also scaled)."""
    count = opts.n(100, 3)
    scenario = load_scenario(REPO / "scenarios" / "tree_2arm.toml")
    insts = scenario.generate(count, opts.seed)
    skipped: list[str] = []
    refs = resolve_policies(opts, TREE_CUBE_POLICIES + TREE_POLICIES, skipped)
    refs = [r for r in refs if r.serves(scenario.arms) or _skip(skipped, r, scenario.arms)]
    pts = np.concatenate([i.targets for i in insts])
    lo, hi = pts.min(0), pts.max(0)
    scale = float((hi - lo).max())
    centre = (lo + hi) / 2
    runner = Runner(opts.limit(), opts.seed, opts.ray)
    plan: list[tuple[str, str, Solver | str]] = [(k, "baseline", k) for k in BASELINES]
    for r in refs:
        cube = not r.label.startswith("tree")
        plan.append((r.label, "cube policy" if cube else "tree policy", _policy_method(r)))
        if cube:  # the same policy seeing the tree in units of its height range
            inner = runner.solver(_policy_method(r))
            plan.append(
                (
                    f"{r.label} (scaled)",
                    "cube policy, scaled",
                    ScaledPolicySolver(inner, centre, scale),
                )
            )
    runs: dict[str, Run] = {}
    with progress_bar(len(plan), "tree") as bar:
        for label, _, method in plan:
            runs[label] = runner.run(method, insts)
            bar.update()
    nn, ort = runs["nearest_neighbour"].mean, runs["ortools"].mean
    relaxed = runs["ortools_relaxed"].mean
    rows = {
        label: {
            "kind": kind,
            "mean": runs[label].mean,
            "std": runs[label].std,
            "vs_nearest_neighbour": runs[label].mean / nn,
            "vs_ortools": runs[label].mean / ort,
            "vs_ortools_relaxed": runs[label].mean / relaxed,
            "time_s": runs[label].time_s,
            **_repaired(runs[label]),
            "valid": "bound"
            if label == "ortools_relaxed"
            else ("yes" if runs[label].invalid == 0 else f"no ({runs[label].invalid})"),
        }
        for label, kind, _ in plan
    }
    return Tree(count, scenario, lo, hi, scale, centre, refs, rows, skipped)


def _skip(skipped: list[str], r: PolicyRef, m: int) -> bool:
    skipped.append(f"{r.path}: cannot act with {m} arms (per-arm decoders for {r.n_arms})")
    return False


def report(data: Tree, opts: Options) -> tuple[str, dict[str, Any]]:
    """One row per method: makespan, relative makespans, time and validity; then the notes."""
    sc, lo, hi = data.scenario, data.low, data.high
    notes = bullets(f"""
        - Tree test set: {data.count} instances of {sc.name} (seed {opts.seed}), {sc.targets}
          apples; targets span x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f}, z
          {lo[2]:.2f}..{hi[2]:.2f} m; homes {sc.homes.round(3).tolist()}. The cube policies
          were trained on the unit cube with homes (0.5, 0, 0.25 / 0.75) and 10 or 20 targets.
        - n = 30: the networks are size-agnostic (set encoder without positional encoding,
          pointer decoder, mean-pooled graph context), so they run on 30 apples unchanged.
          Coordinates are not normalised anywhere in the model: it sees metres.
        - '(scaled)': the same policy on the same instance in another length unit: points map
          to (p - c) / s + 0.5 with s = {data.scale:.3f} m (the test set's largest target
          extent, the height) and c = {data.centre.round(3).tolist()} (its bounding-box
          centre), velocity and margin divided by s. Every duration, hence every plan and
          makespan, is unchanged (exact, not an approximation); the policy sees the apples'
          heights on [0, 1] and the homes near z = 0.25 / 0.75, y = -0.05, as in training. The
          plan is validated on the original instance.
        - nearest_neighbour+ls and ortools: {opts.limit():g} s per instance; ortools_relaxed
          ignores the collision rule (a reference, not a valid plan). Both searches stop at a
          wall-clock limit, so on a loaded machine their results vary slightly run to run.
          Policies decode greedily.
        - Relative makespan = mean(method) / mean(reference) on the same instances.
    """)
    obj = {
        "scenario": "scenarios/tree_2arm.toml",
        "test_set": {"instances": data.count, "seed": opts.seed, "targets": sc.targets},
        "target_bbox": {"low": lo, "high": hi},
        "scaling": {
            "scale_m": data.scale,
            "centre": data.centre,
            "map": "(p - centre) / scale + 0.5",
        },
        "time_limit": opts.limit(),
        "policies": [r.info() for r in data.policies],
        "results": data.rows,
        "notes": notes,
        "skipped": data.skipped,
    }
    md = [
        f"## tree (thesis 7.4.2): {data.count} apple-tree instances, {sc.targets} apples, "
        f"2 arms, seed {opts.seed}",
        "",
        "| method | kind | makespan (mean ± std) | vs nearest_neighbour | vs ortools | "
        "vs ortools_relaxed | time / instance | valid |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, r in data.rows.items():
        keys = ("vs_nearest_neighbour", "vs_ortools", "vs_ortools_relaxed")
        rel = " | ".join(f"{r[k]:.3f}" for k in keys)
        md.append(
            f"| {label} | {r['kind']} | {r['mean']:.3f} ± {r['std']:.3f} | {rel} | "
            f"{format_time(r['time_s'])} | {r['valid']} |"
        )
    return "\n".join(md) + notes_section(notes, data.skipped), obj


def figures(data: Tree, path_prefix: Path) -> list[Path]:
    """Mean makespan ± std per method, coloured by kind, nearest neighbour as a line."""
    plt = pyplot()
    rows = data.rows
    colours = {
        "baseline": "C7",
        "cube policy": "C0",
        "cube policy, scaled": "C9",
        "tree policy": "C2",
    }
    f, ax = plt.subplots(figsize=(max(7.0, 0.8 * len(rows) + 2), 4.6), dpi=120)
    labels = list(rows)
    ax.bar(
        range(len(labels)),
        [rows[k]["mean"] for k in labels],
        yerr=[rows[k]["std"] for k in labels],
        capsize=3,
        color=[colours[rows[k]["kind"]] for k in labels],
    )
    nn = rows["nearest_neighbour"]["mean"]
    ax.axhline(nn, color="k", lw=0.8, ls="--", label="nearest_neighbour")
    ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("mean makespan (s), ± std")
    ax.set_ylim(
        0.9 * min(rows[k]["mean"] - rows[k]["std"] for k in labels),
        1.05 * max(rows[k]["mean"] + rows[k]["std"] for k in labels),
    )
    ax.set_title(
        f"apple tree, {data.scenario.targets} apples, 2 arms ({data.count} instances); grey: "
        "baselines, blue: cube policies, light blue: scaled, green: tree policies",
        fontsize=9,
    )
    ax.grid(alpha=0.3, axis="y")
    f.tight_layout()
    path = png_path(path_prefix)
    save_figure(f, path)
    return [path]
