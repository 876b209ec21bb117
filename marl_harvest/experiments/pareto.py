"""Beyond the thesis: the quality-time front, every method at every budget it supports.

A single budget per method hides which method is best at 10 ms and which at 1 s; this runs
each method at the per-instance budgets it can honour (its greedy or first solution, then
10 ms to 10 s) on cube10 with 2-4 arms, cube20 with 2-4 arms, 50 targets with 2 arms and the
apple tree, one instance at a time on one thread, and reports the mean gap of each to the best
known plan of every instance: the proven optimum where ``exact`` finishes, otherwise the best
plan any method of the run found.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.experiments.common import (
    REPO,
    Options,
    PolicyRef,
    bullets,
    format_time,
    notes_section,
    progress_bar,
    repository_file,
    resolve_policies,
)
from marl_harvest.experiments.plotting import png_path, pyplot, save_figure
from marl_harvest.inputs import MAX_TIME_LIMIT
from marl_harvest.problem import Instance, validate
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.solvers import Solver

#: The budgets of the issue: the greedy / first solution, then seconds per instance.
BUDGETS = ["greedy", "0.01", "0.1", "1", "10"]
QUICK_BUDGETS = ["greedy", "0.01"]
#: (name, arms, targets, whether exact runs); a scenario file of that name is used if there is
#: one, otherwise the default cube scenario with that arm and target count.
SCENARIOS: list[tuple[str, int, int, bool]] = [
    ("cube10_2arm", 2, 10, True),
    ("cube10_3arm", 3, 10, True),
    ("cube10_4arm", 4, 10, True),
    ("cube20_2arm", 2, 20, True),
    # exact stops at its root bound here (the partition bound over m^20 splits does not fit
    # any budget), so it would only return its nearest-neighbour incumbent
    ("cube20_3arm", 3, 20, False),
    ("cube20_4arm", 4, 20, False),
    ("cube50_2arm", 2, 50, False),
    ("tree_2arm", 2, 30, False),
]
QUICK_SCENARIOS = ["cube10_2arm", "cube20_2arm"]
#: The shipped policies the experiment chooses from (per scenario, see :func:`pick_policy`).
POLICIES = [
    "cube10_2arm_multi",
    "cube10_3arm_multi",
    "cube20_2arm_multi",
    "cube20_3arm_multi",
    "cube20_4arm_multi",
    "tree_2arm_multi",
]
#: Method -> the budgets it runs at ("greedy": its constructive plan; "timed": every budget
#: in seconds). exact runs once, at its own limit, and is reported apart.
METHODS: dict[str, str] = {
    "nearest_neighbour": "greedy",
    "nearest_neighbour+ls": "timed",
    "ortools": "both",  # greedy: the first solution (PATH_CHEAPEST_ARC), executed
    "policy greedy": "greedy",
    "policy sampled": "timed",
    "policy+search": "timed",
}
#: Where an anytime method's curve starts: the greedy plan it improves on.
STARTS = {
    "nearest_neighbour+ls": "nearest_neighbour",
    "policy sampled": "policy greedy",
    "policy+search": "policy greedy",
    "ortools": "ortools",
}
POLICY_METHODS = ("policy greedy", "policy sampled", "policy+search")
EXACT_LIMIT = 10.0
QUICK_EXACT_LIMIT = 1.0
#: Relative slack below a proven optimum before a plan counts as beating it (a bug).
OPT_RTOL = 1e-9


# ----------------------------------------------------------------------------- the goals
# The goals, as data: :func:`goals` checks each row of GOALS on a run, in order, and
# the report lists what it finds. A goal naming its scenarios is listed as "not in this run"
# where its figures are missing; one for every scenario is checked on each scenario run.


@dataclass(frozen=True)
class GapGoal:
    """``method`` at ``budget`` within ``limit`` (the mean gap) of the reference."""

    method: str
    budget: str  # a budget label: "greedy" or seconds
    limit: float  # the largest mean gap that meets it (0.003: 0.3 %)
    scenarios: tuple[str, ...] = ()  # (): every scenario of the run
    reference: str = "the best known"  # how the goal's title names the reference


@dataclass(frozen=True)
class BeatsGoal:
    """``method``'s mean makespan at least ``margin`` (relative) below each of ``others``' at
    every timed budget of at least ``min_budget`` seconds, on every scenario of the run."""

    method: str
    others: tuple[str, ...]
    min_budget: float
    margin: float = 0.0
    margins: tuple[tuple[str, float], ...] = ()  # (scenario, margin) where it is not ``margin``


@dataclass(frozen=True)
class ProofGoal:
    """exact proves every instance of ``scenario`` in at most ``mean_s`` seconds on average."""

    scenario: str
    mean_s: float


GOALS: tuple[GapGoal | BeatsGoal | ProofGoal, ...] = (
    GapGoal("policy+search", "1", 0.003, ("cube10_2arm", "cube10_3arm", "cube10_4arm"),
            reference="the optimum"),
    GapGoal("policy+search", "1", 0.005, ("cube20_2arm",), reference="the optimum"),
    BeatsGoal("policy+search", ("nearest_neighbour+ls", "ortools"), min_budget=0.1,
              margins=(("cube20_4arm", 0.01), ("cube50_2arm", 0.01))),
    GapGoal("policy greedy", "greedy", 0.03),
    ProofGoal("cube20_2arm", mean_s=10.0),
)  # fmt: skip


# ----------------------------------------------------------------------------- options


def budgets(opts: Options) -> list[str]:
    """The budget labels to run, checked: ``greedy`` and/or positive seconds, no repeats."""
    raw = opts.budgets if opts.budgets is not None else (QUICK_BUDGETS if opts.quick else BUDGETS)
    out: list[str] = []
    for b in raw:
        b = b.strip()
        if b != "greedy":
            try:
                s = float(b)
            except ValueError:
                s = math.nan
            if not (math.isfinite(s) and 0 < s <= 3600):
                raise HarvestError(f"--budgets: {b!r} is neither 'greedy' nor seconds in (0, 3600]")
            b = f"{s:g}"
        if b in out:
            raise HarvestError(f"--budgets: {b} given twice")
        out.append(b)
    if not out:
        raise HarvestError("--budgets: no budget given")
    timed = sorted(float(b) for b in out if b != "greedy")
    return (["greedy"] if "greedy" in out else []) + [f"{s:g}" for s in timed]


def scenario_names(opts: Options) -> list[str]:
    """The scenarios to run (``--scenarios``, in the experiment's order), checked."""
    known = [s[0] for s in SCENARIOS]
    if opts.scenarios is None:
        return QUICK_SCENARIOS if opts.quick else known
    names = [s.strip() for s in opts.scenarios if s.strip()]
    for s in names:
        if s not in known:
            raise HarvestError(
                f"--scenarios: unknown scenario {s!r}; available: {', '.join(known)}"
            )
    if not names:
        raise HarvestError("--scenarios: no scenario given")
    return [s for s in known if s in names]


def exact_limit(opts: Options) -> float:
    if opts.exact_limit is not None:
        if not (math.isfinite(opts.exact_limit) and 0 < opts.exact_limit <= MAX_TIME_LIMIT):
            raise HarvestError(
                f"--exact-limit must be > 0 seconds and at most {MAX_TIME_LIMIT:g}, got "
                f"{opts.exact_limit}"
            )
        return opts.exact_limit
    return QUICK_EXACT_LIMIT if opts.quick else EXACT_LIMIT


def load_case(name: str) -> tuple[Scenario, str]:
    """The scenario of that name and where it comes from (its file, or built in code)."""
    _, arms, targets, _ = next(s for s in SCENARIOS if s[0] == name)
    path = REPO / "scenarios" / f"{name}.toml"
    if path.exists():
        return load_scenario(path), f"scenarios/{name}.toml"
    return Scenario(name=name, arms=arms, targets=targets), "the default cube (built in code)"


def _kind(scenario: Scenario) -> str:
    return type(scenario.generator).__name__


def pick_policy(scenario: Scenario, refs: Sequence[PolicyRef]) -> PolicyRef | None:
    """The policy for a scenario: one that can act with its arm count, trained on the same
    distribution if any is, then the closest arm count, then the closest target count."""

    def key(r: PolicyRef) -> tuple[int, int, float, str]:
        kind = None
        trained = repository_file(r.trained_scenario)  # never a file outside the repository
        if trained is not None:
            kind = _kind(load_scenario(trained))
        n = r.trained_targets
        return (
            int(kind != _kind(scenario)),
            abs(r.n_arms - scenario.arms),
            abs(math.log(n / scenario.targets)) if n else math.inf,
            r.label,
        )

    able = [r for r in refs if r.serves(scenario.arms) and r.decoder == "pointer"]
    return min(able, key=key) if able else None


# ----------------------------------------------------------------------------- running


def make_solver(method: str, budget: str, policy: PolicyRef | None) -> Solver:
    """The solver of one point of the front (one method at one budget)."""
    from marl_harvest.solvers.local_search import ImprovedSolver
    from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver
    from marl_harvest.solvers.ortools_solver import OrtoolsSolver
    from marl_harvest.solvers.policy_search import PolicySearchSolver, SearchConfig
    from marl_harvest.solvers.policy_solver import PolicySolver

    s = None if budget == "greedy" else float(budget)
    if method == "nearest_neighbour":
        return NearestNeighbourSolver()
    if method == "nearest_neighbour+ls":
        return ImprovedSolver(NearestNeighbourSolver(), time_limit=s or 0.0)
    if method == "ortools":
        return OrtoolsSolver(time_limit=None, solution_limit=1) if s is None else OrtoolsSolver(s)
    assert policy is not None
    if method == "policy greedy":
        return PolicySolver(policy.path)
    if method == "policy sampled":  # sampling on the 8 images for the whole budget, no search
        only = SearchConfig(sample_frac=1.0, search_frac=1.0, beam=0, polish=0)
        return PolicySearchSolver(policy.path, time_limit=s, config=only)
    if method == "policy+search":
        return PolicySearchSolver(policy.path, time_limit=s)
    raise ValueError(method)


@dataclass
class Point:
    """One method at one budget on one scenario's instances."""

    method: str
    budget: str  # "greedy", seconds as text, or "exact" for the exact run
    makespans: np.ndarray
    times: np.ndarray  # wall seconds per instance, solve call included
    invalid: int = 0
    error: str | None = None  # a method that failed at this budget (e.g. no routing in time)
    proven: np.ndarray | None = None  # exact only
    gaps: np.ndarray | None = None  # filled once the reference is known
    cpu: np.ndarray | None = None  # CPU seconds of this process per instance (its share)

    def cpu_share(self) -> float | None:
        """CPU time over wall time: below 1 where the machine's load took the CPU away."""
        if self.cpu is None or not len(self.times) or self.times.sum() <= 0:
            return None
        return float(self.cpu.sum() / self.times.sum())

    def info(self) -> dict[str, Any]:
        ok = self.error is None
        return {
            "method": self.method,
            "budget": self.budget,
            "error": self.error,
            "invalid": self.invalid,
            "mean_makespan": float(self.makespans.mean()) if ok else None,
            "mean_time_s": float(self.times.mean()) if ok else None,
            "max_time_s": float(self.times.max()) if ok else None,
            "mean_gap": float(self.gaps.mean()) if ok and self.gaps is not None else None,
            "max_gap": float(self.gaps.max()) if ok and self.gaps is not None else None,
            "makespans": self.makespans if ok else None,
            "times_s": self.times if ok else None,
            "gaps": self.gaps if ok else None,
            "cpu_share": self.cpu_share(),
            **({"proven": self.proven} if self.proven is not None else {}),
        }


def _solve_point(
    solver: Solver, method: str, budget: str, insts: Sequence[Instance], seed: int, tick: Callable
) -> Point:
    """Solve the instances one at a time (a budget is per instance), timing each call."""
    ms, ts, cpu, bad = [], [], [], 0
    for i, inst in enumerate(insts):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            plan = solver.solve([inst], seed=seed + i)[0]
        except HarvestError as e:
            tick(len(insts) - i)
            return Point(method, budget, np.array([]), np.array([]), error=str(e).splitlines()[0])
        ts.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        bad += bool(validate(inst, plan))
        ms.append(plan.makespan)
        tick(1)
    return Point(method, budget, np.array(ms), np.array(ts), invalid=bad, cpu=np.array(cpu))


def _solve_exact(insts: Sequence[Instance], limit: float, tick: Callable) -> Point:
    from marl_harvest.solvers.exact import ExactSolver

    solver = ExactSolver(time_limit=limit, on_limit="return", progress=False)
    ms, ts, cpu, proven, bad = [], [], [], [], 0
    for inst in insts:
        t0, c0 = time.perf_counter(), time.process_time()
        plan = solver.solve([inst])[0]
        ts.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        bad += bool(validate(inst, plan))
        ms.append(plan.makespan)
        proven.append(bool(solver.last_proven[0]))
        tick(1)
    return Point(
        "exact",
        "exact",
        np.array(ms),
        np.array(ts),
        bad,
        proven=np.array(proven),
        cpu=np.array(cpu),
    )


@dataclass
class Case:
    """One scenario's front: its points, the reference and where the reference comes from."""

    name: str
    source: str
    arms: int
    targets: int
    policy: PolicyRef | None
    points: list[Point]
    reference: np.ndarray
    proven: int  # instances whose reference is a proven optimum
    below_optimum: int  # valid plans shorter than a proven optimum (would be a bug)

    def point(self, method: str, budget: str) -> Point | None:
        return next((p for p in self.points if p.method == method and p.budget == budget), None)


@dataclass
class Pareto:
    count: int
    budgets: list[str]
    exact_limit: float
    cases: list[Case]
    skipped: list[str]
    invalid: int = 0
    below_optimum: int = 0

    @property
    def ok(self) -> bool:
        return self.invalid == 0 and self.below_optimum == 0


def _jobs(budgets_: Sequence[str], policy: PolicyRef | None) -> list[tuple[str, str]]:
    out = []
    for method, kind in METHODS.items():
        if method in POLICY_METHODS and policy is None:
            continue
        for b in budgets_:
            greedy = b == "greedy"
            if (kind == "greedy" and greedy) or (kind == "timed" and not greedy) or kind == "both":
                out.append((method, b))
    return out


def _reference(points: Sequence[Point], n: int) -> tuple[np.ndarray, int, int]:
    """Per instance: the proven optimum where exact proved it, else the best valid plan found."""
    valid = [p for p in points if p.error is None and p.invalid == 0]
    best = np.min([p.makespans for p in valid], axis=0) if valid else np.full(n, np.nan)
    ref, proven, below = best.copy(), 0, 0
    exact = next((p for p in points if p.method == "exact" and p.proven is not None), None)
    if exact is not None and exact.invalid == 0:
        opt = exact.proven
        ref[opt] = exact.makespans[opt]
        proven = int(opt.sum())
        below = int(np.sum(best[opt] < exact.makespans[opt] * (1 - OPT_RTOL)))
    return ref, proven, below


def _workers(opts: Options, n_cases: int) -> int:
    jobs = 1 if opts.jobs is None else opts.jobs
    if not 1 <= jobs <= 64:
        raise HarvestError(f"--jobs must be between 1 and 64, got {jobs}")
    return min(jobs, n_cases)


def _run_case(
    name: str,
    scen: Scenario,
    source: str,
    ref: PolicyRef | None,
    jobs: list[tuple[str, str]],
    run_exact: bool,
    count: int,
    seed: int,
    limit: float,
    tick: Callable[..., None],
) -> Case:
    """One scenario's front: every job in turn on the same instances, one at a time."""
    insts = scen.generate(count, seed)
    points: list[Point] = []
    tty = sys.stderr.isatty()
    for method, b in jobs + ([("exact", "exact")] if run_exact else []):
        tick(0, f"{name} {method} {b}")
        t0 = time.perf_counter()
        if method == "exact":
            p = _solve_exact(insts, limit, tick)
        else:
            solver = make_solver(method, b, ref)
            if b == "greedy":  # compile / cache warm-up outside the timing
                solver.solve([insts[0]], seed=seed)
            p = _solve_point(solver, method, b, insts, seed, tick)
        points.append(p)
        if not tty:  # a log line per point for runs in the background
            share = p.cpu_share()
            what = p.error or f"mean makespan {p.makespans.mean():.4f}, CPU {share:.0%}"
            print(
                f"pareto: {name} {method} {b}: {what} "
                f"({time.perf_counter() - t0:.1f} s, {len(points) * count} solves of {name})",
                file=sys.stderr,
                flush=True,
            )
    return _finish_case(name, scen, source, ref, points, count)


def _finish_case(
    name: str, scen: Scenario, source: str, ref: PolicyRef | None, points: list[Point], count: int
) -> Case:
    """The case of these points: the reference per instance, and every point's gaps to it."""
    reference, proven, below = _reference(points, count)
    for p in points:
        if p.error is None:
            p.gaps = p.makespans / reference - 1
    return Case(name, source, scen.arms, scen.targets, ref, points, reference, proven, below)


# ----------------------------------------------------------------------------- on Ray

#: Instances per Ray task (small enough to balance; a budget is per instance either way).
RAY_CHUNK = 5


def _point_json(p: Point) -> dict[str, Any]:
    return {"makespans": p.makespans.tolist(), "times": p.times.tolist(),
            "cpu": None if p.cpu is None else p.cpu.tolist(), "invalid": p.invalid,
            "error": p.error,
            "proven": None if p.proven is None else p.proven.tolist()}  # fmt: skip


def ray_task(method: str, b: str, ref: PolicyRef | None, shipped: Any, insts: list[Instance],
             seed: int, limit: float) -> dict[str, Any]:  # fmt: skip
    """One Ray task (on a worker): one method at one budget on a chunk of instances, the first
    of which is instance ``seed - opts.seed`` of the case (so instance i keeps seed + i)."""
    import dataclasses

    from marl_harvest.cluster import local_copy

    def tick(k: int, where: str = "") -> None:
        pass

    if method == "exact":
        return _point_json(_solve_exact(insts, limit, tick))
    if ref is not None and shipped is not None:
        ref = dataclasses.replace(ref, path=local_copy(shipped))
    solver = make_solver(method, b, ref)
    if b == "greedy":  # compile / cache warm-up outside the timing, as run locally
        solver.solve([insts[0]], seed=seed)
    return _point_json(_solve_point(solver, method, b, insts, seed, tick))


def _check_point_json(res: Any, task: Any) -> str | None:
    """What is wrong with a chunk's result read back from a --resume folder (None: nothing)."""
    keys = ("makespans", "times", "cpu", "invalid", "error", "proven")
    if not isinstance(res, dict) or any(k not in res for k in keys):
        return f"expected an object with the keys {', '.join(keys)}"
    if res["error"] is not None:
        return None if isinstance(res["error"], str) else "'error' must be a string or null"
    for k in ("makespans", "times", "cpu"):
        v = res[k]
        if (
            not isinstance(v, list)
            or len(v) != task.size
            or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in v
            )
        ):
            return f"'{k}' must be {task.size} finite numbers"
    if not isinstance(res["invalid"], int) or isinstance(res["invalid"], bool):
        return "'invalid' must be an integer"
    p = res["proven"]
    if p is not None and not (isinstance(p, list) and len(p) == task.size
                              and all(isinstance(x, bool) for x in p)):  # fmt: skip
        return f"'proven' must be null or {task.size} booleans"
    return None


