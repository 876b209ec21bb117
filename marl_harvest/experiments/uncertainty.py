"""When the orchard disagrees with the plan: closed-loop coordination against plans, under
failed grasps and noisy durations (the outcome model, docs/rules.md §8).

For each scenario (2 and 4 arms, 10 targets) and noise level (none; 10 % failures with 10 %
duration noise; 30 % with 30 %), every method faces the *same* luck: instance i under outcome
seed r draws its outcomes from ``outcome_rng(r, i)`` (common random numbers). Methods:

* ``hindsight``: the exact solver given the realised outcomes (a failed grasp retried at once
  by its arm), the reference every ratio divides by;
* ``nominal_plan``: the proven-optimal nominal plan, executed open-loop (:class:`OpenLoop`:
  each arm its route in order, a failed grasp retried at once, the plan's order of conflicting
  actions kept);
* ``expected_plan``: the plan of least mean open-loop makespan over ``SAA_DRAWS`` sampled
  outcomes (seeds apart from the test's), among candidates: the optimal nominal plan, nearest
  neighbour's, and the policy's greedy and sampled plans (sample average approximation);
* ``replan``: at every event (a completion or a failure) the planner plans again from the
  state as it is known (:meth:`HarvestSim.nominal_view`) within ``REPLAN_BUDGET`` seconds (the
  policy's greedy rollout and as many sampled rollouts as fit), and its plan's decisions are
  followed until the next event;
* ``policy``, ``policy_robust``: the multi-agent policy (trained without noise, and under
  noise: ``--noise 0.3,0.3``), greedy, closed loop: each arm decides when idle from what it
  sees;
* ``nearest_neighbour``: the rule, closed loop.

``--policy P`` (once or twice): P serves as ``policy`` (and the second as ``policy_robust``) on
every scenario, instead of the shipped ones.

Every run's trace goes through the independent checker (:func:`validate_trace`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_harvest.errors import HarvestError
from marl_harvest.experiments.common import (
    Options,
    _show,
    progress_bar,
    repository_file,
    resolve_policies,
)
from marl_harvest.experiments.plotting import png_path, pyplot, save_figure
from marl_harvest.problem import (
    Instance,
    Outcomes,
    Plan,
    Uncertainty,
    draw_outcomes,
    outcome_rng,
)
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import HarvestSim, execute_open_loop
from marl_harvest.sim import rollout as rule_rollout
from marl_harvest.traces import validate_trace

#: (label, grasp failure, duration noise).
LEVELS = [("none", 0.0, 0.0), ("10/10", 0.1, 0.1), ("30/30", 0.3, 0.3)]
#: (scenario, nominal policy, robust policy).
SCENARIOS = [
    ("cube10_2arm", "cube10_2arm_multi", "cube10_2arm_robust"),
    ("cube10_4arm", "cube20_4arm_multi", "cube10_4arm_robust"),
]
METHODS = ["hindsight", "nominal_plan", "expected_plan", "replan", "policy", "policy_robust",
           "nearest_neighbour"]  # fmt: skip
OPEN_LOOP = ("nominal_plan", "expected_plan")
CLOSED_LOOP = ("policy", "policy_robust")
OUTCOME_SEEDS = 2
REPLAN_BUDGET = 0.1
HINDSIGHT_LIMIT = 10.0
SAA_DRAWS = 16
SAA_SAMPLES = 29  # sampled policy plans among the candidates (with 3 others: 32)
#: Outcome seeds of the expected-plan optimisation start here, far from the test seeds.
SAA_SEED_BASE = 1_000_000
FIGURES = ("",)
#: PyBullet part: the calibrated tree, grasp failures injected (no duration noise: physics
#: keeps its own durations), two closed-loop methods.
PHYSICS_SCENARIO = "tree_2arm_calibrated"
PHYSICS_FAILURE = 0.3
PHYSICS_METHODS = ("nearest_neighbour", "tree_2arm_multi")
PHYSICS_COUNT = 10


@dataclass
class Data:
    rows: list[dict[str, Any]] = field(default_factory=list)  # one per run
    decision_s: dict[str, dict[str, float]] = field(default_factory=dict)  # scenario -> method
    skipped: list[str] = field(default_factory=list)
    policies: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    physics: list[dict[str, Any]] = field(default_factory=list)
    ok: bool = True


def _policy(opts: Options, name: str, skipped: list[str]) -> str | None:
    path = opts.policies_dir / f"{name}.pt"
    if not path.is_file():
        skipped.append(f"{name}.pt is not in {_show(opts.policies_dir)}")
        return None
    return str(path)


# ----------------------------------------------------------------------------- the methods


def closed_loop_policy(path: str, insts: list[Instance], outcomes: list[Outcomes]) -> HarvestSim:
    """The policy, greedy, deciding when each arm is idle, on the realised episodes."""
    from marl_harvest.backends.control import _policy as cached_policy
    from marl_harvest.policies.decoding import rollout

    sim = HarvestSim.from_instances(insts, outcomes=outcomes)
    rollout(cached_policy(path), sim)
    return sim


def closed_loop_rule(
    method: str, insts: list[Instance], outcomes: list[Outcomes], seed: int = 0
) -> HarvestSim:
    """A batched decision rule (e.g. nearest neighbour), asked at every decision."""
    from marl_harvest.solvers import get_solver

    rule, gen = get_solver(method), torch.Generator().manual_seed(seed)
    sim = HarvestSim.from_instances(insts, outcomes=outcomes)
    rule_rollout(sim, lambda s: rule.decide(s, gen))  # type: ignore[attr-defined]
    return sim


def open_loop(insts: list[Instance], plans: list[Plan], outcomes: list[Outcomes]) -> HarvestSim:
    """Each plan executed open-loop under its outcomes (:class:`~marl_harvest.sim.OpenLoop`)."""
    sim = HarvestSim.from_instances(insts, backend="numpy", outcomes=outcomes, retry_at_once=True)
    execute_open_loop(sim, insts, plans)
    return sim


def _sampled_plans(path: str, inst: Instance, count: int, seed: int) -> list[Plan]:
    """The policy's greedy plan and ``count`` sampled ones on the nominal instance."""
    from marl_harvest.backends.control import _policy as cached_policy
    from marl_harvest.policies.decoding import rollout

    policy = cached_policy(path)
    sim = HarvestSim.from_instances([inst] * (count + 1))
    greedy = sim.take(torch.zeros(1, dtype=torch.long))
    rollout(policy, greedy)
    rest = sim.take(torch.zeros(count, dtype=torch.long))
    rollout(policy, rest, greedy=False, generator=torch.Generator().manual_seed(seed))
    return greedy.plans() + rest.plans()


