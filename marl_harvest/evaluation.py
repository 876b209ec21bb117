"""Compare methods on one test set the way the thesis's Tables 5 and 6 do.

For each method: mean ± std makespan, the mean gap to the reference (``exact`` when it is
in the table, else ``relaxed_bound``), the mean gap to the best valid plan in the table
for each instance, mean solve time, and whether every plan is valid. Results are written
as JSON and CSV (atomically) beside the plans.
"""

from __future__ import annotations

import csv
import io
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from marl_harvest.atomic import atomic_text, safe_file_name
from marl_harvest.errors import HarvestError
from marl_harvest.problem import (
    Instance,
    Plan,
    plan_from_json,
    validate,
    write_instances,
    write_plans,
)
from marl_harvest.solvers import Solver, get_solver, is_valid_plan_method, method_file


def solve_with_progress(
    solver: Solver, instances: Sequence[Instance], seed: int = 0, desc: str | None = None
) -> list[Plan]:
    """``solver.solve`` in chunks, with a progress bar on stderr (hidden when not a terminal).

    Batched methods (``solver.batched``) get all instances in one call, so their per-instance
    time is what a batch costs, as the user would run them.
    """
    chunk = _chunk(solver, len(instances))
    plans: list[Plan] = []
    totals: dict[str, int] = {}
    with tqdm(
        total=len(instances),
        desc=desc or solver.name,
        unit="inst",
        file=sys.stderr,
        disable=not sys.stderr.isatty(),
        leave=False,
        delay=2.0,  # only when it takes long
    ) as bar:
        for i in range(0, len(instances), chunk):
            plans += solver.solve(instances[i : i + chunk], seed=seed + i)
            bar.update(min(chunk, len(instances) - i))
            for k, v in (getattr(solver, "stats", None) or {}).items():
                totals[k] = totals.get(k, 0) + int(v)
    if totals:
        solver.stats_total = totals  # e.g. ortools: how many instances needed a repair
    return plans


@dataclass
class MethodResult:
    method: str
    mean: float
    std: float
    gap_ref_pct: float | None
    gap_best_pct: float
    time_s: float
    valid: str  # "yes", "no (k)", or "bound" for references that ignore the collision rule
    notes: str = ""  # solver statistics, e.g. how many routes needed a repair


