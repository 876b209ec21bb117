"""Local search over routes; each candidate runs in the simulator, so collisions and waits count.

Neighbourhood of a route set: relocate (move one target to another position, on its own
arm or another), swap (exchange two targets, within or across arms) and 2-opt (reverse a
stretch of one route). The best improving neighbour is taken, until none improves or the time
limit is spent. With more neighbours than ``max_neighbours``, a seeded random sample is
evaluated, so results are reproducible under a seed (up to the time limit).

Budget (``time_limit`` seconds per instance, or a :class:`~marl_harvest.solvers.base.Deadline`).
The neighbours of a descent step run through :func:`execute_routes` in batches: the first of
:data:`FIRST_CHUNK` rows, each later one sized from the measured cost of the last (a fixed
cost per batch plus one per row) to take at most half of the time left, at most
:data:`MAX_CHUNK` rows; the step takes the best improving neighbour of the batches it had
time for. The deadline is also looked at every :data:`CHECK_EVERY` neighbours generated
(a neighbourhood of 50 targets has about 4,000) and between the kicks of the iterated search.
With no time left at the start a valid plan is returned as it is; an invalid one (e.g.
``ortools_relaxed``'s) is still executed once, so the plan returned is always valid.
:class:`ImprovedSolver` (``<method>+ls``) counts the method's own plan inside the budget.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Plan, validate
from marl_harvest.solvers.base import (
    Clock,
    Deadline,
    Solver,
    Timer,
    check_time_limit,
    settle,
    tiny_instance,
)
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver
from marl_harvest.solvers.routes import Routes, execute_routes

#: Rows of a descent step's first batch of neighbours.
FIRST_CHUNK = 16
#: Most rows of one batch (later batches double up to it, within half of the time left).
MAX_CHUNK = 128
#: Neighbours generated between two looks at the deadline.
CHECK_EVERY = 256


class OutOfTime(Exception):
    """The deadline passed inside a loop; the search that owns the deadline catches it."""


def neighbours(routes: Routes, stop: Callable[[], bool] | None = None) -> list[Routes]:
    """Every relocate, swap and 2-opt neighbour of a route set (duplicates removed).

    ``stop`` (e.g. :meth:`Deadline.expired`) is asked every :data:`CHECK_EVERY` candidates;
    :class:`OutOfTime` is raised once it says so."""
    out: dict[tuple, Routes] = {}
    m = len(routes)
    own = tuple(tuple(r) for r in routes)
    count = 0

    def add(rs: Routes) -> None:
        nonlocal count
        count += 1
        if stop is not None and count % CHECK_EVERY == 0 and stop():
            raise OutOfTime
        key = tuple(tuple(r) for r in rs)
        if key != own:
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


class Batches:
    """Route sets of one instance executed in batches that fit a deadline (module doc).

    The cost of a batch of k rows is modelled as ``fixed + per_row * k``: ``fixed`` from the
    first batch of one row (the start plan), ``per_row`` from the last larger batch."""

    def __init__(self, inst: Instance, deadline: Timer) -> None:
        self.inst = inst
        self.deadline = deadline
        self.fixed: float | None = None
        self.per_row = 0.0
        self.size = FIRST_CHUNK

    def fit(self, want: int, cap: int | None = None) -> int:
        """How many of ``want`` rows the next batch may hold: at most ``cap`` (default: the
        current batch size), predicted to take at most half of the time left (0: none)."""
        left = self.deadline.left()
        if left <= 0:
            return 0
        k = min(want, self.size if cap is None else cap)
        if self.fixed is not None:  # until a larger batch is measured, a row at fixed / 4
            per = self.per_row if self.per_row > 0 else self.fixed / 4
            k = min(k, int((0.5 * left - self.fixed) / max(per, 1e-9)))
        return max(k, 0)

    def run(self, routes: Sequence[Routes]) -> tuple[list[Plan], np.ndarray]:
        """Execute ``routes`` as one batch (timed): the plans and whether each is complete."""
        clock = self.deadline.clock
        t = clock()
        plans, _, complete = execute_routes([self.inst] * len(routes), list(routes))
        dt = clock() - t
        k = len(routes)
        if self.fixed is None or k == 1:
            self.fixed = dt if self.fixed is None else min(self.fixed, dt)
        else:
            self.per_row = max((dt - self.fixed) / k, 0.0)
            self.size = min(2 * self.size, MAX_CHUNK)
        return plans, complete

    def best(self, cands: Sequence[Routes]) -> tuple[Plan | None, bool]:
        """The best complete plan of ``cands`` (None if none completes) and whether every
        candidate was evaluated (False: the deadline came first)."""
        best: Plan | None = None
        done = 0
        while done < len(cands):
            k = self.fit(len(cands) - done)
            if k < 1:
                return best, False
            plans, complete = self.run(cands[done : done + k])
            for p, ok in zip(plans, complete, strict=True):
                if ok and (best is None or p.makespan < best.makespan):
                    best = p
            done += k
        return best, True


def plan_routes(plan: Plan) -> Routes:
    return [[p.target for p in r] for r in plan.routes]


def _descend(plan: Plan, batches: Batches, max_neighbours: int, rng) -> Plan:
    """Best-improvement descent to a local optimum (or the deadline)."""
    best = plan
    deadline = batches.deadline
    while not deadline.expired():
        try:
            cands = neighbours(plan_routes(best), deadline.expired)
        except OutOfTime:
            break
        if not cands:
            break
        if len(cands) > max_neighbours:
            cands = [cands[i] for i in rng.choice(len(cands), max_neighbours, replace=False)]
        # An incomplete plan (fixed routes that strand a target) is no candidate, however short.
        found, whole = batches.best(cands)
        if found is None or found.makespan >= best.makespan - 1e-12:
            break
        best = found
        if not whole:  # out of time within the step: the best of the batches it had time for
            break
    return best


def improve(
    inst: Instance,
    plan: Plan,
    time_limit: float = 1.0,
    max_neighbours: int = 512,
    rng: np.random.Generator | None = None,
    kicks: int = 2,
    deadline: Deadline | None = None,
) -> Plan:
    """Iterated local search from ``plan``: descend, then kick the best plan with ``kicks``
    random neighbour moves and descend again, while time remains. Never worse than ``plan``
    (an invalid input plan, e.g. one that ignores collisions, is first executed properly).
    A valid input plan that beats everything found (e.g. one that waits on purpose, which
    executing its routes as soon as possible would not) is returned as it is.

    ``deadline`` (default: ``time_limit`` seconds from now) bounds everything, the first
    execution of ``plan`` included (module doc). ``solve_time_s`` of the result is the
    plan's own plus the time spent here."""
    rng = rng or np.random.default_rng(0)
    deadline = deadline or Deadline(time_limit)
    valid = validate(inst, plan) == []
    if valid and deadline.expired():  # no time: the plan as it is
        return _kept(plan, deadline)
    batches = Batches(inst, deadline)
    plans, complete = batches.run([plan_routes(plan)])
    start = plans[0]
    best = _descend(start, batches, max_neighbours, rng) if complete[0] else start
    while not deadline.expired():
        routes = plan_routes(best)
        try:
            for _ in range(kicks):
                cands = neighbours(routes, deadline.expired)
                routes = cands[int(rng.integers(len(cands)))] if cands else routes
        except OutOfTime:
            break
        if batches.fit(1) < 1:
            break
        kicked, ok = batches.run([routes])
        if not ok[0]:
            continue
        local = _descend(kicked[0], batches, max_neighbours, rng)
        if local.makespan < best.makespan - 1e-12 or not complete[0]:
            best, complete[0] = local, True
    if valid and (plan.makespan <= best.makespan or not complete[0]):
        return _kept(plan, deadline)
    best.solve_time_s = plan.solve_time_s + deadline.elapsed()
    return best