def expected_plan(
    inst: Instance, index: int, candidates: list[Plan], level: Uncertainty, draws: int
) -> Plan:
    """The candidate of least mean open-loop makespan over ``draws`` sampled outcomes."""
    unique: dict[tuple, Plan] = {}
    for p in candidates:
        unique.setdefault(tuple(tuple(q.target for q in r) for r in p.routes), p)
    plans = list(unique.values())
    luck = [draw_outcomes(level, inst.n_targets, outcome_rng(SAA_SEED_BASE + d, index))
            for d in range(draws)]  # fmt: skip
    rows = [(p, o) for p in plans for o in luck]
    sim = open_loop([inst] * len(rows), [p for p, _ in rows], [o for _, o in rows])
    means = np.asarray(sim.makespan).reshape(len(plans), draws).mean(1)
    return plans[int(np.argmin(means))]


def replan_episode(
    path: str, inst: Instance, outcomes: Outcomes, budget: float, seed: int = 0
) -> tuple[HarvestSim, int, float]:
    """Replanning (module doc): (the finished episode, events planned at, seconds planning)."""
    from marl_harvest.backends.control import _policy as cached_policy
    from marl_harvest.policies.decoding import Trajectory, rollout

    policy = cached_policy(path)
    gen = torch.Generator().manual_seed(seed)
    sim = HarvestSim.from_instances([inst], outcomes=[outcomes])
    plan: list[int] = []
    planned_at, events, thinking = math.nan, 0, 0.0
    one = torch.zeros(1, dtype=torch.long)
    while not bool(sim.done[0]):
        now = float(sim.now[0])
        if now != planned_at:
            t0 = time.perf_counter()
            view = sim.nominal_view()
            plan = []
            if not bool(view.done[0]):
                best, batch = math.inf, 1
                while True:
                    rows = view.take(one.repeat(batch))
                    tr = rollout(policy, rows, greedy=batch == 1, generator=gen, record=True)
                    assert isinstance(tr, Trajectory)
                    b = int(torch.argmin(tr.makespan))
                    if float(tr.makespan[b]) < best:
                        best = float(tr.makespan[b])
                        plan = [int(a) for a, v in zip(tr.action[:, b], tr.valid[:, b],
                                                       strict=True) if v]  # fmt: skip
                    if time.perf_counter() - t0 > budget * 0.8:
                        break
                    batch = 32
            thinking += time.perf_counter() - t0
            planned_at, events = now, events + 1
        mask = sim.action_mask()[0]
        a = plan.pop(0) if plan else sim.n
        if not bool(mask[a]):  # the plan's next decision no longer fits: its first legal move
            a = int(torch.nonzero(mask)[0, 0]) if not bool(mask[sim.n]) else sim.n
            plan = []
        sim.step(torch.tensor([a]))
    return sim, events, thinking


