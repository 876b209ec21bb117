"""``exact``: the optimum under the collision rule, by branch and bound.

The search runs over the decision process (docs/rules.md §5) itself, through
:class:`~marl_harvest.sim.HarvestSim` (numpy backend): at each decision the arm to act
starts one of its legal targets, or WAITs where WAIT is legal. No rule is re-implemented
here; the simulator's ``action_mask`` and ``step`` define the tree, so the optimum found is
the optimum over every plan the decision process can produce (what the reference vectors
call ``optimum``). Expansion is batched: a node's children are one ``take`` of its row, one
``step`` and one ``action_mask``, and are bounded all at once.

Order of search: depth-first passes under a rising threshold (iterative deepening on the
bound, :meth:`ExactSolver._search`). A pass prunes nodes whose bound reaches the threshold or
the incumbent; one that ends with the incumbent at or below its threshold proves it optimal,
otherwise the threshold is a proven lower bound and the next one lies further up. The
optimum is usually close to the root bound while the incumbent is not, and the proof itself
is cheap once the optimum is known: plain depth first spent most of its nodes under a poor
incumbent before finding the optimum. Children go in order of their bound, then makespan.
Incumbent: the better of the nearest-neighbour plan and an optional plan passed in (e.g. a
learned planner's), optionally improved by local search (``ls_time``).

Lower bound (:class:`StateBound`): the larger of the makespan so far and the optimum of a
relaxed remaining problem. Arm k's next action starts at ``avail_k = max(clock_k, now)`` from
``pos_k`` (its point once its current action ends); the unclaimed targets F are split into
shares ``S_k``, each arm visiting its share in the best order, and the relaxed value is
``min over admissible partitions of max_k (avail_k + C[pos_k, S_k])``, with ``C[p, S]`` the
least time to pick all of S starting at p (open-path Held-Karp, one table per instance for
every start point, built by a compiled kernel in increasing mask order).

Which partitions are admissible comes from the rail (with ``margin = 0`` only: see below):
zones are disjoint and ordered by arm at every moment (docs/rules.md §4), so while arm k
picks target j, arm k+1's zone lies more than ``margin`` above ``z_j`` and arm k-1's more
than ``margin`` below. Each of those zones holds one of that arm's route points from now on:
``pos`` (the end of its current action, which is in its current zone) or a target of its
share (every later zone is a point or an action between two of them). So a partition is kept
only if, for every pair of neighbours k, k+1, ``max(z(pos_{k+1}), max z(S_{k+1})) - max
z(S_k) > margin`` and ``min z(S_{k+1}) - min(z(pos_k), min z(S_k)) > margin`` (an empty
share drops its own condition): e.g. the highest free target goes to the top arm unless that
arm stands above it. Admissible: every completion of the state under the collision rule
assigns each free target to the arm that picks it; that partition passes these tests (the
comparisons are the simulator's own ``z - hi > margin`` form, monotone under rounding), its
arms start no earlier than ``avail_k``, from the same points, with the same action times, so
each arm's last end is at least ``avail_k + C[pos_k, S_k]``; waiting only adds time, actions
already started are never undone, and the makespan is a max. An arm given nothing
contributes ``avail_k``, which is not above the makespan so far. With ``margin > 0`` the
test is off: a yield (docs/rules.md §5) slides an arm to a height that is none of its route
points, so the argument above fails there. With the geometric test off it is the
collision-free relaxation of :mod:`~marl_harvest.solvers.relaxed_bound`. The kernel places
the free targets one by one from the highest down and cuts a branch once its partial max
reaches the best value so far, which starts at the search's current cut (a bound at or above
it only needs to be known as such; the result is then the cut, still a lower bound). Bounds
are memoised by state, with the cut they were computed under.

Beyond ``bound_max_n`` targets (the table is ``(n + m) 2^n`` floats) a cheaper bound is used:
the max of, for each unclaimed target j, ``min_k(avail_k + d(pos_k, j) / v) + g`` (triangle
inequality) and the total remaining work ``W = sum_j (g + cheapest edge into j / v)`` spread
over the arms by water filling (``sum_k max(0, M - avail_k) >= W``, least M is
``min_s (sum of the s smallest avail + W) / s``). Both bound the relaxation too.

Duplicate states: two nodes whose simulator states are identical (claimed set, arm points,
zones and clocks, waiting flags, time, actor, makespan so far) have identical subtrees,
because the rules' future depends on nothing else, so a state already expanded in a pass is
skipped. No dominance between *different* states is used: an arm being earlier is not
provably better, since WAIT only sleeps until the next action end and cannot reproduce an
arbitrary later start.

Limits: ``time_limit`` (seconds per instance, counting incumbent, tables and search) and
``node_limit`` stop the search; the best plan found is returned and marked not proven
(:attr:`ExactResult.optimal`, ``ExactSolver.last_proven`` and ``proven_optimal`` in the plan
file). The kernels use numba when it is installed (compiled once, cached on disk) and run as
plain Python otherwise, which gives the same results far more slowly.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Outcomes, Plan, travel_time, validate
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.base import Clock, Deadline, check_time_limit
from marl_harvest.solvers.local_search import improve, warm_up
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver

try:  # the kernels below are plain Python too; numba only makes them fast
    from numba import njit
except ImportError:  # pragma: no cover - exercised only where numba is missing

    def njit(*args, **kwargs):  # type: ignore[no-redef]
        return (lambda f: f) if not args or not callable(args[0]) else args[0]


#: Nodes whose bound is within this (relative) of the incumbent are pruned: improvements
#: smaller than this are not searched for (the vectors ask for 1e-9).
PRUNE_RTOL = 1e-11
#: Most masks per call of the table kernel (calls grow to a few milliseconds each), so that a
#: time limit is checked while it builds.
TABLE_CHUNK = 1 << 13
#: Partition placements per second assumed, until measured, when a time limit caps one bound
#: call (half the time left, at the slowest rate seen, so a call stops near the deadline).
STEPS_PER_S = 1e6
#: First threshold of the iterative deepening, above the root bound relative to it.
THRESHOLD_STEP = 1e-3
#: Factor by which the distance of the threshold above the proven bound grows each pass.
THRESHOLD_GROWTH = 1.3
#: Seconds between progress lines on stderr (a terminal; otherwise 12 times this).
PROGRESS_EVERY = 5.0
#: With a time limit, the share of it after which an unproven search hands over to the anytime
#: planner, and the share that planner gets (:class:`ExactSolver`).
ANYTIME_SHARE = 0.1
#: Bounds remembered per instance (by state, a few hundred bytes each); the memo is emptied
#: when it grows past this.
CACHE_SIZE = 1 << 18
#: The most targets the exact search accepts: above ``bound_max_n`` its bound works on (B, n, n)
#: arrays for the B children of a node, about n^3 floats (64 MB at 200 targets, 8 GB at
#: 1,000), and its depth-first search recurses once per decision. Larger instances are refused
#: before any work.
MAX_TARGETS = 200


def check_size(inst: Instance, where: str = "instance") -> None:
    """HarvestError when ``inst`` has more targets than the exact search accepts."""
    if inst.n_targets > MAX_TARGETS:
        raise HarvestError(
            f"{where}: {inst.n_targets} targets, more than the {MAX_TARGETS} that exact accepts "
            "(its bound needs about n^3 floats)"
        )


def _cut(best: float) -> float:
    """Bounds at or above this are pruned: the incumbent less the tolerance."""
    return best - PRUNE_RTOL * max(1.0, abs(best)) if math.isfinite(best) else math.inf


class SearchLimitExceeded(HarvestError):
    """The exact search hit its node or time limit before proving optimality."""

    def __init__(self, message: str, result: ExactResult) -> None:
        super().__init__(message)
        self.result = result


@dataclass
class ExactPlan(Plan):
    """A plan of the exact search; its file entry says whether it is proven optimal
    (docs/rules.md §6: readers ignore unknown keys)."""

    proven_optimal: bool = True

    def to_json(self) -> dict:
        return {**super().to_json(), "proven_optimal": self.proven_optimal}


@dataclass
class ExactResult:
    """One instance's search outcome: the plan and whether it is proven optimal."""

    plan: ExactPlan | None  # None only when no complete plan exists (margin > 0 deadlocks)
    makespan: float  # inf when plan is None
    optimal: bool  # False when a limit stopped the search
    nodes: int  # nodes expanded
    time_s: float
    root_bound: float
    limit_hit: str | None = None  # "node_limit" or "time_limit"
    incumbent: float = math.inf  # the makespan the search started from
    lower_bound: float = -math.inf  # proven: no plan is shorter (the makespan once optimal)

    @property
    def proven(self) -> bool:
        return self.optimal


