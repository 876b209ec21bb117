"""Beyond the thesis: 1 to 6 arms on 20 targets; what each extra arm buys; one policy for all.

The thesis compares one arm with two; this extends the comparison to m arms on the same
targets (homes recomputed for each m), for the baselines and the policies that can act with
that arm count, relative to one arm (the ideal improvement is m - 1).

When the general policy (``general_multi``: one relative-context decoder trained on a mix of
sizes, the mix its card names) is there, a second part measures it against its goals: each
specialist on the specialist's own scenario, 5 and 6 arms against nearest
neighbour and against nearest_neighbour+ls given the time its sampling takes, and 100 targets
against the 20-target specialist.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marl_harvest.experiments.common import (
    Options,
    PolicyRef,
    Run,
    Runner,
    _pct,
    _policy_method,
    _policy_ref,
    _repaired,
    _trained_tag,
    bullets,
    notes_section,
    progress_bar,
    resolve_policies,
)
from marl_harvest.experiments.plotting import png_path, pyplot, save_figure
from marl_harvest.scenario import Scenario

ARM_COUNTS = [1, 2, 3, 4, 5, 6]
GENERAL = "general_multi"
ARM_POLICIES = [
    "cube20_1arm_multi",
    "cube20_2arm_multi",
    "cube10_3arm_multi",
    "cube20_4arm_multi",
    GENERAL,
]
#: (specialist, arms, targets): the general policy against each on its own scenario.
SPECIALISTS = [
    ("cube10_2arm_multi", 2, 10),
    ("cube10_3arm_multi", 3, 10),
    ("cube20_2arm_multi", 2, 20),
    ("cube20_4arm_multi", 4, 20),
]
UNSEEN = [(5, 20), (5, 30), (6, 20), (6, 30)]  # (arms, targets) beyond the first mix (1-4 arms)
LARGE = (2, 100, "cube20_2arm_multi")  # (arms, targets, the specialist it is compared with)
SAMPLES = "+s8+aug"  # the general policy's sampling on the unseen arm counts (8 x 8 rollouts)
BASELINES = ["nearest_neighbour", "nearest_neighbour+ls", "ortools", "ortools_relaxed"]


@dataclass
class Arms:
    """Per method and arm count: makespan statistics and the improvement over one arm."""

    count: int
    arm_counts: list[int]
    policies: list[PolicyRef]
    methods: list[str]  # the baselines, then the policies' labels
    rows: dict[str, dict[str, Any]]  # method -> one_arm_reference, by_arms, trained
    best_one: float  # the best valid 1-arm mean
    invalid: int
    skipped: list[str]
    general: dict[str, Any] | None = None  # the general policy's goals (see general_goals)

    @property
    def ok(self) -> bool:
        return self.invalid == 0


def compute(opts: Options) -> Arms:
    """Solve a 20-target cube test set for each arm count with every method that serves it."""
    count = opts.n(100, 2)
    ms = [1, 2] if opts.quick else ARM_COUNTS
    skipped: list[str] = []
    refs = resolve_policies(opts, ARM_POLICIES, skipped)
    runner = Runner(opts.limit(), opts.seed, opts.ray)
    methods = BASELINES + [r.label for r in refs]
    res: dict[str, dict[int, Run]] = {k: {} for k in methods}
    tasks = len(ms) * len(BASELINES) + sum(r.serves(m) for r in refs for m in ms)
    with progress_bar(tasks, "arms") as bar:
        for m in ms:
            insts = Scenario(name=f"cube20_{m}arm", arms=m, targets=20).generate(count, opts.seed)
            for k in BASELINES:
                res[k][m] = runner.run(k, insts)
                bar.update()
            for r in refs:
                if r.serves(m):
                    res[r.label][m] = runner.run(_policy_method(r), insts)
                    bar.update()
    dedicated = next((r.label for r in refs if r.n_arms == 1 and 1 in res[r.label]), None)
    valid_one = [res[k][1].mean for k in methods if k != "ortools_relaxed" and 1 in res[k]]
    best_one = min(valid_one) if valid_one else float("nan")
    rows: dict[str, dict[str, Any]] = {}
    for k in methods:
        own = k if 1 in res[k] else (dedicated if k not in BASELINES else None)
        per = {}
        for m, run in res[k].items():
            t1 = res[own][1].mean if own else float("nan")
            per[m] = {
                "mean": run.mean,
                "std": run.std,
                "time_s": run.time_s,
                "invalid": run.invalid,
                "improvement_vs_own_1arm": t1 / run.mean - 1,
                "improvement_vs_best_1arm": best_one / run.mean - 1,
                **_repaired(run),
            }
        ref = next((r for r in refs if r.label == k), None)
        rows[k] = {
            "one_arm_reference": own,
            "by_arms": per,
            "trained": None
            if ref is None
            else {
                "arms": ref.n_arms,
                "targets": ref.trained_targets,
                "shared_decoders": ref.shared,
            },
        }
    invalid = sum(run.invalid for k in methods for run in res[k].values() if k != "ortools_relaxed")
    general = None
    gen = next((r for r in refs if r.label == GENERAL), None)
    if gen is not None and not opts.quick:
        general = general_goals(gen, opts, count, skipped)
        invalid += general.pop("invalid")
    return Arms(count, ms, refs, methods, rows, best_one, invalid, skipped, general)


def general_goals(gen: PolicyRef, opts: Options, count: int, skipped: list[str]) -> dict[str, Any]:
    """The general policy's figures for its goals, on test sets of ``count`` instances."""
    runner = Runner(opts.limit(), opts.seed, opts.ray)
    out: dict[str, Any] = {"specialists": [], "unseen": [], "large": None, "invalid": 0}

    def sets(m: int, n: int):
        return Scenario(name=f"cube{n}_{m}arm", arms=m, targets=n).generate(count, opts.seed)

    def spec_ref(name: str) -> PolicyRef | None:
        path = opts.policies_dir / f"{name}.pt"
        if not path.exists():
            skipped.append(f"{name} (not in {opts.policies_dir})")
            return None
        return _policy_ref(path)

    tasks = len(SPECIALISTS) * 2 + len(UNSEEN) * 4 + 2
    with progress_bar(tasks, "general") as bar:
        for name, m, n in SPECIALISTS:
            ref = spec_ref(name)
            if ref is None:
                continue
            insts = sets(m, n)
            g, s = runner.run(_policy_method(gen), insts), runner.run(_policy_method(ref), insts)
            bar.update(2)
            out["invalid"] += g.invalid + s.invalid
            out["specialists"].append({"specialist": name, "arms": m, "targets": n,
                                       "general": g.mean, "specialist_mean": s.mean,
                                       "gap": g.mean / s.mean - 1})  # fmt: skip
        for m, n in UNSEEN:
            insts = sets(m, n)
            greedy = runner.run(_policy_method(gen), insts)
            nn = runner.run("nearest_neighbour", insts)
            sampled = runner.run(_policy_method(gen, SAMPLES), insts)
            # nearest_neighbour+ls given the time the sampling took per instance
            ls = Runner(max(sampled.time_s, 1e-3), opts.seed).run("nearest_neighbour+ls", insts)
            bar.update(4)
            out["invalid"] += greedy.invalid + nn.invalid + sampled.invalid + ls.invalid
            out["unseen"].append({"arms": m, "targets": n, "general": greedy.mean,
                                  "nearest_neighbour": nn.mean, "sampled": sampled.mean,
                                  "sampled_time_s": sampled.time_s, "nn_ls": ls.mean,
                                  "nn_ls_time_s": ls.time_s,
                                  "gain_vs_nn": 1 - greedy.mean / nn.mean})  # fmt: skip
        m, n, name = LARGE
        ref = spec_ref(name)
        if ref is not None:
            insts = sets(m, n)
            g, s = runner.run(_policy_method(gen), insts), runner.run(_policy_method(ref), insts)
            out["invalid"] += g.invalid + s.invalid
            out["large"] = {"arms": m, "targets": n, "specialist": name, "general": g.mean,
                            "specialist_mean": s.mean, "gap": g.mean / s.mean - 1}  # fmt: skip
        bar.update(2)
    return out