def _cat(parts: list[dict[str, Any]], key: str) -> np.ndarray:
    """One point's ``key`` over its chunks, in instance order."""
    return np.concatenate([np.asarray(r[key]) for r in parts])


def _run_cases_on_ray(plan: list, count: int, opts: Options, limit: float, bar: Any) -> list[Case]:
    """The job's tasks on Ray (:mod:`marl_harvest.cluster`), then each case as locally."""
    import dataclasses

    from marl_harvest.cluster import (
        JobFolder,
        Task,
        chunks,
        connect,
        disconnect,
        file_digest,
        run_tasks,
        ship_file,
    )

    tasks, keys = [], []
    for name, scen, _, ref, jobs, run_exact in plan:
        insts = scen.generate(count, opts.seed)
        for method, b in jobs + ([("exact", "exact")] if run_exact else []):
            for part in chunks(count, RAY_CHUNK):
                what = f"{name} {method} {b} on instances {part.start}..{part.stop - 1}"
                key = f"{name}__{method}__{b}__{part.start}".replace(" ", "_")
                args = (method, b, ref, None, [insts[i] for i in part], opts.seed + part.start,
                        limit)  # fmt: skip
                tasks.append(Task(key, what, len(part), args))
                keys.append((name, method, b))
    paths = sorted({r.path for *_, r, _, _ in plan if r is not None})
    job = {"experiment": "pareto", "count": count, "seed": opts.seed, "exact_limit": limit,
           "tasks": [t.key for t in tasks],
           "policies": {p: file_digest(p) for p in paths}}  # fmt: skip
    folder = JobFolder(opts.resume, job) if opts.resume is not None else None
    if folder is not None:  # a bad folder is one line before Ray starts
        folder.verify(tasks, _check_point_json)
    ray = connect(opts.ray)
    try:
        shipped = {p: ship_file(ray, p) for p in paths}
        tasks = [dataclasses.replace(t, args=(*t.args[:3], shipped.get(t.args[2].path)
                                              if t.args[2] is not None else None, *t.args[4:]))
                 for t in tasks]  # fmt: skip
        results = run_tasks(ray, ray_task, tasks, folder, bar, _check_point_json)
    finally:
        disconnect(ray)
    by_point: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for key, res in zip(keys, results, strict=True):
        by_point.setdefault(key, []).append(res)
    cases = []
    for name, scen, source, ref, jobs, run_exact in plan:
        points = []
        for method, b in jobs + ([("exact", "exact")] if run_exact else []):
            parts = by_point[(name, method, b)]
            err = next((r["error"] for r in parts if r["error"]), None)
            if err is not None:
                points.append(Point(method, b, np.array([]), np.array([]), error=err))
                continue
            proven = _cat(parts, "proven").astype(bool) if parts[0]["proven"] is not None else None
            points.append(Point(method, b, _cat(parts, "makespans"), _cat(parts, "times"),
                                sum(r["invalid"] for r in parts), None, proven, None,
                                _cat(parts, "cpu")))  # fmt: skip
        cases.append(_finish_case(name, scen, source, ref, points, count))
    return cases