def hindsight(
    inst: Instance, outcomes: Outcomes, limit: float, upper: float = math.inf
) -> tuple[float, bool, float]:
    """(makespan, proven optimal, proven lower bound) of the exact search given the outcomes;
    ``upper``: a makespan a plan of its class reached (open-loop runs retry at once)."""
    from marl_harvest.solvers.exact import ExactSolver

    solver = ExactSolver(time_limit=limit, anytime_share=0.0)
    res = solver.solve_one(inst, outcomes=outcomes, upper=upper)
    return float(res.makespan), bool(res.optimal), float(res.lower_bound)


def _per_decision_time(path: str, insts: list[Instance], outcomes: list[Outcomes]) -> float:
    """Seconds per decision of the greedy policy acting alone on one episode (batch of one)."""
    t, decisions = 0.0, 0
    for inst, o in zip(insts, outcomes, strict=True):
        t0 = time.perf_counter()
        sim = closed_loop_policy(path, [inst], [o])
        t += time.perf_counter() - t0
        decisions += sim.t
    return t / max(decisions, 1)


def realisation(
    nominal: str | None, inst: Instance, luck: Outcomes, upper: float, limit: float, seed: int
) -> dict[str, Any]:
    """One realisation's slow methods: replanning (its trace checked) and the hindsight search
    (``upper``: the open-loop runs' best makespan, plans of its class). JSON-able."""
    replan = None
    if nominal:
        sim, ev, th = replan_episode(nominal, inst, luck, REPLAN_BUDGET, seed)
        trace = sim.trace(0)
        replan = {"makespan": float(sim.makespan[0]), "events": ev, "thinking": th,
                  "violations": len(validate_trace(inst, trace)),
                  "failed_grasps": sum(not a.success for a in trace.attempts)}  # fmt: skip
    ms, proven, lower = hindsight(inst, luck, limit, upper)
    return {"replan": replan, "hindsight": {"makespan": ms, "proven": proven, "lower": lower}}


def realisation_task(shipped: Any, work: list[tuple]) -> list[dict[str, Any]]:
    """One ``--ray`` task (on a worker): :func:`realisation` for a chunk of realisations."""
    from marl_harvest.cluster import local_copy

    path = local_copy(shipped) if shipped is not None else None
    return [realisation(path, *args[1:]) for args in work]


#: Realisations per Ray task.
RAY_CHUNK = 4