def report(data: Arms, opts: Options) -> tuple[str, dict[str, Any]]:
    """Three tables over m (mean, improvement vs own and vs best 1-arm), then the notes."""
    notes = bullets(f"""
        - Improvement over one arm = mean(T, 1 arm) / mean(T, m arms) - 1 on the same targets
          (the thesis's definition, generalised to m arms; the ideal is m - 1). 'vs own': the
          same method's 1-arm result (for a policy that cannot act with 1 arm, the dedicated
          1-arm policy, as the thesis compares its 1-arm and 2-arm models); 'vs best': the best
          valid 1-arm mean of the table.
        - Homes are the default homes recomputed for each m: (0.5, 0, (k + 0.5) / m).
        - Policies with per-arm decoders act only with the arm count they were trained for.
          Shared-decoder policies with arm ids act with any count up to their table, but an arm
          index at or beyond the trained count uses an arm-id embedding that training never
          updated; {GENERAL} has no arm ids (a relative context: its rail position, its
          neighbours and the free band of heights between them) and serves the arm counts of
          the mix it was trained on (its row names it; from its card) and beyond.
        - nearest_neighbour+ls and ortools: {opts.limit():g} s per instance; ortools_relaxed
          ignores the collision rule (a reference, not a valid plan). Both searches stop at a
          wall-clock limit, so on a loaded machine their results vary slightly run to run.
          Policies decode greedily.
    """)
    ms, rows = data.arm_counts, data.rows
    obj = {
        "arm_counts": ms,
        "test_sets": {"scenario": "cube, 20 targets", "instances": data.count, "seed": opts.seed},
        "time_limit": opts.limit(),
        "policies": [r.info() for r in data.policies],
        "results": rows,
        "best_1arm_mean": data.best_one,
        "invalid_plans": data.invalid,
        "notes": notes,
        "skipped": data.skipped,
        "general_policy": data.general,
    }
    head = "| method | " + " | ".join(f"m = {m}" for m in ms) + " |"
    md = [
        f"## arms (beyond the thesis): {data.count} cube instances, n = 20, seed {opts.seed}",
        "",
    ]
    tables = (
        ("mean", "mean makespan (s)", lambda x: f"{x:.3f}"),
        ("improvement_vs_own_1arm", "improvement over one arm (own)", _pct),
        ("improvement_vs_best_1arm", "improvement over the best 1-arm plan", _pct),
    )
    for key, title, f in tables:
        md += [f"### {title}", "", head, "|---|" + "---|" * len(ms)]
        for k in data.methods:
            by = rows[k]["by_arms"]
            cells = [f(by[m][key]) if m in by else "–" for m in ms]
            md.append(f"| {k}{_trained_tag(data.policies, k)} | " + " | ".join(cells) + " |")
        md.append("")
    if data.general is not None:
        md += _general_tables(data.general, data.count, opts.seed)
    return "\n".join(md) + notes_section(notes, data.skipped), obj


