"""The thesis's section-7 experiments (and one beyond it), one command each.

``marl-harvest experiment NAME [--count N] [--seed K] [--quick] [--out-dir D] [--policy P]``

* ``arm_improvement`` (thesis Fig 14-16): improvement of two arms over one on a velocity x
  grasp-time grid, for the multi-agent policy and nearest neighbour.
* ``generalisation`` (Fig 18-19): 2-arm policies trained on 10 or 20 targets, evaluated on
  n = 5..30, relative to nearest neighbour and OR-Tools.
* ``inference_time`` (Fig 20): seconds per instance against n, one CPU thread.
* ``tree`` (7.4.2): the apple-tree distribution, baselines against cube- and tree-trained
  policies (the cube ones as they are and with the exact change of length unit).
* ``arms`` (beyond the thesis): 1-4 arms on 20 targets.

Each writes ``NAME.png`` (and sometimes a second figure), ``NAME.json`` and ``NAME.md`` into
``--out-dir`` (default ``docs/experiments``), atomically, and prints the Markdown. Instances
and solvers are seeded (``--seed``, default 0, the thesis's test-set seed); the seeds, the
definitions and the skipped policies are recorded in the JSON. Policies the experiment uses by
default that are not (yet) in ``policies/`` are skipped with a note, so the command works as
policies land; a policy named with ``--policy`` that is missing is an error (exit 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from marl_harvest.atomic import atomic_text, atomic_write
from marl_harvest.evaluation import solve_with_progress
from marl_harvest.problem import HarvestError, Instance, Plan, validate
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.solvers import Solver, get_solver, is_valid_plan_method

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT_DIR = "docs/experiments"

#: Thesis Table 5 (10 targets, v = 1 m/s, g = 1 s): mean makespans, 1 arm and 2 arms.
THESIS_TABLE5 = {"policy": (14.16, 8.03), "nearest_neighbour": (14.25, 8.10)}


# ----------------------------------------------------------------------------- options


@dataclass
class Options:
    """What every experiment takes from the command line (resolved defaults)."""

    name: str
    count: int | None = None  # instances per point; None: the experiment's default
    seed: int = 0
    quick: bool = False
    out_dir: Path = Path(DEFAULT_OUT_DIR)
    time_limit: float | None = None  # None: 1 s (0.05 s with --quick)
    policies: list[str] | None = None  # --policy, explicit: missing ones are errors
    policies_dir: Path = REPO / "policies"

    def n(self, default: int, quick: int) -> int:
        if self.count is not None:
            if self.count < 1:
                raise HarvestError(f"--count must be >= 1, got {self.count}")
            return self.count
        return quick if self.quick else default

    def limit(self) -> float:
        if self.time_limit is not None:
            if not self.time_limit > 0:
                raise HarvestError(f"--time-limit must be > 0, got {self.time_limit}")
            return self.time_limit
        return 0.05 if self.quick else 1.0


@dataclass
class Output:
    """An experiment's numbers, its Markdown report and its figures (name -> draw)."""

    data: dict[str, Any]
    markdown: str
    figures: dict[str, Callable[[], Any]] = field(default_factory=dict)
    ok: bool = True  # False if a method that should make valid plans made an invalid one


# ----------------------------------------------------------------------------- policies


def _show(path: Path) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