def _realisations_on_ray(opts: Options, tag: str, work: list[tuple], bar: Any) -> list[dict]:
    from marl_harvest.cluster import JobFolder, Task, chunks, connect, run_tasks, ship_file

    ray = connect(opts.ray)  # left up for the next level (a local Ray ends with the process)
    nominal = work[0][0]
    shipped = ship_file(ray, nominal) if nominal else None
    tasks = []
    for part in chunks(len(work), RAY_CHUNK):
        key = f"{tag}__{part.start}".replace("|", "_").replace("/", "-")
        tasks.append(Task(key, f"{tag} realisations {part.start}..{part.stop - 1}", len(part),
                          (shipped, [work[b] for b in part])))  # fmt: skip
    import hashlib
    import json

    from marl_harvest.cluster import file_digest

    luck = hashlib.sha256()
    for args in work:  # the instances, their luck and the upper bounds: what the tasks compute
        luck.update(json.dumps(args[1].to_json()).encode())
        luck.update(args[2].failed.tobytes() + args[2].factor.tobytes())
        luck.update(repr(args[3]).encode())
    job = {"experiment": "uncertainty", "tag": tag, "count": len(work), "seed": opts.seed,
           "tasks": [t.key for t in tasks], "hindsight_limit": work[0][4],
           "replan_budget": REPLAN_BUDGET, "work": luck.hexdigest(),
           "policy": file_digest(nominal) if nominal else None}  # fmt: skip
    folder = None
    if opts.resume is not None:
        folder = JobFolder(Path(opts.resume) / tag.replace("|", "_").replace("/", "-"), job)
    out = run_tasks(ray, realisation_task, tasks, folder, bar, _check_realisations)
    return [r for chunk in out for r in chunk]


def _check_realisations(res: Any, task: Any) -> str | None:
    ok = isinstance(res, list) and len(res) == task.size and all(
        isinstance(r, dict) and isinstance(r.get("hindsight"), dict)
        and all(k in r["hindsight"] for k in ("makespan", "proven", "lower"))
        for r in res
    )  # fmt: skip
    return None if ok else f"expected {task.size} realisation results"


# ----------------------------------------------------------------------------- compute


def _record(data: Data, sims: dict[str, HarvestSim], insts: list, meta: list, name: str) -> None:
    """One row per (realisation, method); every trace checked."""
    for method, sim in sims.items():
        for b, (i, r) in enumerate(meta):
            bad = validate_trace(insts[i], sim.trace(b))
            data.ok = data.ok and not bad
            data.counts["traces"] = data.counts.get("traces", 0) + 1
            data.counts["trace_violations"] = data.counts.get("trace_violations", 0) + len(bad)
            data.rows.append(
                {
                    "scenario": name,
                    "method": method,
                    "instance": i,
                    "outcome_seed": r,
                    "makespan": float(sim.makespan[b]),
                    "failed_grasps": int(np.asarray(sim.log_missed).sum(1)[b]),
                }
            )