def _general_tables(g: dict[str, Any], count: int, seed: int) -> list[str]:
    """The general policy's goals as three tables."""
    md = [f"### one policy for any rail: `{GENERAL}` ({count} instances per row, seed {seed})",
          "", "Against each specialist on its own scenario (greedy; goal: within 1.5 %):", "",
          "| scenario | specialist | general | specialist's | general vs specialist |",
          "|---|---|---|---|---|"]  # fmt: skip
    for r in g["specialists"]:
        md.append(f"| cube{r['targets']}_{r['arms']}arm | {r['specialist']} | {r['general']:.3f} "
                  f"| {r['specialist_mean']:.3f} | {_pct(r['gap'])} |")  # fmt: skip
    md += ["", f"5 and 6 arms (goal: greedy at least 8 % better than nearest "
           f"neighbour; `{SAMPLES}` at least as good as nearest_neighbour+ls given its time):",
           "", "| arms | targets | nearest neighbour | general (greedy) | gain vs nn | "
           f"general {SAMPLES} | its time / instance | nn+ls in that time |",
           "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in g["unseen"]:
        md.append(f"| {r['arms']} | {r['targets']} | {r['nearest_neighbour']:.3f} | "
                  f"{r['general']:.3f} | {_pct(r['gain_vs_nn'])} | {r['sampled']:.3f} | "
                  f"{r['sampled_time_s'] * 1e3:.0f} ms | {r['nn_ls']:.3f} |")  # fmt: skip
    if g["large"]:
        r = g["large"]
        md += ["", f"{r['targets']} targets, {r['arms']} arms (goal: within 2 % of the 20-target "
               "specialist):", "", "| general | specialist | general vs specialist |",
               "|---|---|---|",
               f"| {r['general']:.3f} | {r['specialist_mean']:.3f} ({r['specialist']}) | "
               f"{_pct(r['gap'])} |"]  # fmt: skip
    return md + [""]


def figures(data: Arms, path_prefix: Path) -> list[Path]:
    """Mean makespan and improvement over one arm against m, with the ideal m - 1."""
    plt = pyplot()
    ms, rows = data.arm_counts, data.rows
    f, axes = plt.subplots(1, 2, figsize=(12, 4.3), dpi=120)
    for i, k in enumerate(data.methods):
        by = rows[k]["by_arms"]
        xs = [m for m in ms if m in by]
        style = dict(marker="o", color=f"C{i}", ls="--" if k in BASELINES else "-")
        axes[0].plot(xs, [by[m]["mean"] for m in xs], label=k, **style)
        axes[1].plot(xs, [100 * by[m]["improvement_vs_own_1arm"] for m in xs], label=k, **style)
    axes[1].plot(ms, [100 * (m - 1) for m in ms], color="k", lw=0.8, ls=":", label="ideal")
    axes[0].set_ylabel("mean makespan (s)")
    axes[1].set_ylabel("improvement over one arm (%)")
    for ax in axes:
        ax.set_xlabel("arms m")
        ax.set_xticks(ms)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    f.suptitle(f"cube, 20 targets, {data.count} instances: more arms", fontsize=11)
    f.tight_layout()
    path = png_path(path_prefix)
    save_figure(f, path)
    return [path]