def _chunk(solver: Solver, count: int) -> int:
    """Instances per call: all at once for batched methods, else twentieths (one seed each)."""
    return max(1, count if getattr(solver, "batched", False) else count // 20)


def evaluate_task(
    name: str, shipped: Any, part: list[Instance], seed: int, time_limit: float | None
) -> dict[str, Any]:
    """One ``--ray`` task (on a worker): ``name`` on a chunk of instances, as
    :func:`solve_with_progress` calls it locally (the chunk's first instance's seed)."""
    from marl_harvest.cluster import local_copy

    path = method_file(name)
    if path is not None and shipped is not None:
        name = name.replace(path, local_copy(shipped), 1)
    solver = get_solver(name, time_limit)
    plans = solver.solve(part, seed=seed)
    stats = {k: int(v) for k, v in (getattr(solver, "stats", None) or {}).items()}
    return {"plans": [p.to_json() for p in plans], "stats": stats}


def _check_plans_json(res: Any, task: Any) -> str | None:
    """What is wrong with a chunk's plans read back from a --resume folder (None: nothing)."""
    if not isinstance(res, dict) or not isinstance(res.get("plans"), list):
        return "expected an object with a list 'plans'"
    if len(res["plans"]) != task.size:
        return f"{len(res['plans'])} plans for {task.size} instances"
    stats = res.get("stats")
    if not isinstance(stats, dict) or not all(
        isinstance(v, int) and not isinstance(v, bool) for v in stats.values()
    ):
        return "expected an object 'stats' of integers"
    try:
        plans = [plan_from_json(p, f"plan {i}") for i, p in enumerate(res["plans"])]
    except HarvestError as e:
        return str(e)
    for i, (inst, plan) in enumerate(zip(task.args[2], plans, strict=True)):
        ok = len(plan.routes) == inst.n_arms and all(
            0 <= p.target < inst.n_targets for r in plan.routes for p in r
        )
        if not ok:
            return (
                f"plan {i} does not fit its instance ({inst.n_arms} arms, {inst.n_targets} targets)"
            )
    return None


def solve_on_ray(
    instances: Sequence[Instance],
    methods: Sequence[str],
    seed: int,
    time_limit: float | None,
    address: str,
    resume: Path | None,
    keep: bool = False,
) -> tuple[dict[str, list[Plan]], dict[str, dict[str, int]]]:
    """Every method's plans from Ray tasks (:mod:`marl_harvest.cluster`): the same chunks and
    seeds as a local run, so deterministic methods give the same plans. ``keep``: leave Ray up
    for the caller's next call (which then ends it with ``cluster.disconnect``)."""
    import dataclasses

    from marl_harvest.cluster import (
        JobFolder,
        Task,
        connect,
        disconnect,
        file_digest,
        run_tasks,
        ship_file,
    )

    tasks, owners, paths = [], [], {}
    for name in methods:
        path = method_file(name)
        if path is not None:
            paths[path] = file_digest(path)
        chunk = _chunk(get_solver(name, time_limit), len(instances))
        for i in range(0, len(instances), chunk):
            part = list(instances[i : i + chunk])
            tasks.append(Task(f"{safe_file_name(name)}__{i}",
                              f"{name} on instances {i}..{i + len(part) - 1}", len(part),
                              (name, path, part, seed + i, time_limit)))  # fmt: skip
            owners.append(name)
    import hashlib
    import json

    digest = hashlib.sha256(json.dumps([i.to_json() for i in instances]).encode()).hexdigest()
    job = {"command": "evaluate", "instances": digest, "count": len(instances), "seed": seed,
           "time_limit": time_limit, "tasks": [t.key for t in tasks],
           "policies": paths}  # fmt: skip
    folder = JobFolder(resume, job) if resume is not None else None
    if folder is not None:  # a bad folder is one line before Ray starts
        folder.verify(tasks, _check_plans_json)
    ray = connect(address)
    try:
        shipped = {p: ship_file(ray, p) for p in paths}
        tasks = [dataclasses.replace(t, args=(t.args[0], shipped.get(t.args[1]) if t.args[1]
                                              else None, *t.args[2:]))
                 for t in tasks]  # fmt: skip
        total = sum(t.size for t in tasks)
        with tqdm(total=total, desc="evaluate (ray)", unit="inst", file=sys.stderr,
                  disable=not sys.stderr.isatty(), leave=False) as bar:  # fmt: skip
            results = run_tasks(ray, evaluate_task, tasks, folder, bar, _check_plans_json)
    finally:
        if not keep:
            disconnect(ray)
    plans: dict[str, list[Plan]] = {name: [] for name in methods}
    stats: dict[str, dict[str, int]] = {name: {} for name in methods}
    for name, res in zip(owners, results, strict=True):
        plans[name] += [plan_from_json(p, f"{name} plan") for p in res["plans"]]
        for k, v in res["stats"].items():
            stats[name][k] = stats[name].get(k, 0) + int(v)
    return plans, stats


def evaluate(
    instances: Sequence[Instance],
    methods: Sequence[str],
    seed: int = 0,
    time_limit: float | None = None,
    ray: str | None = None,
    resume: Path | None = None,
) -> tuple[list[MethodResult], dict[str, list[Plan]], str | None]:
    """Run every method; return the rows, the plans by method, and the reference's name.
    ``ray``: on a Ray cluster (None: here; "" a local Ray; "auto" or HOST:PORT), with
    ``resume`` the folder of its finished tasks."""
    plans: dict[str, list[Plan]] = {}
    valid_kind: dict[str, bool] = {}
    notes: dict[str, str] = {}
    remote: dict[str, dict[str, int]] = {}
    if ray is not None:
        plans, remote = solve_on_ray(instances, methods, seed, time_limit, ray, resume)
    elif resume is not None:
        raise HarvestError("--resume DIR: the finished tasks of a --ray run; add --ray")
    for name in methods:
        solver = get_solver(name, time_limit)
        if ray is None:
            plans[name] = solve_with_progress(solver, instances, seed, desc=name)
        valid_kind[name] = is_valid_plan_method(solver)
        st = getattr(solver, "stats_total", None) or remote.get(name)
        if st and "repaired" in st:
            notes[name] = (
                f"{st['repaired']}/{st.get('instances', len(instances))} instances repaired"
            )
            notes[name] += f" ({st.get('repairs', 0)} repairs)"
    ms = {k: np.array([p.makespan for p in v]) for k, v in plans.items()}
    ref = "exact" if "exact" in ms else ("relaxed_bound" if "relaxed_bound" in ms else None)
    verdict: dict[str, str] = {}
    for name in methods:
        if valid_kind[name]:
            bad = sum(1 for i, p in zip(instances, plans[name], strict=True) if validate(i, p))
            verdict[name] = "yes" if bad == 0 else f"no ({bad})"
        else:
            verdict[name] = "bound"
    fully_valid = [k for k in methods if verdict[k] == "yes"]  # "best" is a valid plan
    best = np.min([ms[k] for k in fully_valid], axis=0) if fully_valid else None
    rows = []
    for name in methods:
        valid = verdict[name]
        rows.append(
            MethodResult(
                method=name,
                mean=float(ms[name].mean()),
                std=float(ms[name].std()),
                gap_ref_pct=None if ref is None else float(100 * (ms[name] / ms[ref] - 1).mean()),
                gap_best_pct=float("nan")
                if best is None
                else float(100 * (ms[name] / best - 1).mean()),
                time_s=float(np.mean([p.solve_time_s for p in plans[name]])),
                valid=valid,
                notes=notes.get(name, ""),
            )
        )
    return rows, plans, ref


def format_table(rows: Sequence[MethodResult], ref: str | None) -> str:
    """A Markdown table, ready for the README."""
    ref_col = f"gap to {ref}" if ref else "gap to ref"
    lines = [
        f"| method | makespan (mean ± std) | {ref_col} | gap to best | time / instance | valid |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        gap = "–" if r.gap_ref_pct is None else f"{r.gap_ref_pct:+.2f} %"
        lines.append(
            f"| {r.method} | {r.mean:.3f} ± {r.std:.3f} | {gap} | {r.gap_best_pct:+.2f} % "
            f"| {_fmt_time(r.time_s)} | {r.valid} |"
        )
    lines += [f"\n{r.method}: {r.notes}" for r in rows if r.notes]
    return "\n".join(lines)


def _fmt_time(t: float) -> str:
    return f"{t * 1e3:.2f} ms" if t < 1 else f"{t:.2f} s"


def results_files(methods: Sequence[str]) -> list[str]:
    """The files :func:`write_results` writes in its folder, for these methods."""
    plans = [f"plans_{safe_file_name(name)}.json" for name in methods]
    return ["instances.json", *plans, "summary.json", "summary.csv", "makespans.csv"]


def write_results(
    out: Path,
    instances: Sequence[Instance],
    rows: Sequence[MethodResult],
    plans: dict[str, list[Plan]],
    meta: dict,
) -> None:
    """summary.json, summary.csv, makespans.csv (instance x method), instances and plans."""
    out.mkdir(parents=True, exist_ok=True)
    write_instances(out / "instances.json", instances)
    for (name, ps), file in zip(plans.items(), results_files(list(plans))[1:], strict=False):
        write_plans(out / file, name, ps)
    summary = {
        **meta,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "rows": [asdict(r) for r in rows],
    }
    atomic_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(asdict(rows[0])))
    w.writeheader()
    w.writerows(asdict(r) for r in rows)
    atomic_text(out / "summary.csv", buf.getvalue())
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["instance", *plans])
    for i in range(len(instances)):
        w.writerow([i, *(f"{plans[k][i].makespan:.9g}" for k in plans)])
    atomic_text(out / "makespans.csv", buf.getvalue())