def compute(opts: Options) -> Data:
    from marl_harvest.solvers import get_solver

    if opts.resume is not None and opts.ray is None:
        raise HarvestError("--resume DIR: the finished tasks of a --ray run; add --ray")
    data = Data()
    count = opts.n(20, 2)
    seeds = 1 if opts.quick else OUTCOME_SEEDS
    limit = 1.0 if opts.quick else HINDSIGHT_LIMIT
    draws, samples = (4, 3) if opts.quick else (SAA_DRAWS, SAA_SAMPLES)
    scenarios = SCENARIOS[:1] if opts.quick else SCENARIOS
    bar = progress_bar(len(scenarios) * len(LEVELS) * count * seeds, "uncertainty")
    named = [r.path for r in resolve_policies(opts, [], data.skipped)] if opts.policies else []
    for name, nominal_name, robust_name in scenarios:
        scenario = load_scenario(repository_file(f"scenarios/{name}.toml") or name)
        if named:  # --policy: the nominal one, then the robust one, for every scenario
            nominal: str | None = named[0]
            robust = named[1] if len(named) > 1 else None
            nominal_name = Path(named[0]).stem
            robust_name = Path(robust).stem if robust else ""
        else:
            nominal = _policy(opts, nominal_name, data.skipped)
            robust = _policy(opts, robust_name, data.skipped)
        data.policies[name] = {"policy": nominal_name, "policy_robust": robust_name}
        insts = scenario.generate(count, opts.seed)
        exact = get_solver("exact", 30.0).solve(insts, seed=opts.seed)
        nn = get_solver("nearest_neighbour").solve(insts, seed=opts.seed)
        pool = [[exact[i], nn[i]] for i in range(count)]
        if nominal:
            for i, inst in enumerate(insts):
                pool[i] += _sampled_plans(nominal, inst, samples, opts.seed + i)
        for label, p, s in LEVELS:
            level = Uncertainty(p, s)
            tag = f"{name}|{label}"
            meta = [(i, r) for i in range(count) for r in range(seeds)]
            luck = [draw_outcomes(level, scenario.targets, outcome_rng(r, i)) for i, r in meta]
            reals = [insts[i] for i, _ in meta]
            saa = [expected_plan(insts[i], i, pool[i], level, draws) for i in range(count)]
            sims: dict[str, HarvestSim] = {
                "nominal_plan": open_loop(reals, [exact[i] for i, _ in meta], luck),
                "expected_plan": open_loop(reals, [saa[i] for i, _ in meta], luck),
                "nearest_neighbour": closed_loop_rule("nearest_neighbour", reals, luck),
            }
            for method, path in (("policy", nominal), ("policy_robust", robust)):
                if path:
                    sims[method] = closed_loop_policy(path, reals, luck)
            _record(data, sims, insts, meta, tag)
            uppers = [min(float(sims[m].makespan[b]) for m in OPEN_LOOP) for b in range(len(meta))]
            work = [
                (nominal, reals[b], luck[b], uppers[b], limit, i) for b, (i, _) in enumerate(meta)
            ]
            if opts.ray is None:
                done = []
                for args in work:
                    done.append(realisation(*args))
                    bar.update(1)
            else:
                done = _realisations_on_ray(opts, tag, work, bar)
            events = thinking = 0.0
            for (i, r), res in zip(meta, done, strict=True):
                if res["replan"] is not None:
                    rp = res["replan"]
                    events, thinking = events + rp["events"], thinking + rp["thinking"]
                    data.ok = data.ok and rp["violations"] == 0
                    data.counts["traces"] = data.counts.get("traces", 0) + 1
                    data.counts["trace_violations"] = (
                        data.counts.get("trace_violations", 0) + rp["violations"]
                    )
                    data.rows.append({"scenario": tag, "method": "replan", "instance": i,
                                      "outcome_seed": r, "makespan": rp["makespan"],
                                      "failed_grasps": rp["failed_grasps"]})  # fmt: skip
                h = res["hindsight"]
                data.rows.append({"scenario": tag, "method": "hindsight", "instance": i,
                                  "outcome_seed": r, "makespan": h["makespan"],
                                  "proven": h["proven"], "lower_bound": h["lower"]})  # fmt: skip
                data.counts["hindsight_unproven"] = data.counts.get("hindsight_unproven", 0) + (
                    not h["proven"]
                )
            if nominal and events:
                data.decision_s.setdefault(tag, {})["replan_per_event"] = thinking / events
            for method, path in (("policy", nominal), ("policy_robust", robust)):
                if path:
                    data.decision_s.setdefault(tag, {})[f"{method}_per_decision"] = (
                        _per_decision_time(path, reals[:5], luck[:5])
                    )
    bar.close()
    if opts.ray is not None:
        import ray

        from marl_harvest.cluster import disconnect

        disconnect(ray)
    physics_part(opts, data, 1 if opts.quick else PHYSICS_COUNT)
    return data