class _Limit(Exception):
    pass


# ----------------------------------------------------------------------------- kernels


@njit(cache=True)
def _table_chunk(tau_t: np.ndarray, cost: np.ndarray, lo: int, hi: int) -> None:  # pragma: no cover
    """Fill ``cost[S, p]`` for masks lo <= S < hi (all smaller masks done): the least time to
    pick all of S from point p, ``min over i in S of tau[p, i] + cost[S - i, i]``.

    ``tau_t[i, p]`` is the action time from point p (targets first, then homes) to target i.
    Entries with p a target in S are never read (they are not minimal paths).
    """
    n, n_points = tau_t.shape
    row = np.empty(n_points)
    for s in range(lo, hi):
        for p in range(n_points):
            row[p] = np.inf if s else 0.0
        for i in range(n):
            if (s >> i) & 1:
                rest = cost[s ^ (1 << i), i]
                for p in range(n_points):
                    v = tau_t[i, p] + rest
                    if v < row[p]:
                        row[p] = v
        for p in range(n_points):
            cost[s, p] = row[p]


def _height_range(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lowest, highest) target height of every mask; (inf, -inf) for the empty one."""
    lo = np.empty(1 << len(z))
    hi = np.empty(1 << len(z))
    lo[0], hi[0] = np.inf, -np.inf
    for b, zb in enumerate(z):  # masks 2^b + r, r < 2^b: target b joins mask r
        lo[1 << b : 2 << b] = np.minimum(lo[: 1 << b], zb)
        hi[1 << b : 2 << b] = np.maximum(hi[: 1 << b], zb)
    return lo, hi


@njit(cache=True)
def _neighbours_ok(
    lower: int,
    upper: int,
    z_lower: float,
    z_upper: float,
    lo: np.ndarray,
    hi: np.ndarray,
    margin: float,
) -> bool:  # pragma: no cover
    """Shares ``lower`` (arm k, standing at z_lower) and ``upper`` (arm k+1, at z_upper) leave
    each target a route point of the other arm on its proper side (module doc)."""
    if upper != 0 and not lo[upper] - min(z_lower, lo[lower]) > margin:
        return False
    if lower != 0 and not max(z_upper, hi[upper]) - hi[lower] > margin:
        return False
    return True


@njit(cache=True)
def _partition_bounds(
    cost: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    z: np.ndarray,
    order: np.ndarray,
    free: np.ndarray,
    point: np.ndarray,
    avail: np.ndarray,
    zp: np.ndarray,
    margin: np.ndarray,
    floor: np.ndarray,
    ceiling: np.ndarray,
    geometric: bool,
    budget: int,
) -> tuple[np.ndarray, int]:  # pragma: no cover
    """(B,) ``min(ceiling, min over admissible partitions of free of max_k avail + cost)``.

    Depth first over the free targets from the highest down (``order``), each given to one
    arm in turn. ``cost`` grows with the share (an open path through more targets is no
    shorter: triangle inequality, g >= 0), so a branch stops once its partial max reaches the
    best value so far, which starts at ``ceiling`` (a value that is not needed below it). The
    rail's test is decided at each leaf; one half of it already when an arm gets its first
    (highest) target: the arm above must then stand, or have gone, more than margin higher,
    and targets given to it later are lower. A row stops once its value is at most
    ``floor`` (the makespan so far). The result is never above the true minimum, so it is an
    admissible bound even where it is the ceiling. Returns (bounds, placements tried); it
    stops once these pass ``budget`` (a time limit is near; the bounds are then unusable).
    """
    n_rows, m = point.shape
    n = order.shape[0]
    out = np.empty(n_rows)
    elems = np.empty(n, np.int64)
    share = np.empty(m, np.int64)
    top = np.empty(m)
    choice = np.empty(n + 1, np.int64)
    old_top = np.empty(n + 1)
    part = np.empty(n + 1)
    steps = 0
    for b in range(n_rows):
        r = 0
        for i in range(n):
            if (free[b] >> order[i]) & 1:
                elems[r] = order[i]
                r += 1
        best = ceiling[b]
        part[0] = -np.inf
        for k in range(m):
            share[k] = 0
            top[k] = -np.inf
            part[0] = max(part[0], avail[b, k])
        t = 0
        choice[0] = -1
        while t >= 0:
            steps += 1
            if steps > budget:
                return out, steps
            if t == r:  # every target placed: a partition
                if part[r] < best:
                    ok = True
                    if geometric:
                        for k in range(m - 1):
                            if not _neighbours_ok(
                                share[k], share[k + 1], zp[b, k], zp[b, k + 1], lo, hi, margin[b]
                            ):
                                ok = False
                                break
                    if ok:
                        best = part[r]
                        if best <= floor[b]:
                            break
                t -= 1
                continue
            e = elems[t]
            k = choice[t]
            if k >= 0:  # undo the previous placement of e
                share[k] ^= 1 << e
                top[k] = old_top[t]
            k += 1
            v = np.inf
            while k < m:
                v = max(part[t], avail[b, k] + cost[share[k] | (1 << e), point[b, k]])
                if v < best:
                    if not geometric or share[k] != 0 or k == m - 1:
                        break
                    if max(zp[b, k + 1], top[k + 1]) - z[e] > margin[b]:
                        break
                k += 1
            if k == m:
                choice[t] = -1
                t -= 1
                continue
            choice[t] = k
            old_top[t] = top[k]
            if share[k] == 0:
                top[k] = z[e]
            share[k] |= 1 << e
            part[t + 1] = v
            t += 1
            choice[t] = -1
        out[b] = best
    return out, steps


def _build_table(
    inst: Instance,
    deadline: float,
    buffer: np.ndarray | None,
    clock: Clock = time.perf_counter,
    tau_t: np.ndarray | None = None,
    monotone: bool = False,
) -> np.ndarray:
    """``C[S, p]`` for every mask S and point p (targets, then homes), by the kernel above,
    into ``buffer`` where it has the right shape (a new table costs page faults); ``clock``
    reads the time that ``deadline`` is on."""
    n = inst.n_targets
    m = inst.n_arms
    # tau_t[j, p]: the action time into target j from point p (the targets, then the homes).
    if tau_t is None:
        tau_t = np.ascontiguousarray(inst.travel_times()[np.r_[m : m + n, 0:m]].T)
    shape = (1 << n, n + m)
    cost = buffer if buffer is not None and buffer.shape == shape else np.empty(shape)
    lo, chunk = 0, 64
    while lo < 1 << n:
        t = clock()
        if t > deadline:
            raise _Limit("time_limit")
        _table_chunk(tau_t, cost, lo, min(lo + chunk, 1 << n))
        lo += chunk
        if clock() - t < 0.005:  # chunks of a few milliseconds
            chunk = min(2 * chunk, TABLE_CHUNK)
    if monotone:  # C[S, p] := min over supersets T of S of C[T, p]: still no more than C
        masks = np.arange(1 << n)
        for i in range(n):
            low = masks[(masks >> i) & 1 == 0]
            cost[low] = np.minimum(cost[low], cost[low | (1 << i)])  # (indexing copies: assign)
    return cost


def _cheap_bound(sim: HarvestSim, inst: Instance, dtt: np.ndarray) -> np.ndarray:
    """(B,) the fallback bound where the Held-Karp tables would be too large (module doc)."""
    v, g = inst.velocity, inst.grasp_time
    free = ~sim.claimed  # (B, n)
    avail = np.maximum(sim.clock, sim.now[:, None])  # (B, m)
    d_arm = travel_time(np.linalg.norm(inst.targets[None, None] - sim.pos[:, :, None], axis=-1), v)
    finish = (avail[:, :, None] + d_arm).min(1) + g  # (B, n)
    lb_target = np.where(free, finish, -np.inf).max(1)
    # Cheapest way into each target: from an arm's point or another unclaimed target.
    from_t = np.where(free[:, :, None], dtt[None], np.inf).min(1)  # (B, n) over predecessors
    inc = np.minimum(d_arm.min(1), from_t) + g
    work = np.where(free, inc, 0.0).sum(1)
    a = np.sort(avail, 1)
    s = np.arange(1, a.shape[1] + 1)
    lb_work = ((np.cumsum(a, 1) + work[:, None]) / s).min(1)
    return np.maximum(lb_target, lb_work)


class StateBound:
    """Admissible lower bound on the final makespan of every row of a simulator (module doc).

    Built once per instance (``deadline``: a time on ``clock``, default ``perf_counter``,
    after which building stops with ``_Limit``, as does a bound call that would run past it;
    ``buffer``: a previous table's array to reuse); calling it on a
    numpy-backend ``HarvestSim`` holding copies of that instance gives a (B,) array.
    ``geometric=False`` drops the rail's partition test (then the root value is the
    collision-free relaxation).
    """

    def __init__(
        self,
        inst: Instance,
        max_dp_n: int = 20,
        geometric: bool = True,
        deadline: float = math.inf,
        buffer: np.ndarray | None = None,
        clock: Clock | None = None,
        outcomes: Outcomes | None = None,
    ) -> None:
        self.inst = inst
        self.hindsight = None if outcomes is None else Hindsight(inst, outcomes)
        # The rail's partition test holds where every later zone of an arm lies between its
        # route points; a yield (docs/rules.md §5, margin > 0 only) slides an arm beyond them,
        # so with a margin the bound is the collision-free relaxation alone.
        self.geometric = geometric and inst.margin == 0
        self.deadline = deadline
        self.clock = clock or time.perf_counter
        self._rate = STEPS_PER_S
        n = inst.n_targets
        tg = inst.targets
        dtt = travel_time(np.linalg.norm(tg[:, None] - tg[None], axis=-1), inst.velocity)
        np.fill_diagonal(dtt, np.inf)
        self._dtt = dtt
        self.exact_relaxation = n <= max_dp_n
        if self.hindsight is not None and not self.exact_relaxation:
            raise HarvestError(f"exact: the hindsight search needs n <= {max_dp_n} targets")
        if self.exact_relaxation:
            tau = None if self.hindsight is None else self.hindsight.tau_t
            self._cost = _build_table(inst, deadline, buffer, self.clock, tau, tau is not None)
            self._z = np.ascontiguousarray(tg[:, 2], dtype=np.float64)
            self._lo, self._hi = _height_range(self._z)
            self._order = np.argsort(-self._z, kind="stable").astype(np.int64)
            self._bits = 1 << np.arange(n, dtype=np.int64)
            self._points = np.concatenate([tg, inst.homes])  # the tables' start points

    def __call__(
        self,
        sim: HarvestSim,
        ceiling: np.ndarray | float = math.inf,
        rows: np.ndarray | Sequence[int | np.integer] | None = None,
    ) -> np.ndarray:
        """Bounds of the given ``rows`` (default all); where a bound is at least ``ceiling`` the
        result may be ``ceiling`` instead (still a lower bound, and all a search needs)."""
        rows = np.arange(sim.B) if rows is None else np.asarray(rows)
        makespan = sim.makespan[rows]
        if not self.exact_relaxation:
            part = sim.take(rows)
            lb = np.maximum(makespan, _cheap_bound(part, self.inst, self._dtt))
            return np.where(part.claimed.all(1), makespan, lb)
        n, m = sim.n, sim.m
        avail = np.maximum(sim.clock[rows], sim.now[rows, None])  # (B, m)
        current = sim.current[rows]
        point = np.where(current < n, current, n + np.arange(m))  # (B, m)
        # An arm that yielded stands off the tables' points (docs/rules.md §5): starting it from
        # the point its table row holds, earlier by the time between the two, keeps the bound
        # a bound (triangle inequality). Zero for every other arm.
        gap = np.linalg.norm(sim.pos[rows] - self._points[point], axis=-1)
        slack = travel_time(gap, self.inst.velocity)
        if self.hindsight is not None:  # the table's first moves are scaled by their factor
            slack = slack * self.hindsight.first_max
        avail = avail - slack
        free_rows = ~sim.claimed[rows]
        if self.hindsight is not None:
            avail, free_rows = self.hindsight.owed(sim, rows, avail, free_rows)
        free = free_rows.astype(np.int64) @ self._bits  # (B,) the unclaimed
        t0 = self.clock()
        left = self.deadline - t0
        budget = int(min(left * 0.5 * self._rate, 2**62)) if left < math.inf else 2**62
        if budget <= 0:
            raise _Limit("time_limit")
        relaxed, steps = _partition_bounds(
            self._cost,
            self._lo,
            self._hi,
            self._z,
            self._order,
            free,
            np.ascontiguousarray(point, dtype=np.int64),
            np.ascontiguousarray(avail),
            np.ascontiguousarray(sim.pos[rows, :, 2]),
            np.ascontiguousarray(sim.margin[rows], dtype=np.float64),
            np.ascontiguousarray(makespan),
            np.ascontiguousarray(np.broadcast_to(ceiling, (len(rows),)), dtype=np.float64),
            self.geometric,
            budget,
        )
        if steps > budget:
            raise _Limit("time_limit")
        dt = self.clock() - t0
        if steps > 10_000 and dt > 0:  # the slowest rate seen caps calls near a deadline
            self._rate = min(self._rate, steps / dt) if self._rate != STEPS_PER_S else steps / dt
        return np.maximum(makespan, relaxed)


class Hindsight:
    """The bound's view of known outcomes (docs/rules.md §8), for the hindsight optimum.

    With retries at once, apple j costs its first attempt, ``(d / v + g) f_j0``, plus
    ``R_j = g (f_j1 + ... + f_jF)`` for the retries up to its first success F. Scaled times
    break the triangle inequality, so an open path through more apples can be shorter; the
    table is then made monotone (each entry the least over supersets of its share), which keeps
    it a lower bound and sound for the partition search's pruning. An arm whose grasp failed,
    or is failing, owes its apple's remaining retries, added to when it is free; a failed apple
    is its arm's alone (retries at once)."""

    def __init__(self, inst: Instance, outcomes: Outcomes) -> None:
        n, m, g = inst.n_targets, inst.n_arms, inst.grasp_time
        fail = np.concatenate([outcomes.failed, np.zeros((n, 1), bool)], 1)
        factor = np.concatenate([outcomes.factor, np.ones((n, 1))], 1)
        first_win = np.argmin(fail, 1)  # attempt F_j: the first that succeeds
        upto = np.arange(fail.shape[1])[None] <= first_win[:, None]
        # owed[j, a]: g times the factors of attempts a..F_j (0 beyond F_j).
        w = np.where(upto, g * factor, 0.0)
        self.owed_from = np.cumsum(w[:, ::-1], 1)[:, ::-1]
        self.owed_from = np.concatenate([self.owed_from, np.zeros((n, 1))], 1)
        f0 = factor[:, 0]
        self.first_max = max(1.0, float(f0.max()))  # bounds the yield correction's scale
        tau = inst.travel_times() * f0[None] + self.owed_from[None, :, 1]  # (m + n, n)
        self.tau_t = np.ascontiguousarray(tau[np.r_[m : m + n, 0:m]].T)

    def owed(
        self, sim: HarvestSim, rows: np.ndarray, avail: np.ndarray, free: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(avail, free) with each failing or failed arm's retries added and its apple taken
        out of the free set."""
        n = sim.n
        miss = sim.miss[rows]  # (B, m)
        current = np.minimum(sim.current[rows], n - 1)
        att = np.take_along_axis(sim.attempts[rows], current, 1)
        att = np.minimum(att, self.owed_from.shape[1] - 1)
        extra = np.where(miss != 0, self.owed_from[current, att], 0.0)
        free = free.copy()
        r, k = np.nonzero(miss != 0)
        free[r, current[r, k]] = False
        return avail + extra, free


def _state_keys(sim: HarvestSim) -> list[bytes]:
    """Per row, the bytes of every attribute the future of the episode depends on."""
    parts = [
        sim.arms.reshape(sim.B, -1),
        sim.now[:, None],
        sim.makespan[:, None],
        sim.claimed.astype(np.float64),
        sim.waiting.astype(np.float64),
        sim.actor[:, None].astype(np.float64),
        sim.done[:, None].astype(np.float64),
        sim.attempts.astype(np.float64),
        sim.miss.astype(np.float64),
    ]
    flat = np.ascontiguousarray(np.concatenate(parts, 1))
    return [row.tobytes() for row in flat]


_WARM = False


def _warm_up() -> None:
    """Compile (or load from numba's cache) every kernel once, on a tiny instance, and warm up
    the local search, so that no instance's time limit pays for either."""
    _compile()
    warm_up()  # the local search (the anytime planner), then settle()


def _compile() -> None:
    global _WARM
    if not _WARM:
        from marl_harvest.problem import default_homes

        inst = Instance(default_homes(2), np.array([[0.2, 0.3, 0.1], [0.4, 0.1, 0.9]]))
        StateBound(inst)(HarvestSim.from_instances([inst], backend="numpy"))
        _WARM = True


def _nearest_under(inst: Instance, outcomes: Outcomes) -> Plan:
    """Nearest neighbour's plan (successful picks) and makespan under known outcomes, closed
    loop, failed grasps retried at once: the hindsight search's first incumbent."""
    import torch

    from marl_harvest.sim import rollout

    sim = HarvestSim.from_instances([inst], outcomes=[outcomes], retry_at_once=True)
    rule, gen = NearestNeighbourSolver(), torch.Generator().manual_seed(0)
    rollout(sim, lambda s: rule.decide(s, gen))
    return sim.plans()[0]


def _complete(inst: Instance, plan: Plan) -> bool:
    return len(plan.routes) == inst.n_arms and sum(len(r) for r in plan.routes) == inst.n_targets


class ExactSolver:
    """Proven-optimal plans (under the collision rule), for instances up to about 20 targets.

    ``time_limit`` (seconds per instance, everything included: the first plans, the tables,
    the anytime planner and the search) and ``node_limit`` stop the search; then
    ``on_limit="return"`` (default) returns the best plan found, marked not proven, while
    ``on_limit="raise"`` raises :class:`SearchLimitExceeded` (carrying it).
    ``self.results`` holds one :class:`ExactResult` per solved instance and ``last_proven``
    their flags.

    With a time limit the plan returned is at least the anytime planner's: where the search
    has not proven the optimum after ``anytime_share`` of the limit, the anytime planner gets
    the next ``anytime_share`` of it, starting from the best plan so far, and the search
    resumes from its proven bound with that plan as incumbent. The anytime planner is
    ``nearest_neighbour+ls`` (:func:`~marl_harvest.solvers.local_search.improve`), or with
    ``policy`` (a policy file) ``policy:PATH+search``. Instances proven within the first
    share (most below 20 targets) never pay for it; without a time limit it never runs (the
    search is then deterministic and ends at the optimum anyway). ``anytime_share=0`` turns
    it off. ``ls_time``: seconds of local search on the first incumbent before the search
    (at most a tenth of the time limit; off by default).

    ``dedup`` skips repeated states; ``bound_max_n`` is the largest n for the Held-Karp
    bound (beyond it, the cheaper bound of the module doc); ``geometric`` enables the rail's
    partition test. These only change the speed. ``progress`` (None: when stderr is a
    terminal, or once an instance runs a minute) prints a line with nodes, bound and
    incumbent to stderr every few seconds. The constructor compiles (or loads) the numba
    kernels and warms up the anytime planner, so no instance's time limit pays for that.
    ``clock``: what the time limit is read on (tests inject one).
    """

    name = "exact"

    def __init__(
        self,
        time_limit: float | None = None,
        node_limit: int | None = None,
        on_limit: str = "return",
        ls_time: float = 0.0,
        dedup: bool = True,
        bound_max_n: int = 20,
        geometric: bool = True,
        progress: bool | None = None,
        anytime_share: float = ANYTIME_SHARE,
        policy: str | None = None,
        clock: Clock | None = None,
    ) -> None:
        if on_limit not in ("raise", "return"):
            raise ValueError(f"on_limit must be 'raise' or 'return', got {on_limit!r}")
        check_time_limit("exact", time_limit, allow_zero=True)
        if not 0 <= anytime_share <= 0.5:
            raise HarvestError(f"exact: anytime_share must be in [0, 0.5], got {anytime_share}")
        self.node_limit = node_limit
        self.time_limit = time_limit
        self.on_limit = on_limit
        self.ls_time = ls_time
        self.dedup = dedup
        self.bound_max_n = bound_max_n
        self.geometric = geometric
        self.progress = progress
        self.anytime_share = anytime_share
        self.policy = policy
        self.clock = clock or time.perf_counter
        self.results: list[ExactResult] = []
        self.last_proven: list[bool] = []
        self._buffer: np.ndarray | None = None
        self._planner = None
        if policy is not None:
            from marl_harvest.solvers.policy_search import PolicySearchSolver

            self._planner = PolicySearchSolver(policy, time_limit=1.0)  # warms itself up
        _warm_up()

    def solve(
        self,
        instances: Sequence[Instance],
        seed: int = 0,
        initial_plans: Sequence[Plan | None] | None = None,
    ) -> list[Plan]:
        """One plan per instance, optimal unless a limit stopped its search (``seed`` goes to
        the anytime planner only: the search is deterministic). ``initial_plans`` (valid
        plans, or None) are extra incumbents, e.g. a learned planner's."""
        if initial_plans is not None and len(initial_plans) != len(instances):
            raise HarvestError(
                f"exact: {len(initial_plans)} initial plans for {len(instances)} instances"
            )
        for i, inst in enumerate(instances):  # every instance, before any work
            check_size(inst, f"exact: instance {i}")
        self.results, self.last_proven = [], []
        plans: list[Plan] = []
        for i, inst in enumerate(instances):
            start = None if initial_plans is None else initial_plans[i]
            res = self.solve_one(inst, where=f"instance {i}", incumbent=start, seed=seed + i)
            self.results.append(res)
            self.last_proven.append(res.optimal)
            if res.plan is None:
                why = (
                    f"stopped at its {res.limit_hit}" if res.limit_hit else "every branch deadlocks"
                )
                raise HarvestError(f"instance {i}: exact search found no complete plan ({why})")
            plans.append(res.plan)
        return plans

    def _ls_budget(self, left: float) -> float:
        """Seconds of local search for the first incumbent: ``ls_time``, at most a tenth of
        what is left of the time limit."""
        return max(0.0, min(self.ls_time, 0.1 * left))

    def _anytime(self, inst: Instance, start: Plan, seconds: float, seed: int) -> Plan:
        """The anytime planner's plan within ``seconds`` (class doc), from ``start``."""
        if self._planner is not None:
            from marl_harvest.solvers.policy_solver import check_arm_count

            try:
                check_arm_count(self._planner.policy, self.policy or "", inst.n_arms)
            except HarvestError:  # a policy for another arm count: the local search instead
                pass
            else:
                self._planner.time_limit = seconds
                self._planner.clock = self.clock
                return self._planner.solve([inst], seed=seed)[0]
        deadline = Deadline(seconds, self.clock)
        return improve(inst, start, rng=np.random.default_rng(seed), deadline=deadline)

    def _first_plans(
        self,
        inst: Instance,
        where: str,
        incumbent: Plan | None,
        outcomes: Outcomes | None,
        deadline: float,
    ) -> tuple[float, Plan | None]:
        """The first incumbent: nearest neighbour (under ``outcomes``, closed loop), the plan
        passed in, and ``ls_time`` of local search on the better one (not under outcomes)."""
        starts = [NearestNeighbourSolver().solve([inst])[0] if outcomes is None else
                  _nearest_under(inst, outcomes)]  # fmt: skip
        if outcomes is not None and incumbent is not None:
            raise HarvestError(f"{where}: the hindsight search takes no initial plan")
        if incumbent is not None:
            bad = validate(inst, incumbent)
            if bad:
                raise HarvestError(f"{where}: the initial plan is invalid: {bad[0]}")
            starts.append(incumbent)
        starts = [p for p in starts if _complete(inst, p)]
        budget = self._ls_budget(deadline - self.clock()) if outcomes is None else 0.0
        if starts and budget > 0:
            first = min(starts, key=lambda p: p.makespan)
            ls_deadline = Deadline(budget, self.clock)
            starts.append(improve(inst, first, rng=np.random.default_rng(0), deadline=ls_deadline))
        best_ms, best_plan = math.inf, None
        for p in starts:
            if _complete(inst, p) and p.makespan < best_ms:
                best_ms, best_plan = p.makespan, p
        return best_ms, best_plan

    def solve_one(
        self,
        inst: Instance,
        where: str = "instance",
        incumbent: Plan | None = None,
        seed: int = 0,
        outcomes: Outcomes | None = None,
        upper: float = math.inf,
    ) -> ExactResult:
        """Search one instance; raise :class:`SearchLimitExceeded` per ``on_limit``.

        ``outcomes`` (docs/rules.md §8): the *hindsight* optimum, the best makespan of every
        decision sequence given these outcomes, a failed grasp retried at once by its arm; its
        plan holds the successful picks only. The anytime planner and local search are off.
        ``upper``: a makespan some decision sequence is known to reach under ``outcomes``; the
        search only looks below it, and where it finds nothing lower the result's makespan is
        ``upper`` (its plan then nearest neighbour's)."""
        check_size(inst, where)
        _compile()
        clock = self.clock
        t0 = clock()
        deadline = math.inf if self.time_limit is None else t0 + self.time_limit
        n = inst.n_targets
        best_ms, best_plan = self._first_plans(inst, where, incumbent, outcomes, deadline)
        if outcomes is not None:
            best_ms = min(best_ms, upper)
        start_ms = best_ms
        # The anytime planner's turn (class doc): after the first share, for the next one.
        share = self.anytime_share * self.time_limit if self.time_limit is not None else 0.0
        anytime_at = t0 + share
        anytime_done = share <= 0 or outcomes is not None
        root = HarvestSim.from_instances(
            [inst], backend="numpy", outcomes=None if outcomes is None else [outcomes],
            retry_at_once=outcomes is not None,
        )  # fmt: skip
        nodes = 0
        limit_hit = None
        root_bound = lower = -math.inf
        bound = None
        while True:
            try:
                if bound is None:
                    bound = StateBound(
                        inst,
                        max_dp_n=self.bound_max_n,
                        geometric=self.geometric,
                        deadline=deadline,
                        buffer=self._buffer,
                        clock=clock,
                        outcomes=outcomes,
                    )
                    self._buffer = getattr(bound, "_cost", self._buffer)
                if root_bound == -math.inf:
                    bound.deadline = deadline
                    root_bound = lower = float(bound(root)[0])
                if lower < _cut(best_ms):
                    bound.deadline = deadline if anytime_done else min(deadline, anytime_at)
                    found, nodes = self._search(
                        root, bound, lower, best_ms, bound.deadline, t0, nodes
                    )
                    if found is not None:
                        best_ms, best_plan = found.makespan, found
                limit_hit = None
                break
            except _Limit as e:
                limit_hit = e.args[0]
                if len(e.args) == 4:
                    found, nodes, proven = e.args[1:4]
                    lower = max(lower, proven)
                    if found is not None and found.makespan < best_ms:
                        best_ms, best_plan = found.makespan, found
                if anytime_done or limit_hit != "time_limit" or bound is None:
                    break
                if clock() >= deadline or best_plan is None:
                    break
                # The search's share ran out unproven: the anytime planner's turn (class
                # doc), from the best plan so far; then the search resumes from ``lower``.
                anytime_done = True
                anytime_plan = self._anytime(inst, best_plan, min(share, deadline - clock()), seed)
                if _complete(inst, anytime_plan) and anytime_plan.makespan < best_ms:
                    best_ms, best_plan = anytime_plan.makespan, anytime_plan
        if root_bound == -math.inf and outcomes is not None:  # nominal times bound nothing
            root_bound = 0.0
        if root_bound == -math.inf:  # stopped while building the tables
            dtt = np.where(np.eye(n, dtype=bool), np.inf, _dist(inst))
            root_bound = float(np.maximum(0.0, _cheap_bound(root, inst, dtt))[0]) if n else 0.0
        lower = best_ms if limit_hit is None else min(best_ms, max(lower, root_bound))
        dt = clock() - t0
        plan: ExactPlan | None = None
        if best_plan is not None:
            plan = ExactPlan(
                routes=best_plan.routes,
                makespan=best_plan.makespan,
                solve_time_s=dt,
                yields=best_plan.yields,
                # Where ``upper`` won, the plan kept is not the optimum's (its makespan says so).
                proven_optimal=limit_hit is None and best_plan.makespan <= best_ms,
            )
        res = ExactResult(
            plan=plan,
            makespan=best_ms,
            optimal=limit_hit is None,
            nodes=nodes,
            time_s=dt,
            root_bound=root_bound,
            limit_hit=limit_hit,
            incumbent=start_ms,
            lower_bound=lower,
        )
        if limit_hit is not None and self.on_limit == "raise":
            lim = self.node_limit if limit_hit == "node_limit" else self.time_limit
            raise SearchLimitExceeded(
                f"{where}: exact search stopped at its {limit_hit} ({lim}) after {nodes} nodes "
                f"and {dt:.3g} s without proving optimality; best makespan so far {best_ms:.9g}, "
                f"proven lower bound {lower:.9g}. Raise the limit, or pass "
                f"on_limit='return' to get the best plan found.",
                res,
            )
        return res

    def _search(
        self,
        root: HarvestSim,
        bound: StateBound,
        lower: float,
        best_ms: float,
        deadline: float,
        t0: float,
        nodes: int = 0,
    ) -> tuple[Plan | None, int]:
        """Branch and bound below ``root``: (a plan better than ``best_ms`` or None, nodes
        expanded, counting on from ``nodes``; ``lower`` is a proven lower bound). A limit
        raises ``_Limit(reason, plan, nodes, proven lower bound)``.

        Depth-first passes under a rising threshold (iterative deepening on the bound): a pass
        prunes every node whose bound reaches ``min(threshold, incumbent)``. A pass that ends
        with the incumbent at or below its threshold has searched every node whose bound is
        below the incumbent: optimality is proven. Otherwise no plan is below the threshold,
        which becomes a proven lower bound, and the next pass sets it ``THRESHOLD_GROWTH``
        times further above (the fourth power of that where the last pass did not at least
        double the nodes: small steps would then mostly repeat earlier passes' work). The
        first passes stay close to the root bound, where the optimum usually is, instead of
        searching the subtrees of a poor incumbent depth first.
        """
        best_plan: Plan | None = None
        show = self.progress if self.progress is not None else sys.stderr.isatty()
        every = PROGRESS_EVERY if show else 12 * PROGRESS_EVERY
        report_at = t0 + every
        cache: dict[bytes, tuple[float, float]] = {}
        seen: set[bytes] = set()
        limit = math.inf
        pruned = math.inf  # least bound cut by the threshold in this pass

        def expand(batch: HarvestSim, row: int, mask: np.ndarray) -> None:
            nonlocal best_ms, best_plan, nodes, report_at, pruned
            nodes += 1
            if self.node_limit is not None and nodes > self.node_limit:
                raise _Limit("node_limit", best_plan, nodes - 1)
            now = self.clock()
            if now > deadline:
                raise _Limit("time_limit", best_plan, nodes - 1)
            if now > report_at:
                report_at = now + every
                print(
                    f"exact: {now - t0:.0f} s, {nodes} nodes, proven bound {lower:.6f}, "
                    f"threshold {limit:.6f}, incumbent {best_ms:.6f}",
                    file=sys.stderr,
                    flush=True,
                )
            acts = np.flatnonzero(mask)
            kids = batch.take(np.full(len(acts), row))
            kids.step(acts)
            done = kids.done
            fin = done & ~kids.truncated
            if fin.any():
                ms = np.where(fin, kids.makespan, np.inf)
                j = int(np.argmin(ms))
                if ms[j] < best_ms:
                    best_ms = float(ms[j])
                    best_plan = kids.take(np.array([j])).plans()[0]
            open_ = np.flatnonzero(~done)
            if open_.size == 0:
                return
            ceil = min(_cut(best_ms), limit)
            lb = np.full(len(acts), np.inf)
            if self.dedup:
                keys = _state_keys(kids)
                need = []
                for i in open_:
                    hit = cache.get(keys[i])
                    # (value, ceiling it was computed under): exact below that ceiling.
                    if hit is not None and (hit[0] < hit[1] or hit[1] >= ceil):
                        lb[i] = hit[0]
                    else:
                        need.append(i)
                if need:
                    lb[need] = bound(kids, ceil, need)
                    if len(cache) > CACHE_SIZE:
                        cache.clear()
                    cache.update((keys[i], (float(lb[i]), ceil)) for i in need)
            else:
                keys = None
                lb[open_] = bound(kids, ceil, open_)
            masks = cast(np.ndarray, kids.action_mask())  # a numpy-backend sim
            order = open_[np.lexsort((kids.makespan[open_], lb[open_]))]
            for c in order:
                cut = _cut(best_ms)
                if lb[c] >= min(cut, limit):
                    if lb[c] < cut:
                        pruned = min(pruned, float(lb[c]))
                    break  # sorted by bound: every later child is pruned too
                if keys is not None:
                    if keys[c] in seen:
                        continue
                    seen.add(keys[c])
                expand(kids, int(c), masks[c])

        step = THRESHOLD_STEP * max(1.0, abs(lower))
        size = 0  # nodes of the last pass
        while lower < _cut(best_ms):
            limit = lower + step
            if limit >= _cut(best_ms):
                limit = math.inf
            seen.clear()
            pruned = math.inf
            before = nodes
            try:
                expand(root, 0, cast(np.ndarray, root.action_mask())[0])
            except _Limit as e:  # hand the search's state on (the bound's carries none)
                done = e.args[2] if len(e.args) > 2 else nodes
                raise _Limit(e.args[0], best_plan, done, lower) from None
            if best_ms <= limit or not math.isfinite(pruned):
                break  # every node below the incumbent was searched
            lower = max(limit, pruned)
            # Passes that barely grow would repeat the earlier ones' work: take bigger steps.
            grew = nodes - before >= 2 * size
            size = nodes - before
            step *= THRESHOLD_GROWTH if grew else THRESHOLD_GROWTH**4
        return best_plan, nodes


def _dist(inst: Instance) -> np.ndarray:
    tg = inst.targets
    return travel_time(np.linalg.norm(tg[:, None] - tg[None], axis=-1), inst.velocity)


def brute_force(
    inst: Instance, start: HarvestSim | None = None, max_rows: int = 2_000_000
) -> tuple[float, Plan | None]:
    """The optimum by enumerating every legal action sequence (no pruning), to check ``exact``.

    Level by level through the simulator: every open row is copied once per legal action and
    all are stepped together. ``start`` (a numpy-backend batch of one of ``inst``) searches
    from that state instead of the beginning. Meant for n <= 6; raises beyond ``max_rows``
    open sequences at one level. Returns ``(inf, None)`` when every sequence deadlocks.
    """
    sim = (
        HarvestSim.from_instances([inst], backend="numpy")
        if start is None
        else start.take(np.zeros(1, dtype=np.int64))
    )
    best, plan = math.inf, None
    while True:
        fin = sim.done & ~sim.truncated
        if fin.any():
            ms = np.where(fin, sim.makespan, np.inf)
            j = int(np.argmin(ms))
            if ms[j] < best:
                best, plan = float(ms[j]), sim.take(np.array([j])).plans()[0]
        rows, acts = np.nonzero(sim.action_mask() & ~sim.done[:, None])
        if rows.size == 0:
            return best, plan
        if rows.size > max_rows:
            raise HarvestError(f"brute force: more than {max_rows} open sequences at one level")
        sim = sim.take(rows)
        sim.step(acts)
