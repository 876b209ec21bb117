"""``exact``: the optimum under the collision rule, by depth-first branch and bound.

The search runs over the decision process (docs/rules.md §5) itself, through
:class:`~marl_harvest.sim.HarvestSim` (numpy backend): at each decision the arm to act
starts one of its legal targets, or WAITs where WAIT is legal. No rule is re-implemented
here; the simulator's ``action_mask`` and ``step`` define the tree, so the optimum found is
the optimum over every plan the decision process can produce (what the reference vectors
call ``optimum``).

Expansion is batched: a node is one row of a batch; expanding it copies that row once per
legal action with one ``take``, advances all children with one ``step`` and one
``action_mask``, and bounds them all at once. On the 2-core development machine this was
about twice as fast per node as ``restore`` + ``step`` per child on a batch of one (m = 2).

Lower bound (:class:`StateBound`): the larger of the makespan so far and the optimum of the
*relaxed* remaining problem, in which the collision rule is dropped: arm k's next action
starts at ``avail_k = max(clock_k, now)`` from ``pos_k`` (its point once its current action
ends) and the unclaimed targets F are split among the arms, each arm visiting its share in
the best order, ``relaxed = min over partitions (S_k) of F of max_k (avail_k + C[pos_k, S_k])``
with ``C[p, S]`` the least time to pick all of S starting at p (Held-Karp over open paths,
precomputed once per instance for every start point, i.e. every target and every home).
Admissible: any completion of the state under the collision rule is a completion of the
relaxation (its arms start no earlier than ``avail_k``, from the same points, with the same
action times; waiting only adds time), so its makespan is at least the relaxed optimum, and
actions already started are never undone and the makespan is a max. An arm given nothing
contributes ``avail_k``, which is not above the makespan so far (``now`` is always the end of
some action, or 0; a busy arm's clock is its current action's end). At the root it equals
the vectors' ``relaxed_bound``. Cost per bound: O(2^n) per row for m <= 2, O(3^n) for
m >= 3, so beyond ``max_dp_n`` targets (or 3^n pairs) a cheaper bound is used: the max of,
for each unclaimed target j, ``min_k(avail_k + d(pos_k, j) / v) + g`` (triangle inequality)
and the total remaining work ``W = sum_j (g + cheapest edge into j / v)`` spread over the
arms by water filling (``sum_k max(0, M - avail_k) >= W``, least M is
``min_s (sum of the s smallest avail + W) / s``). Both are bounds of the relaxation too.

Children are searched in order of their bound (then their makespan so far), so the first
dive is a good greedy plan; the nearest-neighbour plan is the initial incumbent. A node is
pruned when its bound is not below the incumbent (less ``PRUNE_RTOL``).

Duplicate states: two nodes whose simulator states are identical (claimed set, arm points,
zones and clocks, waiting flags, time, actor, makespan so far) have identical subtrees,
because the rules' future depends on nothing else (the decision log only records the past),
so a state already expanded is skipped: everything below it was searched against an
incumbent at least as large as the current one. No dominance between *different* states is
used: an arm being earlier is not provably better, since WAIT only sleeps until the next
action end and cannot reproduce an arbitrary later start. (It saves 5-15 % of the nodes.)

Measured on the 2-core development machine, mean (max) seconds per instance: n = 6, 8, 10,
12 with m = 2: 0.015 (0.04), 0.03 (0.12), 0.12 (0.7), 0.55 (1.6); n = 7, m = 1: 0.004;
n = 6, m = 3: 0.08 (0.21); n = 8, m = 3: 0.3 (0.8).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from marl_harvest.problem import HarvestError, Instance, Plan
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver

#: Nodes whose bound is within this (relative) of the incumbent are pruned: improvements
#: smaller than this are not searched for (the vectors ask for 1e-9).
PRUNE_RTOL = 1e-11


def _cut(best: float) -> float:
    """Bounds at or above this are pruned: the incumbent less the tolerance."""
    return best - PRUNE_RTOL * max(1.0, abs(best)) if math.isfinite(best) else math.inf


class SearchLimitExceeded(HarvestError):
    """The exact search hit its node or time limit before proving optimality."""

    def __init__(self, message: str, result: ExactResult) -> None:
        super().__init__(message)
        self.result = result


@dataclass
class ExactResult:
    """One instance's search outcome: the plan and whether it is proven optimal."""

    plan: Plan | None  # None only when no complete plan exists (margin > 0 deadlocks)
    makespan: float  # inf when plan is None
    optimal: bool  # False when a limit stopped the search
    nodes: int  # nodes expanded
    time_s: float
    root_bound: float
    limit_hit: str | None = None  # "node_limit" or "time_limit"


class _Limit(Exception):
    pass