def _case_in_process(args: tuple, progress: Any) -> Case:
    """:func:`_run_case` in a worker process: one thread, progress through the queue."""
    import torch

    torch.set_num_threads(1)

    def tick(k: int, where: str = "") -> None:
        progress.put((k, where))

    return _run_case(*args, tick)


def _run_cases_in_processes(
    plan: list, count: int, seed: int, limit: float, workers: int, bar: Any
) -> list[Case]:
    """The scenarios in ``workers`` processes of one thread each (spawned: no shared state);
    every scenario's methods still alternate on the same process, so its ratios hold."""
    import multiprocessing as mp
    import queue
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        progress = manager.Queue()
        futures = [
            pool.submit(_case_in_process, (*case, count, seed, limit), progress) for case in plan
        ]
        while True:
            finished = all(f.done() for f in futures)
            try:
                k, where = progress.get(timeout=0.5)
            except queue.Empty:
                if finished:
                    break
                continue
            bar.update(k)
            if where:
                bar.set_postfix_str(where)
        return [f.result() for f in futures]  # a worker's error is raised here


def compute(opts: Options) -> Pareto:
    """Every method at every budget it supports, on every scenario, one instance at a time."""
    count = opts.n(100, 2)
    if opts.time_limit is not None:
        raise HarvestError("pareto: --time-limit does not apply; use --budgets and --exact-limit")
    budget_list, names, limit = budgets(opts), scenario_names(opts), exact_limit(opts)
    skipped: list[str] = []
    refs = resolve_policies(opts, POLICIES, skipped)
    from marl_harvest.solvers.ortools_solver import clear_route_cache

    clear_route_cache()  # a cached routing would report no time
    loaded = [(name, *load_case(name)) for name in names]
    plan: list[tuple[str, Scenario, str, PolicyRef | None, list[tuple[str, str]], bool]] = []
    for name, scen, source in loaded:
        ref = pick_policy(scen, refs)
        if ref is None:
            skipped.append(f"{name}: no policy acts with {scen.arms} arms; policy rows left out")
        run_exact = next(s[3] for s in SCENARIOS if s[0] == name)
        plan.append((name, scen, source, ref, _jobs(budget_list, ref), run_exact))
    total = count * sum(len(jobs) + run_exact for *_, jobs, run_exact in plan)
    workers = _workers(opts, len(plan))
    if opts.resume is not None and opts.ray is None:
        raise HarvestError("--resume DIR: the finished tasks of a --ray run; add --ray")
    with progress_bar(total, "pareto") as bar:
        if opts.ray is not None:
            if opts.jobs is not None:
                raise HarvestError("--jobs and --ray: choose one (Ray uses the cluster's CPUs)")
            cases = _run_cases_on_ray(plan, count, opts, limit, bar)
        elif workers == 1:

            def tick(k: int, where: str = "") -> None:
                bar.update(k)
                if where:
                    bar.set_postfix_str(where)

            cases = [_run_case(*case, count, opts.seed, limit, tick) for case in plan]
        else:
            cases = _run_cases_in_processes(plan, count, opts.seed, limit, workers, bar)
    invalid = sum(p.invalid for c in cases for p in c.points)
    below = sum(c.below_optimum for c in cases)
    return Pareto(count, budget_list, limit, cases, skipped, invalid, below)


