"""Thesis Fig 18-19: 2-arm policies trained on 10 or 20 targets, evaluated on n = 5..30.

The networks are size-agnostic, so any n runs unchanged; this measures how their makespan
relative to nearest neighbour and to OR-Tools (executed under the collision rule, and relaxed
as the thesis reports it) holds up away from the trained n.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marl_harvest.errors import HarvestError
from marl_harvest.experiments.common import (
    Options,
    PolicyRef,
    Run,
    Runner,
    _policy_method,
    _repaired,
    _trained_tag,
    bullets,
    notes_section,
    progress_bar,
    resolve_policies,
)
from marl_harvest.experiments.plotting import png_path, pyplot, save_figure
from marl_harvest.scenario import Scenario

GEN_NS = [5, 10, 15, 20, 25, 30]
GEN_POLICIES = [
    "cube10_2arm_multi",
    "cube20_2arm_multi",
    "cube10_2arm_single",
    "cube20_2arm_single",
    # The thesis's own network with its A2C training (issue 19); rows only where the files are.
    "cube10_2arm_thesis",
    "cube20_2arm_thesis",
]
BASELINES = ["nearest_neighbour", "ortools", "ortools_relaxed"]
PANELS = [
    ("mean", "mean makespan (s)"),
    ("vs_nearest_neighbour", "relative to nearest_neighbour"),
    ("vs_ortools", "relative to ortools (executed under the collision rule: valid)"),
    ("vs_ortools_relaxed", "relative to ortools_relaxed (collisions ignored: the thesis's)"),
]


@dataclass
class Generalisation:
    """Per method and n: mean, std, time and the makespan relative to each baseline."""

    count: int
    ns: list[int]
    policies: list[PolicyRef]
    methods: list[str]  # the baselines, then the policies' labels
    rows: dict[str, dict[int, dict[str, float]]]
    invalid: int
    skipped: list[str]

    @property
    def ok(self) -> bool:
        return self.invalid == 0


def compute(opts: Options) -> Generalisation:
    """Solve a 2-arm cube test set for every n with the baselines and every policy."""
    count = opts.n(100, 3)
    ns = [5, 10] if opts.quick else GEN_NS
    skipped: list[str] = []
    refs = resolve_policies(opts, GEN_POLICIES, skipped)
    for r in refs:
        if not r.serves(2):
            raise HarvestError(f"{r.path}: cannot act with 2 arms (trained for {r.n_arms})")
    runner = Runner(opts.limit(), opts.seed, opts.ray)
    methods = BASELINES + [r.label for r in refs]
    rows: dict[str, dict[int, dict[str, float]]] = {k: {} for k in methods}
    invalid = 0
    with progress_bar(len(ns) * len(methods), "generalisation") as bar:
        for n in ns:
            insts = Scenario(name=f"cube{n}_2arm", arms=2, targets=n).generate(count, opts.seed)
            runs: dict[str, Run] = {}
            for k in BASELINES:
                runs[k] = runner.run(k, insts)
                bar.update()
            for r in refs:
                runs[r.label] = runner.run(_policy_method(r), insts)
                bar.update()
            for k, run in runs.items():
                invalid += run.invalid
                rows[k][n] = {
                    "mean": run.mean,
                    "std": run.std,
                    "time_s": run.time_s,
                    "vs_nearest_neighbour": run.mean / runs["nearest_neighbour"].mean,
                    "vs_ortools": run.mean / runs["ortools"].mean,
                    "vs_ortools_relaxed": run.mean / runs["ortools_relaxed"].mean,
                    "invalid": run.invalid,
                    **_repaired(run),
                }
    return Generalisation(count, ns, refs, methods, rows, invalid, skipped)


def report(data: Generalisation, opts: Options) -> tuple[str, dict[str, Any]]:
    """One table per panel of the figure (rows: methods, columns: n), then the notes."""
    notes = bullets(f"""
        - Relative makespan = mean(makespan of the method) / mean(makespan of the reference)
          on the same instances; below 1 is better than the reference.
        - ortools: guided local search for {opts.limit():g} s per instance, routes executed
          under the collision rule (valid plans); ortools_relaxed: the same routes back to back
          ignoring collisions (the thesis's OR-Tools figure; not a valid plan, a reference).
          With a wall-clock limit OR-Tools is not reproducible run to run on a loaded machine.
        - The executed ortools plans are often worse than nearest neighbour here: the relaxed
          routes ignore the collision rule, and executing them makes arms wait or needs repairs
          (per-n counts of repaired instances are in the JSON under 'repaired').
        - Policies decode greedily. The networks are size-agnostic (set encoder, pointer
          decoder), so any n runs unchanged.
    """)
    if any(r.decoder == "gru" for r in data.policies):
        notes += bullets("""
        - *_thesis: the thesis's own network (Nazari et al.'s pointer network with its GRU
          decoder, marl_harvest/policies/thesis.py) trained with the thesis's A2C + GAE
          settings (benchmarks/train_thesis.sh): the thesis's Fig 19 model, reproduced on this
          project's instances, homes and collision rule.
        """)
    ns, rows = data.ns, data.rows
    obj = {
        "ns": ns,
        "test_sets": {
            "scenario": "cube, 2 arms, default homes",
            "instances": data.count,
            "seed": opts.seed,
        },
        "time_limit": opts.limit(),
        "policies": [r.info() for r in data.policies],
        "definition": "vs_X = mean(T_method) / mean(T_X) per n",
        "results": rows,
        "invalid_plans": data.invalid,
        "notes": notes,
        "skipped": data.skipped,
    }
    head = "| method | " + " | ".join(f"n = {n}" for n in ns) + " |"
    md = [
        f"## generalisation (thesis Fig 18-19): {data.count} cube instances per n, 2 arms, seed "
        f"{opts.seed}",
        "",
    ]
    for key, title in PANELS:
        md += [f"### {title}", "", head, "|---|" + "---|" * len(ns)]
        for k in data.methods:
            tag = _trained_tag(data.policies, k)
            md.append(f"| {k}{tag} | " + " | ".join(f"{rows[k][n][key]:.3f}" for n in ns) + " |")
        md.append("")
    return "\n".join(md) + notes_section(notes, data.skipped), obj


def figures(data: Generalisation, path_prefix: Path) -> list[Path]:
    """Four panels over n: the mean makespan and the makespan relative to each baseline."""
    plt = pyplot()
    ns, rows = data.ns, data.rows
    f, grid = plt.subplots(2, 2, figsize=(12, 8.4), dpi=120)
    axes = grid.ravel()
    for i, k in enumerate(data.methods):
        style = dict(marker="o", lw=1.6, color=f"C{i}")
        if k in BASELINES:
            style.update(ls="--", marker=None, lw=1.2)
        for ax, (key, _) in zip(axes, PANELS, strict=True):
            # the executed ortools line would squash the others' scale: table only
            hide = k == "ortools" and key in ("vs_nearest_neighbour", "vs_ortools_relaxed")
            if key.removeprefix("vs_") != k and not hide:
                ax.plot(ns, [rows[k][n][key] for n in ns], label=k, **style)
    for r in data.policies:
        for ax in axes:
            if r.trained_targets:
                ax.axvline(r.trained_targets, color="grey", lw=0.6, ls=":")
    for ax, (_, t) in zip(axes, PANELS, strict=True):
        ax.set_xlabel("targets n")
        ax.set_title(t, fontsize=10)
        ax.grid(alpha=0.3)
    for ax in axes[1:]:
        ax.axhline(1.0, color="k", lw=0.8)
    axes[0].legend(fontsize=7)
    f.suptitle(
        "2 arms, cube: generalisation over the number of targets (dotted: trained "
        "n; executed ortools only in its own panels)",
        fontsize=11,
    )
    f.tight_layout()
    path = png_path(path_prefix)
    save_figure(f, path)
    return [path]
