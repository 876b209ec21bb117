"""Thesis Fig 20: seconds per instance against n, on one CPU thread.

Planning has to keep up with a harvesting robot, so this times the policy (greedy one at a
time, greedy batched, sampled) against OR-Tools (guided local search at the tables' limit, and
its first solution, which shows how the routing itself scales) on the same 2-arm instances.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.experiments.common import (
    Options,
    PolicyRef,
    _policy_method,
    bullets,
    format_time,
    notes_section,
    progress_bar,
    resolve_policies,
)
from marl_harvest.experiments.plotting import png_path, pyplot, save_figure
from marl_harvest.problem import Instance
from marl_harvest.scenario import Scenario
from marl_harvest.solvers import Solver, get_solver

TIME_NS = [5, 10, 20, 30, 50, 100]


@dataclass
class InferenceTime:
    """Per method label and n: mean, min and max seconds per instance."""

    ns: list[int]
    policy: PolicyRef | None
    samples: str  # the sampled decoding's method suffix, e.g. "+s64+aug"
    time_limit: float
    labels: dict[str, int]  # method label -> instances timed per n
    rows: dict[str, dict[int, dict[str, float]]]
    skipped: list[str]
    thesis: PolicyRef | None = None  # the thesis's own network (a gru-decoder policy)

    @property
    def ok(self) -> bool:
        return True  # timing only: no plan is judged here


def compute(opts: Options) -> InferenceTime:
    """Time every method on the first instances of a 2-arm cube test set for every n."""
    import torch

    from marl_harvest.solvers.ortools_solver import OrtoolsSolver, clear_route_cache

    count = opts.n(20, 2)
    few = min(count, 5)
    batch = 5 * count
    ns = [5, 20] if opts.quick else TIME_NS
    skipped: list[str] = []
    refs = resolve_policies(opts, ["cube20_2arm_multi", "cube20_2arm_thesis"], skipped)
    # The thesis's own network (a gru-decoder policy, issue 19), timed beside ours where its
    # file is (by default; or a second --policy).
    if opts.policies:
        thesis = next((r for r in refs[1:] if r.decoder == "gru"), None)
    else:
        thesis = next((r for r in refs if r.label == "cube20_2arm_thesis"), None)
    refs = [r for r in refs if r is not thesis]
    ref = refs[0] if refs else None
    for r in (ref, thesis):
        if r is not None and not r.serves(2):
            raise HarvestError(f"{r.path}: cannot act with 2 arms (trained for {r.n_arms})")
    samples = "+s64+aug" if not opts.quick else "+s4+aug"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    limit = opts.limit()
    rows: dict[str, dict[int, dict[str, float]]] = {}
    one, batched_key = "policy greedy, one at a time", f"policy greedy, batched ({batch} at once)"
    sampled_key = f"policy {samples.lstrip('+')}, one at a time"
    th_one = "thesis network greedy, one at a time"
    th_batched = f"thesis network greedy, batched ({batch} at once)"
    gls_key, first_key = f"ortools ({limit:g} s guided local search)", "ortools first solution"
    labels = {one: count, batched_key: batch, sampled_key: few, th_one: count, th_batched: batch,
              gls_key: few, first_key: few}  # fmt: skip
    if ref is None:
        labels = {k: v for k, v in labels.items() if k not in (one, batched_key, sampled_key)}
    if thesis is None:
        labels = {k: v for k, v in labels.items() if k not in (th_one, th_batched)}
    try:
        greedy = get_solver(_policy_method(ref)) if ref else None
        sampled = get_solver(_policy_method(ref, samples)) if ref else None
        th_greedy = get_solver(_policy_method(thesis)) if thesis else None
        gls = OrtoolsSolver(time_limit=limit)
        first = OrtoolsSolver(time_limit=None, solution_limit=1)
        with progress_bar(len(ns) * len(labels), "inference_time") as bar:
            for n in ns:
                insts = Scenario(name=f"cube{n}_2arm", arms=2, targets=n).generate(
                    max(batch, count), opts.seed
                )
                clear_route_cache()
                solvers: dict[str, tuple[Solver, Sequence[Instance], bool]] = {}
                if ref is not None:
                    solvers[one] = (greedy, insts[:count], False)
                    solvers[batched_key] = (greedy, insts[:batch], True)
                    solvers[sampled_key] = (sampled, insts[:few], False)
                if thesis is not None:
                    solvers[th_one] = (th_greedy, insts[:count], False)
                    solvers[th_batched] = (th_greedy, insts[:batch], True)
                solvers[gls_key] = (gls, insts[:few], False)
                solvers[first_key] = (first, insts[:few], False)
                for k, (solver, group, batched) in solvers.items():
                    solver.solve(insts[:1], seed=opts.seed)  # warm-up (imports, caches)
                    clear_route_cache()
                    if batched:
                        times = [p.solve_time_s for p in solver.solve(group, seed=opts.seed)]
                    else:  # latency: each instance alone
                        times = [solver.solve([i], seed=opts.seed)[0].solve_time_s for i in group]
                    t = np.array(times)
                    rows.setdefault(k, {})[n] = {
                        "mean_s": float(t.mean()),
                        "min_s": float(t.min()),
                        "max_s": float(t.max()),
                        "instances": len(t),
                    }
                    bar.update()
    finally:
        torch.set_num_threads(threads)
        clear_route_cache()
    return InferenceTime(ns, ref, samples, limit, labels, rows, skipped, thesis)


def report(data: InferenceTime, opts: Options) -> tuple[str, dict[str, Any]]:
    """One row of mean seconds per instance per method, then the notes."""
    limit, ns = data.time_limit, data.ns
    counts = ", ".join(f"{k}: {v}" for k, v in data.labels.items())
    notes = bullets(f"""
        - Seconds per instance on one CPU thread (torch.set_num_threads(1); OR-Tools is
          single-threaded). One at a time = latency of planning one instance; batched = the
          batch's wall time / its size. Each method is warmed up on one instance first.
        - Timed on this project's shared 2-core machine while other jobs (training) ran:
          absolute figures are noisy and pessimistic; the ratios between methods are the point.
        - OR-Tools' guided local search never stops by itself, so with a {limit:g} s limit it
          always takes about the limit (the configuration of the result tables); 'first
          solution' stops at its first routing (PATH_CHEAPEST_ARC; solution_limit = 1), which
          shows how the routing itself scales with n. The thesis's OR-Tools time grew from a
          few ms to 989 ms at n = 50 (its search settings differ); its policy took 149 ms at
          n = 50 on a 2014 MacBook Pro CPU.
        - Instance counts per n: {counts}.
    """)
    if data.thesis is not None:
        notes += bullets(f"""
        - thesis network: {data.thesis.path}, the thesis's own network (Nazari et al.'s
          pointer network with a GRU decoder, marl_harvest/policies/thesis.py) trained with
          its A2C settings; the thesis's Fig 20 timed this model (149 ms at n = 50 there).
        """)
    obj = {
        "ns": ns,
        "policy": data.policy.info() if data.policy else None,
        "thesis_policy": data.thesis.info() if data.thesis else None,
        "sampled_decoding": data.samples.lstrip("+"),
        "instances": {"scenario": "cube, 2 arms", "seed": opts.seed, "per_method": data.labels},
        "time_limit": limit,
        "results": data.rows,
        "torch_threads": 1,
        "notes": notes,
        "skipped": data.skipped,
    }
    md = [
        f"## inference_time (thesis Fig 20): seconds per instance, 2 arms, one thread, seed "
        f"{opts.seed}",
        "",
        "| method | " + " | ".join(f"n = {n}" for n in ns) + " |",
        "|---|" + "---|" * len(ns),
    ]
    for k, per in data.rows.items():
        md.append(f"| {k} | " + " | ".join(format_time(per[n]["mean_s"]) for n in ns) + " |")
    return "\n".join(md) + notes_section(notes, data.skipped), obj


def figures(data: InferenceTime, path_prefix: Path) -> list[Path]:
    """Seconds per instance against n, log scale; OR-Tools dashed."""
    plt = pyplot()
    ns = data.ns
    f, ax = plt.subplots(figsize=(7, 4.3), dpi=120)
    for i, (k, per) in enumerate(data.rows.items()):
        ax.plot(
            ns,
            [per[n]["mean_s"] for n in ns],
            marker="o",
            color=f"C{i}",
            label=k,
            ls="--" if k.startswith("ortools") else "-",
        )
    ax.set_yscale("log")
    ax.set_xlabel("targets n")
    ax.set_ylabel("seconds per instance (log)")
    ax.set_title("inference time, 2 arms, one CPU thread (busy shared machine)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    f.tight_layout()
    path = png_path(path_prefix)
    save_figure(f, path)
    return [path]