# ----------------------------------------------------------------------------- report


def _budget_title(b: str) -> str:
    return "greedy / first" if b == "greedy" else format_time(float(b))


def _gap(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:+.2f} %"


def _cell(p: Point | None, bold: bool = False) -> str:
    if p is None:
        return "–"
    if p.error is not None:
        return "no plan"
    g = _gap(float(p.gaps.mean()) if p.gaps is not None else None)
    bad = f", {p.invalid} invalid" if p.invalid else ""
    return f"{'**' + g + '**' if bold else g} ({format_time(float(p.times.mean()))}{bad})"


def _ref_text(c: Case, count: int) -> str:
    if c.proven == count:
        return "the proven optimum"
    if c.proven:
        return f"the proven optimum on {c.proven}/{count}, the best plan found on the rest"
    return "the best plan any method found"


def _policy_text(c: Case) -> str:
    if c.policy is None:
        return "no policy"
    r = c.policy
    n = f"n = {r.trained_targets}, " if r.trained_targets else ""
    return f"`{r.label}` (trained {n}m = {r.n_arms})"


def _start_point(c: Case, method: str, b: str) -> Point | None:
    """``method`` at budget ``b``; at "greedy", the plan an anytime method starts from."""
    return c.point(STARTS.get(method, method) if b == "greedy" else method, b)