def _kept(plan: Plan, deadline: Deadline) -> Plan:
    """A copy of ``plan``, with the time spent here added to its own."""
    kept = Plan(routes=plan.routes, makespan=plan.makespan, yields=plan.yields)
    kept.solve_time_s = plan.solve_time_s + deadline.elapsed()
    return kept


_WARM = False


def warm_up() -> None:
    """Run the local search once on a tiny instance (first calls, garbage collection), so that
    no instance's budget pays for it."""
    global _WARM
    if not _WARM:
        inst = tiny_instance(2)
        plan = NearestNeighbourSolver().solve([inst])[0]
        improve(inst, plan, time_limit=0.01)
        _WARM = True
    settle()


def _arms(solver: Solver) -> int:
    """An arm count the solver can plan for (a policy's own; otherwise two)."""
    cfg = getattr(getattr(solver, "policy", None), "cfg", None)
    return int(getattr(cfg, "n_arms", 2))


class ImprovedSolver:
    """Any method's plans passed through :func:`improve` (``<method>+ls``).

    ``time_limit`` (seconds per instance) covers the method's plan too: its ``solve_time_s``
    (a batched method's batch time over its size) is taken off before the local search
    starts, which gets the rest. A method with its own time limit (ortools, exact) is given a
    share of it by :func:`~marl_harvest.solvers.get_solver`; one whose plan alone takes longer
    than the limit (e.g. ``policy:PATH+s1000``, a fixed amount of sampling) leaves the local
    search no time, and its plan comes back as it is. The constructor warms up the local
    search and an untimed method on a tiny instance, so the first instance pays no
    first-call costs. ``clock``: for tests (:class:`~marl_harvest.solvers.base.Deadline`)."""

    valid_plans = True

    def __init__(self, base: Solver, time_limit: float = 1.0, clock: Clock | None = None) -> None:
        check_time_limit(f"{base.name}+ls", time_limit, allow_zero=True)
        self.base = base
        self.time_limit = time_limit
        self.clock = clock
        self.name = f"{base.name}+ls"
        if not hasattr(base, "time_limit"):  # a timed method warms itself up
            try:
                base.solve([tiny_instance(_arms(base))])
            except HarvestError:  # it cannot plan the tiny instance: no warm-up
                pass
        warm_up()

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        plans = self.base.solve(instances, seed=seed)
        rng = np.random.default_rng(seed)
        out = []
        for inst, plan in zip(instances, plans, strict=True):
            deadline = Deadline(self.time_limit - plan.solve_time_s, self.clock)
            out.append(improve(inst, plan, rng=rng, deadline=deadline))
        return out
