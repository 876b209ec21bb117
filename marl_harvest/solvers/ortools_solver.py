"""OR-Tools baselines: the min-max multi-TSP routes of the thesis, relaxed and executed.

OR-Tools' routing library (``pywrapcp``) knows nothing of the collision rule, so it solves
the relaxation: one vehicle per arm starting at its home, open routes (every vehicle ends
at one dummy node reached at zero cost), arc cost = transit = the action's time (travel
plus grasp) in integer ticks of :data:`SCALE` per second, and a time dimension whose global
span cost (coefficient :data:`SPAN_COEFFICIENT`) makes the longest route dominate the
objective. First solution PATH_CHEAPEST_ARC, then guided local search under a limit.

Two methods share those routes:

- ``ortools_relaxed`` plans them back to back from time 0, ignoring the collision rule.
  Its plans are generally *not* valid; the makespan is the thesis's reference figure.
- ``ortools`` executes them through :func:`execute_routes`, so arms wait where the rule
  demands and stuck routes are repaired: always valid.

Budget: ``time_limit`` (seconds per instance, at least :data:`MIN_TIME_LIMIT`) covers
building the model, the search and executing the routes: OR-Tools is given what is left of it
once the model is built. Where GLS has no routing when that runs out (a first routing takes
about 7 ms at n = 20 and 15 ms at n = 50, more on a loaded machine), the first routing is
made without a limit instead (PATH_CHEAPEST_ARC only), so a plan always comes back, within
the slack of a budget (10 % + 50 ms) at those sizes. The constructor solves a tiny routing
once per process, so the first instance pays none of OR-Tools' first-call costs.

Determinism: GLS never stops by itself, so it runs until the limit. With a wall-clock
``time_limit`` the number of iterations, hence the routes, depend on machine load and are
not reproducible run to run, even with the same seed. ``solution_limit`` (with
``time_limit=None``) stops after a fixed number of solutions and is deterministic. The
seed goes to the CP solver's random generator (``Solver.ReSeed``), the only seed the
routing library exposes; its default operators are otherwise seedless.

The routing of an instance is cached in-process (keyed by its bytes and the search
settings), so asking for both methods solves it once; a cached plan reports the time the
routing originally took.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
from ortools.constraint_solver import pywrapcp, routing_enums_pb2

from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_SEED
from marl_harvest.problem import Instance, Plan, back_to_back
from marl_harvest.solvers.base import check_time_limit, settle, solve_by_shape, tiny_instance
from marl_harvest.solvers.routes import Routes, execute_routes

#: Integer ticks per second of the routing costs (OR-Tools needs integer arc costs).
SCALE = 10_000
#: Weight of the longest route (global span) against the sum of route times.
SPAN_COEFFICIENT = 100
_CACHE_SIZE = 4096
#: The shortest time limit OR-Tools accepts (seconds): below it even the first routing of a
#: small instance takes longer than the limit.
MIN_TIME_LIMIT = 0.01
#: The most targets OR-Tools is given: its travel-time matrix has (m + n + 1)^2 entries and
#: takes about 63 bytes each here (numpy, the Python lists OR-Tools reads, its own copy), about
#: 1 GB at 4,000 targets (20,000 targets would take 25 GB). Larger instances are refused
#: before anything is built.
MAX_TARGETS = 4_000


def check_size(inst: Instance, where: str = "instance") -> None:
    """HarvestError when ``inst`` has more targets than OR-Tools is given (:data:`MAX_TARGETS`)."""
    if inst.n_targets > MAX_TARGETS:
        raise HarvestError(
            f"{where}: {inst.n_targets} targets, more than the {MAX_TARGETS} that ortools and "
            f"ortools_relaxed accept (their travel-time matrix takes about 63 bytes per entry, "
            f"(m + n + 1)^2 entries)"
        )


_Key = tuple[bytes, bytes, float, float, float | None, int | None, int]
_CACHE: OrderedDict[_Key, tuple[Routes, float]] = OrderedDict()


def clear_route_cache() -> None:
    """Forget cached routings (for timing a fresh solve)."""
    _CACHE.clear()


def _transit_matrix(inst: Instance) -> list[list[int]]:
    """Node-indexed ticks: nodes 0..m-1 homes, m..m+n-1 targets, m+n the dummy end."""
    m, n = inst.n_arms, inst.n_targets
    seconds = inst.travel_times()
    if float(seconds.max()) * SCALE * (m + n + 1) >= 2**62:  # the horizon must fit an int64
        raise HarvestError(
            f"instance of {n} targets: its action times (up to {float(seconds.max()):.3g} s) are "
            f"too long for OR-Tools' integer ticks of 1/{SCALE} s"
        )
    ticks = np.rint(SCALE * seconds).astype(np.int64)
    mat = np.zeros((m + n + 1, m + n + 1), dtype=np.int64)
    mat[: m + n, m : m + n] = ticks  # into a target: travel + grasp; to the end: 0
    np.fill_diagonal(mat, 0)
    return mat.tolist()


def _solve_routing(
    inst: Instance, time_limit: float | None, solution_limit: int | None, seed: int
) -> Routes:
    t0 = time.perf_counter()
    m, n = inst.n_arms, inst.n_targets
    end = m + n
    manager = pywrapcp.RoutingIndexManager(m + n + 1, m, list(range(m)), [end] * m)
    routing = pywrapcp.RoutingModel(manager)
    routing.solver().ReSeed(seed % (MAX_SEED + 1))  # a 32-bit seed (derived ones grow past it)
    mat = _transit_matrix(inst)
    transit = routing.RegisterTransitMatrix(mat)
    routing.SetArcCostEvaluatorOfAllVehicles(transit)
    horizon = int(sum(max(row) for row in mat)) + 1
    routing.AddDimension(transit, 0, horizon, True, "time")
    routing.GetDimensionOrDie("time").SetGlobalSpanCostCoefficient(SPAN_COEFFICIENT)

    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = (
        routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    )
    if time_limit is not None:  # what is left of it once the model is built
        left = max(time_limit - (time.perf_counter() - t0), 1e-6)
        seconds = int(left)
        params.time_limit.seconds = seconds
        params.time_limit.nanos = min(int((left - seconds) * 1e9), 999_999_999)
    if solution_limit is not None:
        params.solution_limit = solution_limit
    solution = routing.SolveWithParameters(params)
    if solution is None and time_limit is not None and solution_limit is None:
        # out of time before a first routing: make that one alone (module doc, "Budget")
        return _solve_routing(inst, None, 1, seed)
    if solution is None:
        raise HarvestError(
            f"OR-Tools found no routing within the time limit of {time_limit} s ({n} targets, "
            f"{m} arms); give a larger --time-limit"
        )
    routes: Routes = []
    for k in range(m):
        route, idx = [], solution.Value(routing.NextVar(routing.Start(k)))
        while not routing.IsEnd(idx):
            route.append(manager.IndexToNode(idx) - m)
            idx = solution.Value(routing.NextVar(idx))
        routes.append(route)
    return routes


def ortools_routes(
    inst: Instance, time_limit: float | None = 1.0, solution_limit: int | None = None, seed: int = 0
) -> tuple[Routes, float]:
    """Per-arm target orders from OR-Tools and the seconds the routing took (cached)."""
    check_size(inst)
    if time_limit is None and solution_limit is None:
        raise ValueError("guided local search needs a time_limit or a solution_limit")
    key: _Key = (
        inst.homes.tobytes(),
        inst.targets.tobytes(),
        inst.velocity,
        inst.grasp_time,
        time_limit,
        solution_limit,
        seed,
    )
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    t0 = time.perf_counter()
    routes = _solve_routing(inst, time_limit, solution_limit, seed)
    out = (routes, time.perf_counter() - t0)
    _CACHE[key] = out
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return out


_WARM = False


def _warm_up() -> None:
    """Solve a tiny routing once per process (OR-Tools' first call is the slowest), then
    :func:`~marl_harvest.solvers.base.settle`: no instance's time limit pays for either."""
    global _WARM
    if not _WARM:
        _solve_routing(tiny_instance(2), None, 1, 0)
        _WARM = True
    settle()


def relaxed_plan(inst: Instance, routes: Routes) -> Plan:
    """Each arm's route back to back from time 0, ignoring the collision rule."""
    return back_to_back(inst, routes)


class _OrtoolsBase:
    name: str  # each solver's own

    def __init__(self, time_limit: float | None = 1.0, solution_limit: int | None = None) -> None:
        if time_limit is None and solution_limit is None:
            raise ValueError("guided local search needs a time_limit or a solution_limit")
        check_time_limit(self.name, time_limit)
        if time_limit is not None and time_limit < MIN_TIME_LIMIT:
            raise HarvestError(
                f"--time-limit: {self.name} needs at least {MIN_TIME_LIMIT:g} s, got "
                f"{time_limit:g} (below that OR-Tools finds no routing within the time limit)"
            )
        if solution_limit is not None and solution_limit < 1:
            raise HarvestError(f"solution_limit: must be >= 1, got {solution_limit}")
        self.time_limit = time_limit
        self.solution_limit = solution_limit
        _warm_up()

    def _check(self, instances: Sequence[Instance]) -> None:
        for i, inst in enumerate(instances):  # every instance, before any is solved
            check_size(inst, f"{self.name}: instance {i}")

    def _routes(self, instances: Sequence[Instance], seed: int) -> list[tuple[Routes, float]]:
        return [ortools_routes(i, self.time_limit, self.solution_limit, seed) for i in instances]


class OrtoolsRelaxedSolver(_OrtoolsBase):
    """OR-Tools routes back to back, collisions ignored: the relaxation's reference makespan."""

    name = "ortools_relaxed"
    valid_plans = False

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        self._check(instances)
        plans = []
        for inst, (routes, dt) in zip(instances, self._routes(instances, seed), strict=True):
            t0 = time.perf_counter()
            plan = relaxed_plan(inst, routes)
            plan.solve_time_s = dt + time.perf_counter() - t0
            plans.append(plan)
        return plans


class OrtoolsSolver(_OrtoolsBase):
    """OR-Tools routes executed under the collision rule (waits, repairs): always valid.

    ``stats`` after a solve: instances that needed a repair, total repairs, instance count.
    """

    name = "ortools"
    valid_plans = True

    def __init__(self, time_limit: float | None = 1.0, solution_limit: int | None = None) -> None:
        super().__init__(time_limit, solution_limit)
        self.stats = {"repaired": 0, "repairs": 0, "instances": 0}

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        self._check(instances)
        stats = {"repaired": 0, "repairs": 0, "instances": len(instances)}

        def batch(group: Sequence[Instance]) -> list[Plan]:
            found = self._routes(group, seed)
            plans, repairs, _ = execute_routes(group, [r for r, _ in found])
            stats["repaired"] += int(np.count_nonzero(repairs))
            stats["repairs"] += int(repairs.sum())
            for plan, (_, dt) in zip(plans, found, strict=True):
                plan.solve_time_s += dt
            return plans

        plans = solve_by_shape(instances, batch)
        self.stats = stats
        return plans