def _mean_gap(c: Case, method: str, b: str) -> float | None:
    p = _start_point(c, method, b)
    if p is None or p.error is not None or p.gaps is None:
        return None
    return float(p.gaps.mean())


def _goal(goal: str, met: bool | None, detail: str) -> dict[str, Any]:
    return {"goal": goal, "met": met, "detail": detail}


def _check_gap(g: GapGoal, data: Pareto) -> list[dict[str, Any]]:
    by = {c.name: c for c in data.cases}
    at = "" if g.budget == "greedy" else f" at {format_time(float(g.budget))}"
    out = []
    for name in g.scenarios or [c.name for c in data.cases]:
        title = f"{g.method}{at} within {100 * g.limit:g} % of {g.reference} on {name}"
        c = by.get(name)
        gap = _mean_gap(c, g.method, g.budget) if c else None
        if gap is None:
            if g.scenarios:
                out.append(_goal(title, None, "not in this run"))
            continue
        t = format_time(float(_start_point(c, g.method, g.budget).times.mean()))
        out.append(_goal(title, gap <= g.limit,
                         f"{_gap(gap)} in {t} (against {_ref_text(c, data.count)})"))  # fmt: skip
    return out


def _check_beats(g: BeatsGoal, data: Pareto) -> list[dict[str, Any]]:
    margins = dict(g.margins)
    out = []
    for c in data.cases:
        margin = margins.get(c.name, g.margin)
        want = f"at least {100 * margin:g} % better than" if margin else "at least as good as"
        for b in (b for b in data.budgets if b != "greedy" and float(b) >= g.min_budget):
            s = c.point(g.method, b)
            if s is None or s.error is not None:
                continue
            for other in g.others:
                o = c.point(other, b)
                if o is None or o.error is not None:
                    continue
                ratio = float(o.makespans.mean() / s.makespans.mean() - 1)
                out.append(_goal(
                    f"{g.method} {want} {other} at {format_time(float(b))} on {c.name}",
                    ratio >= margin - 1e-12,
                    f"{other} mean makespan {100 * ratio:+.2f} % relative to {g.method} (gaps "
                    f"{_gap(float(o.gaps.mean()))} in {format_time(float(o.times.mean()))} vs "
                    f"{_gap(float(s.gaps.mean()))} in {format_time(float(s.times.mean()))})",
                ))  # fmt: skip
    return out