def physics_part(opts: Options, data: Data, count: int) -> None:
    """The calibrated tree in PyBullet with grasp failures injected, against the analytic
    episode on the same outcomes: makespan, failed grasps, collisions, per method."""
    import importlib.util

    from marl_harvest.backends.control import play_in_physics

    if importlib.util.find_spec("pybullet") is None:
        data.skipped.append("the PyBullet part: pybullet is not installed")
        return
    scenario = load_scenario(repository_file(f"scenarios/{PHYSICS_SCENARIO}.toml")
                             or PHYSICS_SCENARIO)  # fmt: skip
    model = Uncertainty(PHYSICS_FAILURE, 0.0)
    insts = scenario.generate(count, opts.seed)
    for label in PHYSICS_METHODS:
        method = label
        if label.endswith("_multi"):
            path = _policy(opts, label, data.skipped)
            if path is None:
                continue
            method = f"policy:{path}"
        for i, inst in enumerate(insts):
            luck = draw_outcomes(model, inst.n_targets, outcome_rng(0, i))
            ep = play_in_physics(scenario, inst, method, opts.seed, outcomes=luck)
            try:
                trace = ep.sim.trace(0)
                bad = validate_trace(inst, trace)
                data.counts["physics_trace_violations"] = data.counts.get(
                    "physics_trace_violations", 0
                ) + len(bad)
                analytic = (closed_loop_policy(method.removeprefix("policy:"), [inst], [luck])
                            if method.startswith("policy:") else
                            closed_loop_rule(method, [inst], [luck], opts.seed))  # fmt: skip
                data.physics.append({
                    "method": label, "instance": i, "makespan": float(ep.sim.makespan[0]),
                    "analytic_makespan": float(analytic.makespan[0]),
                    "failed_grasps": sum(not a.success for a in trace.attempts),
                    "picked": sum(a.success for a in trace.attempts),
                    "collisions": int(ep.record.collisions), "truncated": bool(ep.truncated),
                    "rejected_moves": int(ep.record.failed), "trace_violations": len(bad),
                })  # fmt: skip
            finally:
                ep.close()


# ----------------------------------------------------------------------------- report