@dataclass
class PolicyRef:
    label: str  # file stem, e.g. cube10_2arm_multi
    path: str
    formulation: str
    n_arms: int  # arms it was trained with
    shared: bool  # one decoder for every arm (serves any arm count up to max_arms)
    max_arms: int
    trained_targets: int | None  # from the model card's scenario, when there is one
    trained_scenario: str | None

    def serves(self, m: int) -> bool:
        """Whether the network can act with ``m`` arms (per-arm decoders need exactly theirs)."""
        return m <= self.max_arms if self.shared else m == self.n_arms

    def info(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _policy_ref(path: Path) -> PolicyRef:
    from marl_harvest.policies import load_policy

    cfg = load_policy(str(path)).cfg
    card = path.with_suffix(".json")
    scenario, targets = None, None
    if card.exists():
        scenario = json.loads(card.read_text(encoding="utf-8")).get("scenario")
        sc_path = REPO / scenario if scenario else None
        if sc_path is not None and sc_path.exists():
            targets = load_scenario(sc_path).targets
    shared = cfg.share_decoders or cfg.formulation == "single"
    return PolicyRef(path.stem, _show(path), cfg.formulation, cfg.n_arms, shared, cfg.max_arms,
                     targets, scenario)  # fmt: skip


def resolve_policies(opts: Options, defaults: Sequence[str], skipped: list[str]) -> list[PolicyRef]:
    """The policies to run: ``--policy`` paths (missing: HarvestError, exit 2) or the
    experiment's default names in ``policies_dir`` (missing: skipped with a note)."""
    if opts.policies:
        out = []
        for p in opts.policies:
            path = Path(p)
            if not path.exists():
                raise HarvestError(f"{p}: policy file not found (named with --policy)")
            out.append(_policy_ref(path))
        return out
    out = []
    for name in defaults:
        path = opts.policies_dir / f"{name}.pt"
        if path.exists():
            out.append(_policy_ref(path))
        else:
            skipped.append(f"{_show(path)}: not present (yet), skipped")
    return out


# ----------------------------------------------------------------------------- running


@dataclass
class Run:
    """One method on one set of instances."""

    makespans: np.ndarray
    time_s: float  # mean seconds per instance
    invalid: int  # plans the validator rejects (counted only for methods that claim validity)
    plans: list[Plan]
    stats: dict[str, int] = field(default_factory=dict)  # e.g. ortools: routes repaired

    @property
    def mean(self) -> float:
        return float(self.makespans.mean())

    @property
    def std(self) -> float:
        return float(self.makespans.std())


class Runner:
    """Solvers built once per name and reused; every run validated."""

    def __init__(self, time_limit: float, seed: int) -> None:
        self.time_limit = time_limit
        self.seed = seed
        self._solvers: dict[str, Solver] = {}

    def solver(self, method: str) -> Solver:
        if method not in self._solvers:
            self._solvers[method] = get_solver(method, self.time_limit)
        return self._solvers[method]

    def run(self, method: str | Solver, instances: Sequence[Instance]) -> Run:
        solver = self.solver(method) if isinstance(method, str) else method
        plans = solve_with_progress(solver, instances, self.seed)
        bad = 0
        if is_valid_plan_method(solver):
            bad = sum(1 for i, p in zip(instances, plans, strict=True) if validate(i, p))
        return Run(
            makespans=np.array([p.makespan for p in plans], dtype=np.float64),
            time_s=float(np.mean([p.solve_time_s for p in plans])),
            invalid=bad,
            plans=plans,
            stats=dict(getattr(solver, "stats_total", None) or {}),
        )


def _bar(total: int, desc: str) -> tqdm:
    return tqdm(total=total, desc=desc, unit="run", file=sys.stderr,
                disable=not sys.stderr.isatty())  # fmt: skip


def _policy_method(ref: PolicyRef, suffix: str = "") -> str:
    return f"policy:{ref.path}{suffix}"


class ScaledPolicySolver:
    """A policy run on the same instance in another length unit, so it sees targets in
    about the unit cube it was trained on.

    Every point (homes and targets) maps to ``(p - centre) / scale + 0.5`` and the velocity
    and margin are divided by ``scale``: every action's duration, every zone comparison and
    hence every plan and makespan are unchanged, so the plan found on the scaled instance is
    a plan of the original one (the validator checks it on the original).
    """

    batched = True
    valid_plans = True

    def __init__(self, inner: Solver, centre: np.ndarray, scale: float) -> None:
        self.inner = inner
        self.centre = np.asarray(centre, dtype=np.float64)
        self.scale = float(scale)
        self.name = f"{inner.name} (scaled x1/{self.scale:.3g})"

    def scaled(self, inst: Instance) -> Instance:
        def f(p: np.ndarray) -> np.ndarray:
            return (p - self.centre) / self.scale + 0.5

        return Instance(f(inst.homes), f(inst.targets), inst.velocity / self.scale,
                        inst.grasp_time, inst.margin / self.scale)  # fmt: skip

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        return self.inner.solve([self.scaled(i) for i in instances], seed=seed)


# ----------------------------------------------------------------------------- output


def _clean(x: Any) -> Any:
    """JSON-safe: numpy to Python, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(float(x)) else None
    return x


def _save_figure(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    atomic_write(path, lambda f: fig.savefig(f, format="png"), binary=True)
    plt.close(fig)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _machine() -> dict[str, Any]:
    import torch

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "platform": platform.platform(), "python": platform.python_version(),
            "load_average_at_start": list(load) if load else None}  # fmt: skip


def _ms(t: float) -> str:
    return f"{t * 1e3:.3g} ms" if t < 1 else f"{t:.3g} s"


def _pct(x: float | None, signed: bool = True) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    return f"{100 * x:+.1f} %" if signed else f"{100 * x:.1f} %"


def _command(opts: Options) -> str:
    parts = ["marl-harvest", "experiment", opts.name, "--seed", str(opts.seed)]
    if opts.count is not None:
        parts += ["--count", str(opts.count)]
    if opts.quick:
        parts.append("--quick")
    if opts.time_limit is not None:
        parts += ["--time-limit", f"{opts.time_limit:g}"]
    for p in opts.policies or []:
        parts += ["--policy", p]
    if opts.policies_dir != REPO / "policies":
        parts += ["--policies-dir", _show(opts.policies_dir)]
    if opts.out_dir != Path(DEFAULT_OUT_DIR):
        parts += ["--out-dir", str(opts.out_dir)]
    return " ".join(parts)


# ----------------------------------------------------------------------------- 1. arm improvement

VELOCITIES = [round(0.1 * k, 1) for k in range(1, 11)]
GRASP_TIMES = [0.5 * k for k in range(10)]


def arm_improvement(opts: Options) -> Output:
    """Thesis Fig 14-16: how much a second arm helps, over velocity x grasp time."""
    count = opts.n(100, 4)
    vs, gs = ([0.5, 1.0], [0.0, 1.0]) if opts.quick else (VELOCITIES, GRASP_TIMES)
    skipped: list[str] = []
    notes: list[str] = []
    if opts.policies:
        if len(opts.policies) > 2:
            raise HarvestError("arm_improvement takes --policy ONE_ARM --policy TWO_ARM (or one "
                               "shared-decoder policy for both)")  # fmt: skip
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
            raise HarvestError(f"{ref.path}: cannot act with {m} arm(s) (trained for "
                               f"{ref.n_arms}, per-arm decoders)")  # fmt: skip
    methods: dict[str, tuple[str, str]] = {"nearest_neighbour": ("nearest_neighbour",) * 2}
    if p1 is not None and p2 is not None:
        methods = {"policy": (_policy_method(p1), _policy_method(p2)), **methods}
    base = {m: Scenario(name=f"cube10_{m}arm", arms=m, targets=10).generate(count, opts.seed)
            for m in (1, 2)}  # fmt: skip
    assert all(np.array_equal(a.targets, b.targets) for a, b in zip(base[1], base[2], strict=True))
    runner = Runner(opts.limit(), opts.seed)
    shape = (len(vs), len(gs))
    res: dict[str, dict[str, np.ndarray]] = {
        k: {q: np.full(shape, np.nan) for q in ("ms1", "ms2", "improvement", "ratio_mean")}
        for k in methods
    }
    invalid = {k: 0 for k in methods}
    with _bar(len(vs) * 2 * len(methods), "arm_improvement") as bar:
        for i, v in enumerate(vs):
            insts = {m: [dataclasses.replace(x, velocity=v, grasp_time=g) for g in gs
                         for x in base[m]] for m in (1, 2)}  # fmt: skip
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
    at = (vs.index(1.0), gs.index(1.0))
    notes += [
        "Improvement = mean(makespan, 1 arm) / mean(makespan, 2 arms) - 1 over the test set "
        "(the same targets for both arm counts): the thesis's 'relative improvement of using "
        "two arms instead of one', computed from the test-set performance (its Table 5 means: "
        "14.16 / 8.03 - 1 = 76 %); 100 % is the ideal of two arms twice as fast. The mean of "
        "per-instance ratios, mean(T1 / T2) - 1, is in the JSON as 'ratio_mean' (the other "
        "common reading); ratio_mean - improvement is "
        + "; ".join(
            f"{k}: {100 * (v['ratio_mean'][at] - v['improvement'][at]):+.1f} pp at v = g = 1, "
            f"{100 * np.nanmin(v['ratio_mean'] - v['improvement']):+.1f} to "
            f"{100 * np.nanmax(v['ratio_mean'] - v['improvement']):+.1f} pp over the grid"
            for k, v in res.items()
        )
        + ".",
        "The policies were trained at v = 1 m/s, g = 1 s only: every other grid point is "
        "generalisation. Their observations hold no v or g: targets (position, free / being "
        "picked / picked), arms (position, zone, busy-until), the acting arm and 'now'. The "
        "actor uses positions and distances, and busy-until relative to now, of itself and its "
        "rail neighbours. A 1-arm policy decides only when its arm is idle and has no "
        "neighbour, so its choices do not depend on v or g at all (the pick order is the same "
        "at every point; only the timing scales). The 2-arm policy sees its neighbour's "
        "remaining busy time, whose scale changes with v and g.",
        "Time-unit invariance: an action lasts d / v + g = (d + g v) / v, so for a method whose "
        "choices do not change when all times are scaled (nearest neighbour, and the 1-arm "
        "policy), makespan(v, g) = makespan(1, g v) / v and the improvement depends on v and g "
        "only through g v (the grasp time as a travel distance). Only the 2-arm policy, which "
        "sees absolute remaining busy times, can break this.",
        "Difference panel: policy improvement minus nearest-neighbour improvement (percentage "
        "points). Second figure (thesis Fig 15-16): 2-arm makespans and policy / NN - 1.",
    ]
    if gs[0] == 0.0:
        notes.append("g = 0 is the thesis's theoretical edge case (travel only).")
    data = {
        "velocities": vs,
        "grasp_times": gs,
        "test_set": {
            "scenario": "cube, 10 targets, SPEC homes z = (k + 0.5) / m",
            "instances": count,
            "seed": opts.seed,
        },  # fmt: skip
        "definition": "improvement = mean(T_1arm) / mean(T_2arm) - 1; ratio_mean = "
        "mean(T_1arm / T_2arm) - 1; grids are [velocity index][grasp index]",
        "methods": {k: list(v) for k, v in methods.items()},
        "policies": {"one_arm": p1.info() if p1 else None, "two_arm": p2.info() if p2 else None},
        "results": {k: {q: a for q, a in v.items()} for k, v in res.items()},
        "difference_improvement_policy_minus_nn": diff,
        "relative_2arm_makespan_policy_vs_nn": rel2,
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
        },  # fmt: skip
        "invalid_plans": invalid,
    }
    md = [f"## arm_improvement (thesis Fig 14-16): {count} cube instances (n = 10, seed "
          f"{opts.seed}) per grid point", "",
          "### v = 1 m/s, g = 1 s (the training point; thesis Table 5 in brackets)", "",
          "| method | makespan 1 arm | makespan 2 arms | improvement | thesis |",
          "|---|---|---|---|---|"]  # fmt: skip
    for k, v in data["point_v1_g1"].items():
        t1, t2 = THESIS_TABLE5[k]
        md.append(f"| **{k}** | {v['makespan_1arm']:.3f} ({t1}) | {v['makespan_2arm']:.3f} "
                  f"({t2}) | **{_pct(v['improvement'], False)}** | "
                  f"{_pct(v['thesis_improvement'], False)} |")  # fmt: skip
    grids = [(f"improvement of 2 arms over 1, {k}", res[k]["improvement"], False) for k in res]
    if "policy" in res:
        grids.append(("policy minus nearest neighbour (percentage points)", diff, True))
    for title, grid, signed in grids:
        md += ["", f"### {title}", "", "| v \\ g | " + " | ".join(f"{g:g}" for g in gs) + " |",
               "|---|" + "---|" * len(gs)]  # fmt: skip
        for i, v in enumerate(vs):
            cells = []
            for j, _ in enumerate(gs):
                c = f"{100 * grid[i, j]:+.1f}" if signed else f"{100 * grid[i, j]:.1f}"
                cells.append(f"**{c}**" if (i, j) == at else c)
            md.append(f"| {v:g} | " + " | ".join(cells) + " |")
    figures = {
        "arm_improvement": lambda: _heatmaps(
            vs, gs, [(f"{k}: 2 arms vs 1 (%)", 100 * res[k]["improvement"], "viridis")
                     for k in ("policy", "nearest_neighbour") if k in res]
            + [("policy − NN (percentage points)", 100 * diff, "RdBu")],
            at, "Improvement of two arms over one, 10 targets (thesis Fig 14)"),
        "arm_improvement_makespan": lambda: _heatmaps(
            vs, gs, [(f"{k}: 2-arm makespan (s)", res[k]["ms2"], "magma_r")
                     for k in ("policy", "nearest_neighbour") if k in res]
            + [("policy / NN − 1, 2 arms (%)", 100 * rel2, "RdBu_r")],
            at, "Two-arm makespan (thesis Fig 15) and policy vs NN (Fig 16)"),
    }  # fmt: skip
    out = Output(data, "\n".join(md), figures, ok=not any(invalid.values()))
    return _with_notes(out, notes, skipped)


def _with_notes(out: Output, notes: list[str], skipped: list[str]) -> Output:
    out.data = {**out.data, "notes": notes, "skipped": skipped}
    lines = [""]
    if notes:
        lines += ["Notes:", ""] + [f"- {n}" for n in notes]
    if skipped:
        lines += ["", "Skipped:", ""] + [f"- {s}" for s in skipped]
    out.markdown += "\n" + "\n".join(lines)
    return out


def _heatmaps(
    vs: Sequence[float],
    gs: Sequence[float],
    panels: list[tuple[str, np.ndarray, str]],
    at: tuple[int, int],
    title: str,
) -> Any:
    plt = _plt()
    from matplotlib.patches import Rectangle

    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.6), dpi=120,
                             squeeze=False)  # fmt: skip
    for ax, (name, grid, cmap) in zip(axes[0], panels, strict=True):
        z = grid.T  # rows: grasp time, columns: velocity
        finite = z[np.isfinite(z)]
        kw: dict[str, Any] = {}
        if cmap in ("RdBu", "RdBu_r") and finite.size:
            lim = float(np.abs(finite).max()) or 1.0
            kw = {"vmin": -lim, "vmax": lim}
        im = ax.imshow(z, origin="lower", cmap=cmap, aspect="auto", **kw)
        for j in range(len(gs)):
            for i in range(len(vs)):
                if np.isfinite(z[j, i]):
                    rgb = np.array(im.cmap(im.norm(z[j, i]))[:3])
                    dark = float(rgb @ [0.299, 0.587, 0.114]) < 0.5  # light text on dark cells
                    text = f"{z[j, i]:.0f}" if abs(z[j, i]) >= 9.95 else f"{z[j, i]:.1f}"
                    colour = "w" if dark else "k"
                    ax.text(i, j, text, ha="center", va="center", fontsize=6.5, color=colour)
        ax.add_patch(Rectangle((at[0] - 0.5, at[1] - 0.5), 1, 1, fill=False, ec="red", lw=2))
        ax.set_xticks(range(len(vs)), [f"{v:g}" for v in vs])
        ax.set_yticks(range(len(gs)), [f"{g:g}" for g in gs])
        ax.set_xlabel("velocity v (m/s)")
        ax.set_ylabel("grasp time g (s)")
        ax.set_title(name, fontsize=10)
        fig.colorbar(im, ax=ax, shrink=0.85)
    fig.suptitle(f"{title}; red: v = 1, g = 1 (training point)", fontsize=11)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- 2. generalisation

GEN_NS = [5, 10, 15, 20, 25, 30]
GEN_POLICIES = ["cube10_2arm_multi", "cube20_2arm_multi", "cube10_2arm_single",
                "cube20_2arm_single"]  # fmt: skip


def generalisation(opts: Options) -> Output:
    """Thesis Fig 18-19: policies trained on one n, evaluated on others."""
    count = opts.n(100, 3)
    ns = [5, 10] if opts.quick else GEN_NS
    skipped: list[str] = []
    refs = resolve_policies(opts, GEN_POLICIES, skipped)
    for r in refs:
        if not r.serves(2):
            raise HarvestError(f"{r.path}: cannot act with 2 arms (trained for {r.n_arms})")
    runner = Runner(opts.limit(), opts.seed)
    baselines = ["nearest_neighbour", "ortools", "ortools_relaxed"]
    methods = baselines + [r.label for r in refs]
    rows: dict[str, dict[int, dict[str, float]]] = {k: {} for k in methods}
    invalid = 0
    with _bar(len(ns) * len(methods), "generalisation") as bar:
        for n in ns:
            insts = Scenario(name=f"cube{n}_2arm", arms=2, targets=n).generate(count, opts.seed)
            runs: dict[str, Run] = {}
            for k in baselines:
                runs[k] = runner.run(k, insts)
                bar.update()
            for r in refs:
                runs[r.label] = runner.run(_policy_method(r), insts)
                bar.update()
            for k, run in runs.items():
                invalid += run.invalid
                rows[k][n] = {"mean": run.mean, "std": run.std, "time_s": run.time_s,
                              "vs_nearest_neighbour": run.mean / runs["nearest_neighbour"].mean,
                              "vs_ortools": run.mean / runs["ortools"].mean,
                              "vs_ortools_relaxed": run.mean / runs["ortools_relaxed"].mean,
                              "invalid": run.invalid, **_repaired(run)}  # fmt: skip
    notes = [
        "Relative makespan = mean(makespan of the method) / mean(makespan of the reference) "
        "on the same instances; below 1 is better than the reference.",
        f"ortools: guided local search for {opts.limit():g} s per instance, routes executed "
        "under the collision rule (valid plans); ortools_relaxed: the same routes back to back "
        "ignoring collisions (the thesis's OR-Tools figure; not a valid plan, a reference). "
        "With a wall-clock limit OR-Tools is not reproducible run to run on a loaded machine.",
        "The executed ortools plans are often worse than nearest neighbour here: the relaxed "
        "routes ignore the collision rule, and executing them makes arms wait or needs repairs "
        "(per-n counts of repaired instances are in the JSON under 'repaired').",
        "Policies decode greedily. The networks are size-agnostic (set encoder, pointer "
        "decoder), so any n runs unchanged.",
    ]
    data = {
        "ns": ns,
        "test_sets": {
            "scenario": "cube, 2 arms, SPEC homes",
            "instances": count,
            "seed": opts.seed,
        },  # fmt: skip
        "time_limit": opts.limit(),
        "policies": [r.info() for r in refs],
        "definition": "vs_X = mean(T_method) / mean(T_X) per n",
        "results": rows,
        "invalid_plans": invalid,
    }
    head = "| method | " + " | ".join(f"n = {n}" for n in ns) + " |"
    md = [f"## generalisation (thesis Fig 18-19): {count} cube instances per n, 2 arms, seed "
          f"{opts.seed}", ""]  # fmt: skip
    for key, title in PANELS:
        md += [f"### {title}", "", head, "|---|" + "---|" * len(ns)]
        for k in methods:
            tag = _trained_tag(refs, k)
            md.append(f"| {k}{tag} | " + " | ".join(f"{rows[k][n][key]:.3f}" for n in ns) + " |")
        md.append("")

    def fig() -> Any:
        plt = _plt()
        f, grid = plt.subplots(2, 2, figsize=(12, 8.4), dpi=120)
        axes = grid.ravel()
        for i, k in enumerate(methods):
            style = dict(marker="o", lw=1.6, color=f"C{i}")
            if k in baselines:
                style.update(ls="--", marker=None, lw=1.2)
            for ax, (key, _) in zip(axes, PANELS, strict=True):
                # the executed ortools line would squash the others' scale: table only
                hide = k == "ortools" and key in ("vs_nearest_neighbour", "vs_ortools_relaxed")
                if key.removeprefix("vs_") != k and not hide:
                    ax.plot(ns, [rows[k][n][key] for n in ns], label=k, **style)
        for r in refs:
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
        f.suptitle("2 arms, cube: generalisation over the number of targets (dotted: trained "
                   "n; executed ortools only in its own panels)", fontsize=11)  # fmt: skip
        f.tight_layout()
        return f

    return _with_notes(Output(data, "\n".join(md), {"generalisation": fig}, ok=invalid == 0),
                       notes, skipped)  # fmt: skip


PANELS = [
    ("mean", "mean makespan (s)"),
    ("vs_nearest_neighbour", "relative to nearest_neighbour"),
    ("vs_ortools", "relative to ortools (executed under the collision rule: valid)"),
    ("vs_ortools_relaxed", "relative to ortools_relaxed (collisions ignored: the thesis's)"),
]


def _repaired(run: Run) -> dict[str, int]:
    """OR-Tools' count of instances whose routes needed a repair to respect collisions."""
    return {"repaired": run.stats["repaired"]} if "repaired" in run.stats else {}


def _trained_tag(refs: Sequence[PolicyRef], label: str) -> str:
    for r in refs:
        if r.label == label:
            n = f"n={r.trained_targets}, " if r.trained_targets else ""
            return f" (trained {n}m={r.n_arms})"
    return ""


# ----------------------------------------------------------------------------- 3. inference time

TIME_NS = [5, 10, 20, 30, 50, 100]


def inference_time(opts: Options) -> Output:
    """Thesis Fig 20: how solve time grows with n, on one CPU thread."""
    import torch

    from marl_harvest.solvers.ortools_solver import OrtoolsSolver, clear_route_cache

    count = opts.n(20, 2)
    few = min(count, 5)
    batch = 5 * count
    ns = [5, 20] if opts.quick else TIME_NS
    skipped: list[str] = []
    refs = resolve_policies(opts, ["cube20_2arm_multi"], skipped)
    ref = refs[0] if refs else None
    if ref is not None and not ref.serves(2):
        raise HarvestError(f"{ref.path}: cannot act with 2 arms (trained for {ref.n_arms})")
    samples = "+s64+aug" if not opts.quick else "+s4+aug"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    limit = opts.limit()
    rows: dict[str, dict[int, dict[str, float]]] = {}
    labels = {
        "policy greedy, one at a time": count,
        f"policy greedy, batched ({batch} at once)": batch,
        f"policy {samples.lstrip('+')}, one at a time": few,
        f"ortools ({limit:g} s guided local search)": few,
        "ortools first solution": few,
    }
    if ref is None:
        labels = {k: v for k, v in labels.items() if not k.startswith("policy")}
    try:
        greedy = get_solver(_policy_method(ref)) if ref else None
        sampled = get_solver(_policy_method(ref, samples)) if ref else None
        gls = OrtoolsSolver(time_limit=limit)
        first = OrtoolsSolver(time_limit=None, solution_limit=1)
        with _bar(len(ns) * len(labels), "inference_time") as bar:
            for n in ns:
                insts = Scenario(name=f"cube{n}_2arm", arms=2, targets=n).generate(
                    max(batch, count), opts.seed)  # fmt: skip
                clear_route_cache()
                solvers: dict[str, tuple[Solver, Sequence[Instance], bool]] = {}
                keys = list(labels)
                if ref is not None:
                    solvers[keys[0]] = (greedy, insts[:count], False)
                    solvers[keys[1]] = (greedy, insts[:batch], True)
                    solvers[keys[2]] = (sampled, insts[:few], False)
                solvers[keys[-2]] = (gls, insts[:few], False)
                solvers[keys[-1]] = (first, insts[:few], False)
                for k, (solver, group, batched) in solvers.items():
                    solver.solve(insts[:1], seed=opts.seed)  # warm-up (imports, caches)
                    clear_route_cache()
                    if batched:
                        times = [p.solve_time_s for p in solver.solve(group, seed=opts.seed)]
                    else:  # latency: each instance alone
                        times = [solver.solve([i], seed=opts.seed)[0].solve_time_s
                                 for i in group]  # fmt: skip
                    t = np.array(times)
                    rows.setdefault(k, {})[n] = {
                        "mean_s": float(t.mean()),
                        "min_s": float(t.min()),
                        "max_s": float(t.max()),
                        "instances": len(t),
                    }
                    bar.update()  # fmt: skip
    finally:
        torch.set_num_threads(threads)
        clear_route_cache()
    notes = [
        "Seconds per instance on one CPU thread (torch.set_num_threads(1); OR-Tools is "
        "single-threaded). One at a time = latency of planning one instance; batched = the "
        "batch's wall time / its size. Each method is warmed up on one instance first.",
        "Timed on this project's shared 2-core machine while other jobs (training) ran: "
        "absolute figures are noisy and pessimistic; the ratios between methods are the point.",
        f"OR-Tools' guided local search never stops by itself, so with a {limit:g} s limit it "
        "always takes about the limit (the configuration of the result tables); 'first "
        "solution' stops at its first routing (PATH_CHEAPEST_ARC; solution_limit = 1), which "
        "shows how the routing itself scales with n. The thesis's OR-Tools time grew from a "
        "few ms to 989 ms at n = 50 (its search settings differ); its policy took 149 ms at "
        "n = 50 on a 2014 MacBook Pro CPU.",
        f"Instance counts per n: {', '.join(f'{k}: {v}' for k, v in labels.items())}.",
    ]
    data = {
        "ns": ns,
        "policy": ref.info() if ref else None,
        "sampled_decoding": samples.lstrip("+"),
        "instances": {"scenario": "cube, 2 arms", "seed": opts.seed, "per_method": labels},
        "time_limit": limit,
        "results": rows,
        "torch_threads": 1,
    }
    md = [f"## inference_time (thesis Fig 20): seconds per instance, 2 arms, one thread, seed "
          f"{opts.seed}", "", "| method | " + " | ".join(f"n = {n}" for n in ns) + " |",
          "|---|" + "---|" * len(ns)]  # fmt: skip
    for k, per in rows.items():
        md.append(f"| {k} | " + " | ".join(_ms(per[n]["mean_s"]) for n in ns) + " |")

    def fig() -> Any:
        plt = _plt()
        f, ax = plt.subplots(figsize=(7, 4.3), dpi=120)
        for i, (k, per) in enumerate(rows.items()):
            ax.plot(ns, [per[n]["mean_s"] for n in ns], marker="o", color=f"C{i}", label=k,
                    ls="--" if k.startswith("ortools") else "-")  # fmt: skip
        ax.set_yscale("log")
        ax.set_xlabel("targets n")
        ax.set_ylabel("seconds per instance (log)")
        ax.set_title("inference time, 2 arms, one CPU thread (busy shared machine)", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        f.tight_layout()
        return f

    return _with_notes(Output(data, "\n".join(md), {"inference_time": fig}), notes, skipped)


# ----------------------------------------------------------------------------- 4. tree

TREE_CUBE_POLICIES = ["cube10_2arm_multi", "cube10_2arm_single", "cube20_2arm_multi",
                      "cube20_2arm_single"]  # fmt: skip
TREE_POLICIES = ["tree_2arm_multi", "tree_2arm_single"]


def tree(opts: Options) -> Output:
    """Thesis 7.4.2: the realistic apple-tree distribution, 30 apples, 2 arms."""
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
    runner = Runner(opts.limit(), opts.seed)
    baselines = ["nearest_neighbour", "nearest_neighbour+ls", "ortools", "ortools_relaxed"]
    plan: list[tuple[str, str, Solver | str]] = [(k, "baseline", k) for k in baselines]
    for r in refs:
        cube = not r.label.startswith("tree")
        plan.append((r.label, "cube policy" if cube else "tree policy", _policy_method(r)))
        if cube:  # the same policy seeing the tree in units of its height range
            inner = runner.solver(_policy_method(r))
            plan.append((f"{r.label} (scaled)", "cube policy, scaled",
                         ScaledPolicySolver(inner, centre, scale)))  # fmt: skip
    runs: dict[str, Run] = {}
    with _bar(len(plan), "tree") as bar:
        for label, _, method in plan:
            runs[label] = runner.run(method, insts)
            bar.update()
    nn, ort = runs["nearest_neighbour"].mean, runs["ortools"].mean
    relaxed = runs["ortools_relaxed"].mean
    rows = {
        label: {"kind": kind, "mean": runs[label].mean, "std": runs[label].std,
                "vs_nearest_neighbour": runs[label].mean / nn, "vs_ortools": runs[label].mean / ort,
                "vs_ortools_relaxed": runs[label].mean / relaxed, "time_s": runs[label].time_s,
                **_repaired(runs[label]),
                "valid": "bound" if label == "ortools_relaxed" else
                ("yes" if runs[label].invalid == 0 else f"no ({runs[label].invalid})")}
        for label, kind, _ in plan
    }  # fmt: skip
    homes = scenario.homes
    notes = [
        f"Tree test set: {count} instances of {scenario.name} (seed {opts.seed}), "
        f"{scenario.targets} apples; targets span x {lo[0]:.2f}..{hi[0]:.2f}, y "
        f"{lo[1]:.2f}..{hi[1]:.2f}, z {lo[2]:.2f}..{hi[2]:.2f} m; homes "
        f"{homes.round(3).tolist()}. The cube policies were trained on the unit cube with "
        "homes (0.5, 0, 0.25 / 0.75) and 10 or 20 targets.",
        "n = 30: the networks are size-agnostic (set encoder without positional encoding, "
        "pointer decoder, mean-pooled graph context), so they run on 30 apples unchanged. "
        "Coordinates are not normalised anywhere in the model: it sees metres.",
        f"'(scaled)': the same policy on the same instance in another length unit: points map "
        f"to (p - c) / s + 0.5 with s = {scale:.3f} m (the test set's largest target extent, "
        f"the height) and c = {centre.round(3).tolist()} (its bounding-box centre), velocity "
        "and margin divided by s. Every duration, hence every plan and makespan, is unchanged "
        "(exact, not an approximation); the policy sees the apples' heights on [0, 1] and the "
        "homes near z = 0.25 / 0.75, y = -0.05, as in training. The plan is validated on the "
        "original instance.",
        f"nearest_neighbour+ls and ortools: {opts.limit():g} s per instance; ortools_relaxed "
        "ignores the collision rule (a reference, not a valid plan). Both searches stop at a "
        "wall-clock limit, so on a loaded machine their results vary slightly run to run. "
        "Policies decode greedily.",
        "Relative makespan = mean(method) / mean(reference) on the same instances.",
    ]
    data = {
        "scenario": "scenarios/tree_2arm.toml",
        "test_set": {"instances": count, "seed": opts.seed, "targets": scenario.targets},
        "target_bbox": {"low": lo, "high": hi},
        "scaling": {"scale_m": scale, "centre": centre, "map": "(p - centre) / scale + 0.5"},
        "time_limit": opts.limit(),
        "policies": [r.info() for r in refs],
        "results": rows,
    }
    md = [f"## tree (thesis 7.4.2): {count} apple-tree instances, {scenario.targets} apples, "
          f"2 arms, seed {opts.seed}", "",
          "| method | kind | makespan (mean ± std) | vs nearest_neighbour | vs ortools | "
          "vs ortools_relaxed | time / instance | valid |",
          "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, r in rows.items():
        rel = " | ".join(f"{r[k]:.3f}" for k in ("vs_nearest_neighbour", "vs_ortools",
                                                  "vs_ortools_relaxed"))  # fmt: skip
        md.append(f"| {label} | {r['kind']} | {r['mean']:.3f} ± {r['std']:.3f} | {rel} | "
                  f"{_ms(r['time_s'])} | {r['valid']} |")  # fmt: skip

    def fig() -> Any:
        plt = _plt()
        colours = {"baseline": "C7", "cube policy": "C0", "cube policy, scaled": "C9",
                   "tree policy": "C2"}  # fmt: skip
        f, ax = plt.subplots(figsize=(max(7.0, 0.8 * len(rows) + 2), 4.6), dpi=120)
        labels = list(rows)
        ax.bar(range(len(labels)), [rows[k]["mean"] for k in labels],
               yerr=[rows[k]["std"] for k in labels], capsize=3,
               color=[colours[rows[k]["kind"]] for k in labels])  # fmt: skip
        ax.axhline(nn, color="k", lw=0.8, ls="--", label="nearest_neighbour")
        ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("mean makespan (s), ± std")
        ax.set_ylim(0.9 * min(rows[k]["mean"] - rows[k]["std"] for k in labels),
                    1.05 * max(rows[k]["mean"] + rows[k]["std"] for k in labels))  # fmt: skip
        ax.set_title(f"apple tree, {scenario.targets} apples, 2 arms ({count} instances); grey: "
                     "baselines, blue: cube policies, light blue: scaled, green: tree policies",
                     fontsize=9)  # fmt: skip
        ax.grid(alpha=0.3, axis="y")
        f.tight_layout()
        return f

    ok = all(r["valid"] in ("yes", "bound") for r in rows.values())
    return _with_notes(Output(data, "\n".join(md), {"tree": fig}, ok=ok), notes, skipped)


def _skip(skipped: list[str], r: PolicyRef, m: int) -> bool:
    skipped.append(f"{r.path}: cannot act with {m} arms (per-arm decoders for {r.n_arms})")
    return False


# ----------------------------------------------------------------------------- 5. arms

ARM_COUNTS = [1, 2, 3, 4]
ARM_POLICIES = ["cube20_1arm_multi", "cube20_2arm_multi", "cube10_3arm_multi",
                "cube20_4arm_multi"]  # fmt: skip


def arms(opts: Options) -> Output:
    """Beyond the thesis: 1 to 4 arms on 20 targets; what each extra arm buys."""
    count = opts.n(100, 2)
    ms = [1, 2] if opts.quick else ARM_COUNTS
    skipped: list[str] = []
    refs = resolve_policies(opts, ARM_POLICIES, skipped)
    runner = Runner(opts.limit(), opts.seed)
    baselines = ["nearest_neighbour", "nearest_neighbour+ls", "ortools", "ortools_relaxed"]
    methods = baselines + [r.label for r in refs]
    res: dict[str, dict[int, Run]] = {k: {} for k in methods}
    tasks = len(ms) * len(baselines) + sum(r.serves(m) for r in refs for m in ms)
    with _bar(tasks, "arms") as bar:
        for m in ms:
            insts = Scenario(name=f"cube20_{m}arm", arms=m, targets=20).generate(count, opts.seed)
            for k in baselines:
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
        own = k if 1 in res[k] else (dedicated if k not in baselines else None)
        per = {}
        for m, run in res[k].items():
            t1 = res[own][1].mean if own else float("nan")
            per[m] = {"mean": run.mean, "std": run.std, "time_s": run.time_s,
                      "invalid": run.invalid, "improvement_vs_own_1arm": t1 / run.mean - 1,
                      "improvement_vs_best_1arm": best_one / run.mean - 1,
                      **_repaired(run)}  # fmt: skip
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
    notes = [
        "Improvement over one arm = mean(T, 1 arm) / mean(T, m arms) - 1 on the same targets "
        "(the thesis's definition, generalised to m arms; the ideal is m - 1). 'vs own': the "
        "same method's 1-arm result (for a policy that cannot act with 1 arm, the dedicated "
        "1-arm policy, as the thesis compares its 1-arm and 2-arm models); 'vs best': the best "
        "valid 1-arm mean of the table.",
        "Homes are SPEC's defaults recomputed for each m: (0.5, 0, (k + 0.5) / m).",
        "Policies with per-arm decoders act only with the arm count they were trained for. "
        "Shared-decoder policies (share_decoders) act with any count, but an arm index at or "
        "beyond the trained count uses an arm-id embedding that training never updated, and "
        "the trained n may differ from 20: both are generalisation.",
        f"nearest_neighbour+ls and ortools: {opts.limit():g} s per instance; ortools_relaxed "
        "ignores the collision rule (a reference, not a valid plan). Both searches stop at a "
        "wall-clock limit, so on a loaded machine their results vary slightly run to run. "
        "Policies decode greedily.",
    ]
    data = {
        "arm_counts": ms,
        "test_sets": {"scenario": "cube, 20 targets", "instances": count, "seed": opts.seed},
        "time_limit": opts.limit(),
        "policies": [r.info() for r in refs],
        "results": rows,
        "best_1arm_mean": best_one,
        "invalid_plans": invalid,
    }
    head = "| method | " + " | ".join(f"m = {m}" for m in ms) + " |"
    md = [f"## arms (beyond the thesis): {count} cube instances, n = 20, seed {opts.seed}", ""]
    for key, title, f in (("mean", "mean makespan (s)", lambda x: f"{x:.3f}"),
                          ("improvement_vs_own_1arm", "improvement over one arm (own)", _pct),
                          ("improvement_vs_best_1arm", "improvement over the best 1-arm plan",
                           _pct)):  # fmt: skip
        md += [f"### {title}", "", head, "|---|" + "---|" * len(ms)]
        for k in methods:
            cells = [f(rows[k]["by_arms"][m][key]) if m in rows[k]["by_arms"] else "–"
                     for m in ms]  # fmt: skip
            md.append(f"| {k}{_trained_tag(refs, k)} | " + " | ".join(cells) + " |")
        md.append("")

    def fig() -> Any:
        plt = _plt()
        f, axes = plt.subplots(1, 2, figsize=(12, 4.3), dpi=120)
        for i, k in enumerate(methods):
            xs = [m for m in ms if m in rows[k]["by_arms"]]
            style = dict(marker="o", color=f"C{i}", ls="--" if k in baselines else "-")
            axes[0].plot(xs, [rows[k]["by_arms"][m]["mean"] for m in xs], label=k, **style)
            axes[1].plot(xs, [100 * rows[k]["by_arms"][m]["improvement_vs_own_1arm"] for m in xs],
                         label=k, **style)  # fmt: skip
        axes[1].plot(ms, [100 * (m - 1) for m in ms], color="k", lw=0.8, ls=":", label="ideal")
        axes[0].set_ylabel("mean makespan (s)")
        axes[1].set_ylabel("improvement over one arm (%)")
        for ax in axes:
            ax.set_xlabel("arms m")
            ax.set_xticks(ms)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        f.suptitle(f"cube, 20 targets, {count} instances: more arms", fontsize=11)
        f.tight_layout()
        return f

    return _with_notes(Output(data, "\n".join(md), {"arms": fig}, ok=invalid == 0), notes,
                       skipped)  # fmt: skip


# ----------------------------------------------------------------------------- driver

EXPERIMENTS: dict[str, Callable[[Options], Output]] = {
    "arm_improvement": arm_improvement,
    "generalisation": generalisation,
    "inference_time": inference_time,
    "tree": tree,
    "arms": arms,
}


def run_experiment(opts: Options) -> Output:
    """Run one experiment and write NAME.json, NAME.md and its PNG(s) into ``opts.out_dir``."""
    if opts.name not in EXPERIMENTS:
        raise HarvestError(f"unknown experiment {opts.name!r}; available: {', '.join(EXPERIMENTS)}")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a shared machine; and inference times are per thread
    try:
        t0 = time.perf_counter()
        machine = _machine()
        out = EXPERIMENTS[opts.name](opts)
        wall = time.perf_counter() - t0
    finally:
        torch.set_num_threads(threads)
    out_dir = Path(opts.out_dir)
    pngs = []
    for fname, draw in out.figures.items():
        path = out_dir / f"{fname}.png"
        _save_figure(draw(), path)
        pngs.append(path.name)
    out.data = {
        "experiment": opts.name,
        "command": _command(opts),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "seeds": {"instances": opts.seed, "solvers": opts.seed,
                  "note": "instance i of a test set is drawn from SeedSequence(seed).spawn()[i]; "
                  "every solver gets the same seed (sampling, local search, OR-Tools ReSeed)"},
        "quick": opts.quick,
        "wall_s": wall,
        "machine": machine,
        "figures": pngs,
        **out.data,
    }  # fmt: skip
    header = (f"`{_command(opts)}` (seed {opts.seed} for instances and solvers; {wall:.0f} s on "
              f"{machine['cpu_count']} shared CPUs, load {_load(machine)})\n\n")  # fmt: skip
    out.markdown = header + out.markdown + "\n\n" + "".join(f"![{p}]({p})\n" for p in pngs)
    atomic_text(out_dir / f"{opts.name}.json", json.dumps(_clean(out.data), indent=1) + "\n")
    atomic_text(out_dir / f"{opts.name}.md", out.markdown)
    return out


def _load(machine: dict[str, Any]) -> str:
    load = machine.get("load_average_at_start")
    return f"{load[0]:.1f}" if load else "unknown"


def cmd_experiment(args: argparse.Namespace) -> int:
    opts = Options(
        name=args.name,
        count=args.count,
        seed=args.seed,
        quick=args.quick,
        out_dir=Path(args.out_dir),
        time_limit=args.time_limit,
        policies=args.policy,
        policies_dir=Path(args.policies_dir) if args.policies_dir else REPO / "policies",
    )
    out = run_experiment(opts)
    print(out.markdown)
    files = [f"{opts.name}.json", f"{opts.name}.md", *out.data["figures"]]
    print(f"wrote {', '.join(str(Path(opts.out_dir) / f) for f in files)}")
    return 0 if out.ok else 1


def add_experiment_command(subparsers: Any) -> None:
    """Register ``marl-harvest experiment NAME`` (thesis section 7's figures)."""
    x = subparsers.add_parser("experiment", help="reproduce a thesis experiment: figure, JSON, "
                              "Markdown")  # fmt: skip
    x.add_argument("name", choices=list(EXPERIMENTS), help="which experiment")
    x.add_argument("--count", type=int, help="instances per point (default: 100; "
                   "inference_time 20)")  # fmt: skip
    x.add_argument("--seed", type=int, default=0, help="seed of instances and solvers (0)")
    x.add_argument("--quick", action="store_true", help="a tiny grid and count (for tests)")
    x.add_argument("--out-dir", default=DEFAULT_OUT_DIR, help=f"default {DEFAULT_OUT_DIR}")
    x.add_argument("--time-limit", type=float, help="seconds per instance for ortools and +ls "
                   "(default 1; 0.05 with --quick)")  # fmt: skip
    x.add_argument("--policy", action="append", help="policy file to use instead of the "
                   "defaults (repeatable; arm_improvement: the 1-arm then the 2-arm one); "
                   "a missing file is an error")  # fmt: skip
    x.add_argument("--policies-dir", help="where the default policies are looked up "
                   "(default: the repository's policies/)")  # fmt: skip
    x.set_defaults(func=cmd_experiment)