def _check_proof(g: ProofGoal, data: Pareto) -> list[dict[str, Any]]:
    _, arms, targets, _ = next(s for s in SCENARIOS if s[0] == g.scenario)
    title = (f"exact proves n = {targets}, m = {arms} in at most {g.mean_s:g} s per instance "
             "on average")  # fmt: skip
    c = next((c for c in data.cases if c.name == g.scenario), None)
    e = c.point("exact", "exact") if c else None
    if e is None:
        return [_goal(title, None, "not in this run")]
    t, k = float(e.times.mean()), int(e.proven.sum())
    return [_goal(title, k == data.count and t <= g.mean_s,
                  f"{k}/{data.count} proven within {data.exact_limit:g} s, mean {t:.2f} s, "
                  f"max {float(e.times.max()):.2f} s")]  # fmt: skip


_CHECKS: dict[type, Callable[[Any, Pareto], list[dict[str, Any]]]] = {
    GapGoal: _check_gap,
    BeatsGoal: _check_beats,
    ProofGoal: _check_proof,
}


def goals(data: Pareto) -> list[dict[str, Any]]:
    """The rows of :data:`GOALS` checked on this run, each with the figures that decide it
    (met None: not in this run)."""
    return [row for goal in GOALS for row in _CHECKS[type(goal)](goal, data)]