def _cheap_bound(sim: HarvestSim, inst: Instance, dtt: np.ndarray) -> np.ndarray:
    """(B,) the fallback bound where the Held-Karp tables would be too large (module doc)."""
    v, g = inst.velocity, inst.grasp_time
    free = ~sim.claimed  # (B, n)
    avail = np.maximum(sim.clock, sim.now[:, None])  # (B, m)
    d_arm = np.linalg.norm(inst.targets[None, None] - sim.pos[:, :, None], axis=-1) / v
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


def _held_karp_from_points(inst: Instance) -> np.ndarray:
    """``C[p, S]``: least time for an arm at point p (targets, then homes) to pick all of S."""
    n, v, g = inst.n_targets, inst.velocity, inst.grasp_time
    tg = inst.targets
    dtt = np.linalg.norm(tg[:, None] - tg[None], axis=-1) / v
    size = 1 << n
    # path[S, j]: shortest path through S that ends (by symmetry: starts) at j; inf if j not in S.
    path = np.full((size, n), np.inf)
    idx = np.arange(n)
    path[1 << idx, idx] = 0.0
    masks = np.arange(size)
    pop = np.zeros(size, dtype=np.int64)
    for b in range(n):
        pop += (masks >> b) & 1
    for c in range(2, n + 1):
        layer = masks[pop == c]
        for j in range(n):
            sel = layer[(layer >> j) & 1 == 1]
            path[sel, j] = (path[sel ^ (1 << j)] + dtt[:, j]).min(1)
    points = np.concatenate([tg, inst.homes])
    dpt = np.linalg.norm(points[:, None] - tg[None], axis=-1) / v  # (P, n)
    cost = np.empty((len(points), size))
    for p in range(len(points)):
        cost[p] = (path + dpt[p]).min(1)
    cost[:, 0] = 0.0
    return cost + pop[None] * g