def summary(data: Data) -> dict[str, dict[str, dict[str, float]]]:
    """tag -> method -> {mean, p90, ratio (mean over hindsight's mean), runs}."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    tags = list(dict.fromkeys(r["scenario"] for r in data.rows))
    for tag in tags:
        rows = [r for r in data.rows if r["scenario"] == tag]
        ref = np.mean([r["makespan"] for r in rows if r["method"] == "hindsight"])
        best = {(r["instance"], r["outcome_seed"]): r["makespan"] for r in rows
                if r["method"] == "hindsight"}  # fmt: skip
        out[tag] = {}
        for method in METHODS:
            ms = [r["makespan"] for r in rows if r["method"] == method]
            # Runs that beat the hindsight optimum's class (closed loop may defer a retry).
            below = sum(r["makespan"] < best[(r["instance"], r["outcome_seed"])] - 1e-9
                        for r in rows if r["method"] == method)  # fmt: skip
            if ms:
                out[tag][method] = {"mean": float(np.mean(ms)),
                                    "p90": float(np.percentile(ms, 90)),
                                    "ratio": float(np.mean(ms) / ref), "runs": len(ms),
                                    "below_hindsight": int(below)}  # fmt: skip
    return out


def _goals(table: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    lines = []
    for tag, row in table.items():
        if not tag.endswith("|30/30"):
            continue
        best = "policy_robust" if "policy_robust" in row else "policy"
        if best not in row:
            continue
        if "policy" in row and row["policy"]["mean"] < row[best]["mean"]:
            best = "policy"
        pol = row[best]
        plan = min((row[m]["mean"] for m in OPEN_LOOP if m in row), default=math.nan)
        within = pol["ratio"] - 1
        better = 1 - pol["mean"] / plan
        lines.append(
            f"- {tag.split('|')[0]}, 30 %/30 %: {best} at {100 * within:+.2f} % from the "
            f"hindsight optimum (goal: within 5 %, {'met' if within <= 0.05 else 'missed'}); "
            f"{100 * better:+.2f} % better than the best open-loop plan (goal: 3 %, "
            f"{'met' if better >= 0.03 else 'missed'})."
        )
    return lines


def _cell(r: dict[str, float]) -> str:
    return f"{r['mean']:.3f} / {r['p90']:.3f} ({100 * (r['ratio'] - 1):+.1f} %)"


def report(data: Data, opts: Options) -> tuple[str, dict[str, Any]]:
    table = summary(data)
    cols = [m for m in METHODS if any(m in row for row in table.values())]
    head = "| scenario | noise | " + " | ".join(cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]
    for tag, row in table.items():
        name, label = tag.split("|")
        cells = [_cell(row[m]) if m in row else "" for m in cols]
        lines.append(f"| {name} | {label} | " + " | ".join(cells) + " |")
    times = ["| scenario | noise | replanning, s per event | policy, s per decision |",
             "|---|---|---|---|"]  # fmt: skip
    for tag, d in data.decision_s.items():
        name, label = tag.split("|")
        pol = d.get("policy_robust_per_decision", d.get("policy_per_decision", math.nan))
        times.append(f"| {name} | {label} | {d.get('replan_per_event', math.nan):.4f} | "
                     f"{pol:.5f} |")  # fmt: skip
    c = data.counts
    below = sum(r.get("below_hindsight", 0) for t in table.values() for r in t.values())
    body = (
        "Mean / 90th percentile makespan (s), and the mean's distance from the hindsight "
        "optimum's. Noise: grasp failure / duration noise, in %.\n\n"
        + "\n".join(lines)
        + "\n\n"
        + "\n".join(times)
        + "\n\n"
        + "\n".join(_goals(table))
        + f"\n\nTraces checked: {c.get('traces', 0)}, violations: {c.get('trace_violations', 0)}."
        f" Hindsight searches stopped unproven at their limit: {c.get('hindsight_unproven', 0)}"
        " (their best plan is used: an upper bound on the optimum). Runs below the hindsight "
        f"optimum (a closed-loop arm may leave a failed apple for later, which the hindsight "
        f"class does not): {below}.\n" + "".join(f"\nSkipped: {s}." for s in data.skipped)
    )
    if data.physics:
        body += (
            f"\n\nPyBullet, {PHYSICS_SCENARIO}, {100 * PHYSICS_FAILURE:.0f} % of grasps failing "
            "(injected; physical durations), the same outcomes in the analytic simulation:\n\n"
            "| method | episodes | makespan, PyBullet | analytic | failed grasps | "
            "collisions | rejected moves | truncated |\n|---|---|---|---|---|---|---|---|\n"
        )
        for label in PHYSICS_METHODS:
            rs = [r for r in data.physics if r["method"] == label]
            if rs:
                body += (f"| {label} | {len(rs)} | {np.mean([r['makespan'] for r in rs]):.3f} | "
                         f"{np.mean([r['analytic_makespan'] for r in rs]):.3f} | "
                         f"{sum(r['failed_grasps'] for r in rs)} | "
                         f"{sum(r['collisions'] for r in rs)} | "
                         f"{sum(r['rejected_moves'] for r in rs)} | "
                         f"{sum(r['truncated'] for r in rs)} |\n")  # fmt: skip
    obj = {"summary": table, "physics": data.physics, "decision_s": data.decision_s,
           "counts": data.counts, "levels": LEVELS, "policies": data.policies,
           "skipped": data.skipped, "runs": data.rows}  # fmt: skip
    return body, obj


def figures(data: Data, path_prefix: Any) -> list:
    plt = pyplot()
    table = summary(data)
    names = list(dict.fromkeys(t.split("|")[0] for t in table))
    fig, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        tags = [t for t in table if t.startswith(name + "|")]
        x = np.arange(len(tags))
        for method in METHODS[1:]:
            ys = [table[t][method]["ratio"] if method in table[t] else np.nan for t in tags]
            if not np.all(np.isnan(ys)):
                ax.plot(x, ys, marker="o", label=method)
        ax.set_xticks(x, [t.split("|")[1] for t in tags])
        ax.set_xlabel("grasp failure / duration noise (%)")
        ax.set_ylabel("mean makespan / hindsight optimum")
        ax.set_title(name)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    path = png_path(path_prefix)
    save_figure(fig, path)
    return [path]