def _share_text(c: Case) -> str:
    """The CPU this process got over a scenario's timed solves: mean (lowest point)."""
    pts = [p for p in c.points if p.budget not in ("greedy", "exact") and p.cpu is not None]
    shares = [x for x in (p.cpu_share() for p in pts) if x is not None]
    if not shares:
        return "–"
    cpu = sum(float(p.cpu.sum()) for p in pts)
    wall = sum(float(p.times.sum()) for p in pts)
    return f"{cpu / wall:.0%} (lowest {min(shares):.0%})"


def headline(data: Pareto) -> list[str]:
    """One row per scenario: the greedy plans, and each anytime method at the timed budgets."""
    timed = [b for b in data.budgets if b != "greedy"]
    bud = " / ".join(format_time(float(b)) for b in timed)
    cols = []
    if "greedy" in data.budgets:
        cols += [("nearest_neighbour", "greedy"), ("policy greedy", "greedy"),
                 ("ortools first", "greedy")]  # fmt: skip
    cols += [(m, "timed") for m in ("nearest_neighbour+ls", "ortools", "policy sampled",
                                    "policy+search")]  # fmt: skip
    head = "| scenario (policy; reference) | " + " | ".join(
        m if k == "greedy" else f"{m} {bud}" for m, k in cols
    )
    head += " | exact proven | CPU share |"
    lines = [head, "|---|" + "---|" * (len(cols) + 2)]
    for c in data.cases:
        ref = "optimum" if c.proven == data.count else ("partly optimum" if c.proven else "best")
        pol = c.policy.label if c.policy else "no policy"
        cells = []
        for m, k in cols:
            if k == "greedy":
                p = c.point("ortools" if m == "ortools first" else m, "greedy")
                cells.append(
                    "–" if p is None or p.gaps is None
                    else f"{_gap(float(p.gaps.mean()))} ({format_time(float(p.times.mean()))})"
                )  # fmt: skip
            else:
                gs = [_mean_gap(c, m, b) if c.point(m, b) else None for b in timed]
                cells.append(" / ".join(_gap(g) for g in gs))
        e = c.point("exact", "exact")
        ex = (
            "–" if e is None
            else f"{int(e.proven.sum())}/{data.count} ({float(e.times.mean()):.2g} s)"
        )  # fmt: skip
        cpu = _share_text(c)
        lines.append(f"| {c.name} (`{pol}`; {ref}) | " + " | ".join(cells) + f" | {ex} | {cpu} |")
    return lines


def report(data: Pareto, opts: Options) -> tuple[str, dict[str, Any]]:
    """The headline table, one table per scenario (gap and time per budget), the goals."""
    notes = bullets(f"""
        - Gap = makespan / reference - 1 per instance, averaged; the reference of an instance is
          the proven optimum where exact proved it within its limit ({data.exact_limit:g} s),
          otherwise the best valid plan any method (any budget) of this run found for it.
          The time is the mean wall time per instance of one solve call, one instance at a
          time, one thread, everything included (the greedy plan of an anytime method too).
        - greedy / first: nearest_neighbour, the policy decoded greedily, and OR-Tools' first
          solution (PATH_CHEAPEST_ARC) executed under the collision rule. Timed budgets (seconds
          per instance): nearest_neighbour+ls (iterated local search from nearest neighbour,
          the budget on top of the greedy plan), ortools (guided local search until the budget,
          then the routes executed), policy sampled (`+search` with sampling on the 8
          symmetric images for the whole budget, no beam or local search), policy+search (the
          anytime planner: greedy, sampling, SGBS, local search).
        - exact runs once per instance with a {data.exact_limit:g} s limit from its
          nearest-neighbour incumbent, on the scenarios up to 20 targets with 2 arms and on
          n = 10; 'proven k/N' at a budget counts the instances it proved within that time.
          On cube20 with 3 and 4 arms it stops at the root bound, so it is not run there.
        - The policy of a scenario: a shipped policy that acts with its arm count (per-arm
          decoders only with their own), trained on the same distribution, then the closest arm
          count, then the closest target count.
        - Every budget is wall clock: on a shared machine a timed method does less in its
          budget than on an idle one; a scenario's methods ran one after the other in one
          process of one thread (with --jobs N, N such processes shared the scenarios), so
          they share the load. Instances and solver seeds follow --seed; the timed searches are not
          reproducible run to run (their work depends on the speed), the greedy ones are.
          'CPU share' is the process's CPU time over the wall time of the timed solves (1
          thread: 100 % at most): well below 100 %, the budgets bought that much less work.
    """)
    obj: dict[str, Any] = {
        "test_sets": {"instances": data.count, "seed": opts.seed},
        "budgets": data.budgets,
        "exact_limit": data.exact_limit,
        "scenarios": [],
        "invalid_plans": data.invalid,
        "below_proven_optimum": data.below_optimum,
        "notes": notes,
        "skipped": data.skipped,
    }
    md = [
        f"## pareto: the quality–time front, {data.count} instances per scenario, seed "
        f"{opts.seed}, budgets {', '.join(_budget_title(b) for b in data.budgets)}",
        "",
        "Mean gap to the best known plan per instance (and mean time per instance):",
        "",
        *headline(data),
        "",
    ]
    for c in data.cases:
        obj["scenarios"].append({
            "name": c.name,
            "source": c.source,
            "arms": c.arms,
            "targets": c.targets,
            "policy": c.policy.info() if c.policy else None,
            "reference": _ref_text(c, data.count),
            "proven": c.proven,
            "reference_makespans": c.reference,
            "below_proven_optimum": c.below_optimum,
            "points": [p.info() for p in c.points],
        })  # fmt: skip
        md += [
            f"### {c.name}: n = {c.targets}, m = {c.arms} ({c.source}); policy "
            f"{_policy_text(c)}; reference: {_ref_text(c, data.count)}",
            "",
            "| method | " + " | ".join(_budget_title(b) for b in data.budgets) + " |",
            "|---|" + "---|" * len(data.budgets),
        ]
        best = {}
        for b in data.budgets:
            gs = [float(p.gaps.mean()) for p in c.points if p.budget == b and p.gaps is not None]
            best[b] = min(gs) if gs else None
        for method in METHODS:
            if not any(p.method == method for p in c.points):
                continue
            cells = []
            for b in data.budgets:
                p = c.point(method, b)
                g = None if p is None or p.gaps is None else float(p.gaps.mean())
                cells.append(_cell(p, bold=g is not None and g == best[b]))
            md.append(f"| {method} | " + " | ".join(cells) + " |")
        e = c.point("exact", "exact")
        if e is not None:
            cells = []
            for b in data.budgets:
                if b == "greedy":
                    cells.append("–")
                else:
                    k = int(np.sum(e.proven & (e.times <= float(b))))
                    cells.append(f"proven {k}/{data.count}")
            md.append("| exact | " + " | ".join(cells) + " |")
            md += [
                "",
                f"exact: {int(e.proven.sum())}/{data.count} proven within "
                f"{data.exact_limit:g} s, mean {format_time(float(e.times.mean()))}, max "
                f"{format_time(float(e.times.max()))}; mean gap {_gap(float(e.gaps.mean()))}.",
            ]
        md += ["", f"CPU share of the timed solves (CPU time / wall time): {_share_text(c)}."]
        if c.below_optimum:
            md += ["", f"**{c.below_optimum} valid plans are shorter than a proven optimum.**"]
        md.append("")
    gl = goals(data)
    obj["goals"] = gl
    md += ["### The issue's goals on this run", "", "| goal | met | figures |", "|---|---|---|"]
    for g in gl:
        met = "–" if g["met"] is None else ("yes" if g["met"] else "**no**")
        md.append(f"| {g['goal']} | {met} | {g['detail']} |")
    md.append("")
    return "\n".join(md) + notes_section(notes, data.skipped), obj