def _submask_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All 3^n pairs (S, T), T a submask of S, grouped by S: (T, group starts)."""
    s = np.zeros(1, dtype=np.int64)
    t = np.zeros(1, dtype=np.int64)
    for b in range(n):
        bit = 1 << b
        s = np.concatenate([s, s | bit, s | bit])
        t = np.concatenate([t, t, t | bit])
    order = np.argsort(s, kind="stable")
    s, t = s[order], t[order]
    return s, t, np.searchsorted(s, np.arange(1 << n))


class StateBound:
    """Admissible lower bound on the final makespan of every row of a simulator (module doc).

    Built once per instance; calling it on a numpy-backend ``HarvestSim`` holding copies of that
    instance gives a (B,) array.
    """

    def __init__(self, inst: Instance, max_dp_n: int = 16, max_pairs: int = 200_000) -> None:
        self.inst = inst
        n, m = inst.n_targets, inst.n_arms
        tg = inst.targets
        dtt = np.linalg.norm(tg[:, None] - tg[None], axis=-1) / inst.velocity
        np.fill_diagonal(dtt, np.inf)
        self._dtt = dtt
        self.exact_relaxation = n <= max_dp_n and (m <= 2 or 3**n <= max_pairs)
        if self.exact_relaxation:
            self._cost = _held_karp_from_points(inst)
            self._masks = np.arange(1 << n)
            self._bits = 1 << np.arange(n)
            if m >= 3:
                self._pairs = _submask_pairs(n)

    def __call__(self, sim: HarvestSim) -> np.ndarray:
        if not self.exact_relaxation:
            lb = np.maximum(sim.makespan, _cheap_bound(sim, self.inst, self._dtt))
            return np.where(sim.claimed.all(1), sim.makespan, lb)
        n, m = sim.n, sim.m
        avail = np.maximum(sim.clock, sim.now[:, None])  # (B, m)
        point = np.where(sim.current < n, sim.current, n + np.arange(m))  # (B, m)
        free = (~sim.claimed) @ self._bits  # (B,) bitmask of the unclaimed targets
        cost = self._cost
        last = avail[:, -1:] + cost[point[:, -1]]  # (B, 2^n): arm m-1 alone picks S
        if m == 1:
            relaxed = last[np.arange(sim.B), free]
        else:
            for k in range(m - 2, 0, -1):  # arms k..m-1 share S, for every S
                s, t, starts = self._pairs
                mine = avail[:, k : k + 1] + cost[point[:, k]][:, t]
                vals = np.maximum(mine, last[:, s ^ t])
                last = np.minimum.reduceat(vals, starts, axis=1)
            sub = self._masks[None]  # arm 0 takes sub, the others the rest of free
            f = free[:, None]
            ok = (sub & ~f) == 0
            rest = np.take_along_axis(last, np.where(ok, f ^ sub, 0), 1)
            vals = np.maximum(avail[:, :1] + cost[point[:, 0]], rest)
            relaxed = np.where(ok, vals, np.inf).min(1)
        return np.maximum(sim.makespan, relaxed)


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
    ]
    flat = np.ascontiguousarray(np.concatenate(parts, 1))
    return [row.tobytes() for row in flat]


class ExactSolver:
    """Proven-optimal plans (under the collision rule) for small instances.

    ``node_limit`` / ``time_limit`` (per instance) stop the search; then ``on_limit="raise"``
    (default) raises :class:`SearchLimitExceeded` (carrying the best plan so far), while
    ``on_limit="return"`` returns the best plan found and marks it ``optimal=False`` in
    ``self.results``. ``self.results`` holds one :class:`ExactResult` per solved instance.
    ``dedup`` skips repeated states; ``bound_max_n`` is the largest n for the Held-Karp bound
    (beyond it, the cheaper bound of the module doc). Both only change the speed.
    """

    name = "exact"

    def __init__(
        self,
        node_limit: int | None = None,
        time_limit: float | None = None,
        on_limit: str = "raise",
        dedup: bool = True,
        bound_max_n: int = 16,
    ) -> None:
        if on_limit not in ("raise", "return"):
            raise ValueError(f"on_limit must be 'raise' or 'return', got {on_limit!r}")
        self.node_limit = node_limit
        self.time_limit = time_limit
        self.on_limit = on_limit
        self.dedup = dedup
        self.bound_max_n = bound_max_n
        self.results: list[ExactResult] = []

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        """One optimal plan per instance (``seed`` is unused: the search is deterministic)."""
        self.results = []
        plans = []
        for i, inst in enumerate(instances):
            res = self.solve_one(inst, where=f"instance {i}")
            self.results.append(res)
            if res.plan is None:
                why = (
                    f"stopped at its {res.limit_hit}" if res.limit_hit else "every branch deadlocks"
                )
                raise HarvestError(f"instance {i}: exact search found no complete plan ({why})")
            plans.append(res.plan)
        return plans

    def solve_one(self, inst: Instance, where: str = "instance") -> ExactResult:
        """Search one instance; raise :class:`SearchLimitExceeded` per ``on_limit``."""
        t0 = time.perf_counter()
        bound = StateBound(inst, max_dp_n=self.bound_max_n)
        n = inst.n_targets
        best_ms = math.inf
        best_plan: Plan | None = None
        nn = NearestNeighbourSolver().solve([inst])[0]
        if len(nn.routes) == inst.n_arms and sum(len(r) for r in nn.routes) == n:
            best_ms, best_plan = nn.makespan, nn
        root = HarvestSim.from_instances([inst], backend="numpy")
        root_bound = float(bound(root)[0])
        seen: set[bytes] = set()
        nodes = 0
        deadline = None if self.time_limit is None else t0 + self.time_limit

        def expand(batch: HarvestSim, row: int, mask: np.ndarray) -> None:
            nonlocal best_ms, best_plan, nodes
            nodes += 1
            if self.node_limit is not None and nodes > self.node_limit:
                raise _Limit("node_limit")
            if deadline is not None and time.perf_counter() > deadline:
                raise _Limit("time_limit")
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
            lb = bound(kids)
            masks = kids.action_mask()
            keys = _state_keys(kids) if self.dedup else None
            order = open_[np.lexsort((kids.makespan[open_], lb[open_]))]
            for c in order:
                if lb[c] >= _cut(best_ms):
                    break  # sorted by bound: every later child is pruned too
                if keys is not None:
                    if keys[c] in seen:
                        continue
                    seen.add(keys[c])
                expand(kids, int(c), masks[c])

        limit_hit = None
        try:
            if root_bound < _cut(best_ms):
                expand(root, 0, root.action_mask()[0])
        except _Limit as e:
            limit_hit = str(e)
        dt = time.perf_counter() - t0
        if best_plan is not None:
            best_plan.solve_time_s = dt
        res = ExactResult(
            plan=best_plan,
            makespan=best_ms,
            optimal=limit_hit is None,
            nodes=nodes,
            time_s=dt,
            root_bound=root_bound,
            limit_hit=limit_hit,
        )
        if limit_hit is not None and self.on_limit == "raise":
            lim = self.node_limit if limit_hit == "node_limit" else self.time_limit
            raise SearchLimitExceeded(
                f"{where}: exact search stopped at its {limit_hit} ({lim}) after {nodes} nodes "
                f"and {dt:.3g} s without proving optimality; best makespan so far {best_ms:.9g}, "
                f"root lower bound {root_bound:.9g}. Raise the limit, or pass "
                f"on_limit='return' to get the best plan found.",
                res,
            )
        return res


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
