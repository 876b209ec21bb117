"""``exact``: the optimum under the collision rule, by depth-first branch and bound.

The search runs over the SPEC section 4 decision process itself, through
:class:`~marl_harvest.sim.HarvestSim` (numpy backend): at each decision the arm to act
starts one of its legal targets, or WAITs where WAIT is legal. No rule is re-implemented
here; the simulator's ``action_mask`` and ``step`` define the tree, so the optimum found is
the optimum over every plan the decision process can produce (the reference vectors'
``optimum``).

A node is one row of a batch. Expanding it copies the row once per legal action with one
``take`` and advances all children with one batched ``step`` and one ``action_mask``;
bounds are computed for all children at once. Measured on a 2-core machine (n8_m2
vectors) this costs about a quarter of ``restore`` + ``step`` + ``action_mask`` per child.

Lower bound (:func:`lower_bound`) at a state, the max of three terms, each admissible (never
above the makespan of any completion of the state), so pruning a node whose bound is not
below the incumbent never loses a strictly better plan:

* the makespan so far: actions already started are never undone and the makespan is a max;
* for every unclaimed target j, ``min_k(avail_k + d(pos_k, j) / v) + g``: j is picked by
  some arm k, whose next action starts no earlier than ``avail_k = max(clock_k, now)`` from
  ``pos_k`` (its point once its current action ends); by the triangle inequality any detour
  through other targets is at least as long, and waiting and extra grasps only add time;
* the remaining work spread over the arms: every unclaimed target costs at least
  ``w_j = g + min(d over possible predecessors of j) / v`` (a predecessor is another unclaimed
  target or some arm's ``pos``), so the total future work ``W >= sum_j w_j``. An arm k that
  works ends at ``>= avail_k + work_k``, so the makespan M satisfies
  ``sum_k max(0, M - avail_k) >= W``; the least such M is ``min_s (sum of the s smallest
  avail + W) / s`` (water filling), which is what is used.

Children are searched in order of their bound (then their new makespan), so the first dive is
a good greedy plan; the nearest-neighbour plan is the initial incumbent.

Pruning beyond the bound: two children (or any two nodes) whose simulator states are
identical (same claimed set, arm points, zones, clocks, waiting flags, time and actor) have
identical subtrees, because the rules' future depends on nothing else (the decision log only
records the past). So a state already expanded is skipped: everything below it was searched
with an incumbent at least as large as the current one. No dominance between *different*
states is used: an arm that is earlier is not provably better, since WAIT only sleeps until
the next action end and cannot reproduce an arbitrary later start.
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


def _statics(inst: Instance) -> tuple[np.ndarray, np.ndarray]:
    """Target points and the target-target time matrix (inf on the diagonal)."""
    tg = inst.targets
    d = np.linalg.norm(tg[:, None, :] - tg[None, :, :], axis=-1) / inst.velocity
    np.fill_diagonal(d, np.inf)
    return tg, d


def lower_bound(sim: HarvestSim, inst: Instance, dtt: np.ndarray | None = None) -> np.ndarray:
    """(B,) admissible lower bound on the final makespan of each row (see the module doc).

    ``sim`` must use the numpy backend and hold copies of ``inst`` only.
    """
    if dtt is None:
        dtt = _statics(inst)[1]
    v, g = inst.velocity, inst.grasp_time
    free = ~sim.claimed  # (B, n)
    pos = sim.pos  # (B, m, 3)
    avail = np.maximum(sim.clock, sim.now[:, None])  # (B, m)
    d_arm = np.linalg.norm(inst.targets[None, None] - pos[:, :, None], axis=-1) / v  # (B, m, n)
    finish = (avail[:, :, None] + d_arm).min(1) + g  # (B, n)
    lb_target = np.where(free, finish, -np.inf).max(1)
    # Cheapest way into each target: from an arm's point or another unclaimed target.
    from_t = np.where(free[:, :, None], dtt[None], np.inf).min(1)  # (B, n) over predecessors
    inc = np.minimum(d_arm.min(1), from_t) + g
    work = np.where(free, inc, 0.0).sum(1)
    a = np.sort(avail, 1)
    s = np.arange(1, a.shape[1] + 1)
    lb_work = ((np.cumsum(a, 1) + work[:, None]) / s).min(1)
    lb = np.maximum(np.maximum(sim.makespan, lb_target), lb_work)
    return np.where(free.any(1), lb, sim.makespan)


def _state_keys(sim: HarvestSim) -> list[bytes]:
    """Per row, the bytes of every attribute the future of the episode depends on."""
    parts = [
        sim.arms.reshape(sim.B, -1),
        sim.now[:, None],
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
    """

    name = "exact"

    def __init__(
        self,
        node_limit: int | None = None,
        time_limit: float | None = None,
        on_limit: str = "raise",
        dedup: bool = True,
    ) -> None:
        if on_limit not in ("raise", "return"):
            raise ValueError(f"on_limit must be 'raise' or 'return', got {on_limit!r}")
        self.node_limit = node_limit
        self.time_limit = time_limit
        self.on_limit = on_limit
        self.dedup = dedup
        self.results: list[ExactResult] = []

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        """One optimal plan per instance (``seed`` is unused: the search is deterministic)."""
        self.results = []
        plans = []
        for i, inst in enumerate(instances):
            res = self.solve_one(inst, where=f"instance {i}")
            self.results.append(res)
            if res.plan is None:
                raise HarvestError(
                    f"instance {i}: no complete plan exists (every branch deadlocks)"
                )
            plans.append(res.plan)
        return plans

    def solve_one(self, inst: Instance, where: str = "instance") -> ExactResult:
        """Search one instance; raise :class:`SearchLimitExceeded` per ``on_limit``."""
        t0 = time.perf_counter()
        _, dtt = _statics(inst)
        n = inst.n_targets
        best_ms = math.inf
        best_plan: Plan | None = None
        nn = NearestNeighbourSolver().solve([inst])[0]
        if len(nn.routes) == inst.n_arms and sum(len(r) for r in nn.routes) == n:
            best_ms, best_plan = nn.makespan, nn
        root = HarvestSim.from_instances([inst], backend="numpy")
        root_bound = float(lower_bound(root, inst, dtt)[0])
        seen: set[bytes] = set()
        nodes = 0
        deadline = None if self.time_limit is None else t0 + self.time_limit

        def expand(batch: HarvestSim, row: int, mask: np.ndarray) -> None:
            nonlocal best_ms, best_plan, nodes
            nodes += 1
            if self.node_limit is not None and nodes > self.node_limit:
                raise _Limit("node_limit")
            if deadline is not None and (nodes & 63) == 0 and time.perf_counter() > deadline:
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
            lb = lower_bound(kids, inst, dtt)
            masks = kids.action_mask()
            keys = _state_keys(kids) if self.dedup else None
            order = open_[np.lexsort((kids.makespan[open_], lb[open_]))]
            for c in order:
                if lb[c] >= best_ms - PRUNE_RTOL * max(1.0, abs(best_ms)):
                    break  # sorted by bound: every later child is pruned too
                if keys is not None:
                    if keys[c] in seen:
                        continue
                    seen.add(keys[c])
                expand(kids, int(c), masks[c])

        limit_hit = None
        try:
            if root_bound < best_ms - PRUNE_RTOL * max(1.0, abs(best_ms)):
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


def brute_force(inst: Instance, max_leaves: int = 5_000_000) -> tuple[float, Plan | None]:
    """The optimum by enumerating every legal action sequence (no pruning), for checking.

    Level by level: every open row is copied once per legal action and all are stepped
    together. Meant for n <= 6; raises if the tree has more than ``max_leaves`` open rows.
    """
    sim = HarvestSim.from_instances([inst], backend="numpy")
    best, plan = math.inf, None
    while sim.B:
        fin = sim.done & ~sim.truncated
        if fin.any():
            ms = np.where(fin, sim.makespan, np.inf)
            j = int(np.argmin(ms))
            if ms[j] < best:
                best, plan = float(ms[j]), sim.take(np.array([j])).plans()[0]
        mask = sim.action_mask() & ~sim.done[:, None]
        rows, acts = np.nonzero(mask)
        if rows.size == 0:
            break
        if rows.size > max_leaves:
            raise HarvestError(f"brute force: more than {max_leaves} open sequences")
        sim = sim.take(rows)
        sim.step(acts)
    return best, plan