# ----------------------------------------------------------------------------- figure


def figures(data: Pareto, path_prefix: Path) -> list[Path]:
    """Gap against time per instance (log), one panel per scenario, a curve per method."""
    plt = pyplot()
    cols = min(4, max(1, len(data.cases)))
    rows = math.ceil(len(data.cases) / cols) or 1
    f, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), dpi=120, squeeze=False)
    colour = {m: f"C{i}" for i, m in enumerate([*METHODS, "exact"])}
    for ax, c in zip(axes.flat, data.cases, strict=False):
        for method, kind in METHODS.items():
            pts = []
            start = STARTS.get(method)
            if kind == "timed" and start and (p := c.point(start, "greedy")) is not None:
                pts.append(p)  # an anytime method's curve starts at the plan it improves
            pts += [p for p in c.points if p.method == method]
            pts = [p for p in pts if p.gaps is not None]
            if not pts:
                continue
            xs = [float(p.times.mean()) for p in pts]
            ys = [100 * float(p.gaps.mean()) for p in pts]
            if kind == "greedy":  # a single plan: a square, drawn over the curves it starts
                style = {"marker": "s", "ms": 7, "ls": "none", "zorder": 3, "mfc": "none"}
            else:
                style = {"marker": "o", "ms": 4, "ls": "-"}
            ax.plot(xs, ys, color=colour[method], label=method, **style)
        e = c.point("exact", "exact")
        if e is not None and e.gaps is not None:
            ax.plot([float(e.times.mean())], [100 * float(e.gaps.mean())], marker="*", ms=11,
                    ls="none", color=colour["exact"],
                    label=f"exact ({int(e.proven.sum())}/{data.count} proven)")  # fmt: skip
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=0.1)  # linear below 0.1 %, so 0 (optimal) shows
        ax.set_ylim(bottom=0)
        ax.set_xlabel("time per instance (s)")
        ax.set_ylabel("gap to best known (%)")
        ax.set_title(f"{c.name}: n = {c.targets}, m = {c.arms}", fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(data.cases) :]:
        ax.set_visible(False)
    f.suptitle(f"the quality–time front, {data.count} instances per scenario, one thread",
               fontsize=11)  # fmt: skip
    f.tight_layout()
    path = png_path(path_prefix)
    save_figure(f, path)
    return [path]


__all__ = [
    "GOALS",
    "BeatsGoal",
    "GapGoal",
    "ProofGoal",
    "compute",
    "figures",
    "goals",
    "pick_policy",
    "report",
]
