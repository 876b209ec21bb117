"""Local search over routes; each candidate runs in the simulator, so collisions and waits count.

Neighbourhood of a route set: relocate (move one target to another position, on its own
arm or another), swap (exchange two targets, within or across arms) and 2-opt (reverse a
stretch of one route). All neighbours of the current routes run as one batch through
:func:`execute_routes`; the best improving one is taken, until none improves or the time
limit is spent. With more neighbours than ``max_neighbours``, a seeded random sample is
evaluated, so results are reproducible under a seed (up to the time limit).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from marl_harvest.problem import Instance, Plan, validate
from marl_harvest.solvers.base import Solver
from marl_harvest.solvers.routes import Routes, execute_routes


def neighbours(routes: Routes) -> list[Routes]:
    """Every relocate, swap and 2-opt neighbour of a route set (duplicates removed)."""
    out: dict[tuple, Routes] = {}
    m = len(routes)

    def add(rs: Routes) -> None:
        key = tuple(tuple(r) for r in rs)
        if key != tuple(tuple(r) for r in routes):
            out.setdefault(key, rs)

    for a in range(m):
        for i in range(len(routes[a])):
            t = routes[a][i]
            rest = routes[a][:i] + routes[a][i + 1 :]
            for b in range(m):
                base = rest if b == a else routes[b]
                for j in range(len(base) + 1):  # relocate t to position j of arm b
                    rs = [list(r) for r in routes]
                    rs[a] = list(rest)
                    rs[b] = base[:j] + [t] + base[j:]
                    add(rs)
                for j in range(len(routes[b])):  # swap t with routes[b][j]
                    if (b, j) <= (a, i):
                        continue
                    rs = [list(r) for r in routes]
                    rs[a][i], rs[b][j] = routes[b][j], t
                    add(rs)
        r = routes[a]
        for i in range(len(r)):
            for j in range(i + 2, len(r) + 1):  # 2-opt: reverse r[i:j]
                rs = [list(x) for x in routes]
                rs[a] = r[:i] + r[i:j][::-1] + r[j:]
                add(rs)
    return list(out.values())


def plan_routes(plan: Plan) -> Routes:
    return [[p.target for p in r] for r in plan.routes]


def _descend(inst: Instance, plan: Plan, deadline: float, max_neighbours: int, rng) -> Plan:
    """Best-improvement descent to a local optimum (or the deadline)."""
    best = plan
    while time.perf_counter() < deadline:
        cands = neighbours(plan_routes(best))
        if not cands:
            break
        if len(cands) > max_neighbours:
            cands = [cands[i] for i in rng.choice(len(cands), max_neighbours, replace=False)]
        plans, _, complete = execute_routes([inst] * len(cands), cands)
        # An incomplete plan (a deadlock, margin > 0 only) is no candidate, however short.
        i = int(
            np.argmin([p.makespan if ok else np.inf for p, ok in zip(plans, complete, strict=True)])
        )
        if not complete[i]:
            break
        if plans[i].makespan >= best.makespan - 1e-12:
            break
        best = plans[i]
    return best


def improve(
    inst: Instance,
    plan: Plan,
    time_limit: float = 1.0,
    max_neighbours: int = 512,
    rng: np.random.Generator | None = None,
    kicks: int = 2,
) -> Plan:
    """Iterated local search from ``plan``: descend, then kick the best plan with ``kicks``
    random neighbour moves and descend again, while time remains. Never worse than ``plan``
    (an invalid input plan, e.g. one that ignores collisions, is first executed properly).
    A valid input plan that beats everything found (e.g. one that waits on purpose, which
    executing its routes as soon as possible would not) is returned as it is."""
    rng = rng or np.random.default_rng(0)
    t0 = time.perf_counter()
    deadline = t0 + time_limit
    plans, _, complete = execute_routes([inst], [plan_routes(plan)])
    start = plans[0]
    best = _descend(inst, start, deadline, max_neighbours, rng) if complete[0] else start
    while time.perf_counter() < deadline:
        routes = plan_routes(best)
        for _ in range(kicks):
            cands = neighbours(routes)
            routes = cands[int(rng.integers(len(cands)))] if cands else routes
        kicked, _, ok = execute_routes([inst], [routes])
        if not ok[0]:
            continue
        local = _descend(inst, kicked[0], deadline, max_neighbours, rng)
        if local.makespan < best.makespan - 1e-12 or not complete[0]:
            best, complete[0] = local, True
    if validate(inst, plan) == [] and (plan.makespan <= best.makespan or not complete[0]):
        best = Plan(routes=plan.routes, makespan=plan.makespan)
    best.solve_time_s = plan.solve_time_s + (time.perf_counter() - t0)
    return best


class ImprovedSolver:
    """Any method's plans passed through :func:`improve` (``<method>+ls``)."""

    valid_plans = True

    def __init__(self, base: Solver, time_limit: float = 1.0) -> None:
        self.base = base
        self.time_limit = time_limit
        self.name = f"{base.name}+ls"

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        plans = self.base.solve(instances, seed=seed)
        rng = np.random.default_rng(seed)
        return [
            improve(i, p, self.time_limit, rng=rng) for i, p in zip(instances, plans, strict=True)
        ]
