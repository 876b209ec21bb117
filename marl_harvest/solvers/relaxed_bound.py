"""``relaxed_bound``: the exact optimum with the collision rule ignored, a lower bound.

Dropping the collision rule (docs/rules.md §4) leaves a min-max open multiple TSP: arm ``k``
starts at ``homes[k]`` and its time is the sum of ``d / v + g`` over its route. Every plan that
obeys the rule is also a plan of this relaxation, so its optimum never exceeds the true one;
that makes it a cheap yardstick for heuristics on sizes the exact solver cannot reach.

Method, exact and vectorised with numpy:

1. Held-Karp per arm, one popcount layer of subsets at a time: ``dp[k, S, j]`` is the least
   time for arm ``k`` to visit subset ``S`` ending at ``j``; ``best[k, S] = min_j dp[k, S, j]``
   and ``best[k, {}] = 0``.  Cost ``O(m n^2 2^n)`` time, ``m n 2^n`` floats of memory.
2. Combine the arms over partitions: ``g_0 = best_0`` and
   ``g_k[S] = min over T subset of S of max(g_{k-1}[S \\ T], best_k[T])``.  Only the last arm
   needs ``S = full`` (``2^n`` submasks, so m = 1 and m = 2 cost nothing extra); each middle arm
   (m >= 3) enumerates all ``3^n`` (S, T) pairs.
3. Backtrack through both to get the routes.

Limits keep one instance within a few seconds and about half a GB on a slow 2-core machine
(measured: n = 16, m = 2 in 0.3 s; n = 18, m = 2 in 2 s; n = 14, m = 3 in 1.2 s):
n <= :data:`MAX_TARGETS_FEW_ARMS` (18) for m <= 2, n <= :data:`MAX_TARGETS_MANY_ARMS` (14)
for m >= 3, and at most :data:`MAX_TABLE_FLOATS` Held-Karp entries (m n 2^n).  Time grows
linearly in the number of middle arms.  Larger instances raise HarvestError (a ValueError).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Plan, back_to_back

#: Largest n accepted when m <= 2 (Held-Karp: m n 2^n floats; n = 18 takes ~2 s, ~0.3 GB).
MAX_TARGETS_FEW_ARMS = 18
#: Largest n accepted when m >= 3 (partition DP: 3^n (S, T) pairs per middle arm; n = 14
#: takes ~1 s and ~0.5 GB for m = 3).
MAX_TARGETS_MANY_ARMS = 14
#: Largest Held-Karp table (m n 2^n float64 entries, 256 MB), which bounds m for small n.
MAX_TABLE_FLOATS = 1 << 25


def _check_size(n: int, m: int) -> None:
    """Refuse sizes whose tables would take minutes or gigabytes, rather than thrash."""
    limit = MAX_TARGETS_FEW_ARMS if m <= 2 else MAX_TARGETS_MANY_ARMS
    if n > limit:
        raise HarvestError(
            f"relaxed_bound: instance with n={n} targets and m={m} arms is too large "
            f"(exact DP supports n <= {limit} for m {'<= 2' if m <= 2 else '>= 3'})"
        )
    if m * n * (1 << n) > MAX_TABLE_FLOATS:
        raise HarvestError(
            f"relaxed_bound: instance with n={n} targets and m={m} arms is too large "
            f"(Held-Karp table m*n*2^n = {m * n * (1 << n)} > {MAX_TABLE_FLOATS} entries)"
        )


def _times(inst: Instance) -> tuple[np.ndarray, np.ndarray]:
    """Action times: ``first[k, j]`` from home k to target j, ``step[i, j]`` target to target."""
    times = inst.travel_times()  # from the homes, then from the targets
    return times[: inst.n_arms], times[inst.n_arms :]


def _held_karp(first: np.ndarray, step: np.ndarray) -> np.ndarray:
    """``dp[k, S, j]``: least time for arm k to visit subset S ending at j (inf if j not in S)."""
    m, n = first.shape
    size = 1 << n
    dp = np.full((m, size, n), np.inf)
    idx = np.arange(n)
    dp[:, 1 << idx, idx] = first
    masks = np.arange(size, dtype=np.int64)
    pop = np.bitwise_count(masks) if hasattr(np, "bitwise_count") else _popcount(masks)
    order = np.argsort(pop, kind="stable")
    bounds = np.searchsorted(pop[order], np.arange(n + 2))
    for c in range(2, n + 1):
        layer = order[bounds[c] : bounds[c + 1]]
        for j in range(n):
            sel = layer[(layer >> j) & 1 == 1]
            prev = sel ^ (1 << j)
            # dp[prev, j] is inf (j not in prev), so no need to mask i == j.
            dp[:, sel, j] = (dp[:, prev, :] + step[:, j]).min(axis=-1)
    return dp


def _popcount(masks: np.ndarray) -> np.ndarray:
    """Bit counts for numpy without ``bitwise_count`` (< 2.0)."""
    pop = np.zeros_like(masks)
    x = masks.copy()
    while np.any(x):
        pop += x & 1
        x >>= 1
    return pop


def _submask_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All 3^n pairs (S, T) with T a submask of S: each target is outside S, in S \\ T, or in T."""
    s = np.zeros(1, dtype=np.int32)  # n <= MAX_TARGETS_MANY_ARMS: int32 halves the memory
    t = np.zeros(1, dtype=np.int32)
    for b in range(n):
        bit = 1 << b
        s = np.concatenate([s, s | bit, s | bit])
        t = np.concatenate([t, t, t | bit])
    return s, t


def _submasks(s: int, n: int) -> np.ndarray:
    """Every submask of ``s`` (including 0 and ``s``), for the backtracking step."""
    bits = [1 << b for b in range(n) if (s >> b) & 1]
    out = np.zeros(1, dtype=np.int64)
    for bit in bits:
        out = np.concatenate([out, out | bit])
    return out


def _path(dp_k: np.ndarray, step: np.ndarray, s: int) -> list[int]:
    """Backtrack arm k's optimal order over subset ``s`` from its Held-Karp table."""
    if s == 0:
        return []
    j = int(np.argmin(dp_k[s]))
    rev = [j]
    while s != 1 << j:
        s ^= 1 << j
        j = int(np.argmin(dp_k[s] + step[:, j]))
        rev.append(j)
    return rev[::-1]


def relaxed_bound(inst: Instance) -> tuple[float, list[list[int]]]:
    """Exact min-max open multi-TSP optimum ignoring collisions, and one set of routes for it.

    Returns ``(value, routes)`` where ``routes[k]`` is arm k's target order. Raises ValueError
    when the instance exceeds the size limits of this module.
    """
    m, n = inst.n_arms, inst.n_targets
    _check_size(n, m)
    full = (1 << n) - 1
    first, step = _times(inst)
    dp = _held_karp(first, step)
    best = dp.min(axis=-1)
    best[:, 0] = 0.0

    # g[k] for the middle arms 1..m-2 over every S; arm m-1 is handled by the backtrack below.
    g = [best[0]]
    if m >= 3:
        ps, pt = _submask_pairs(n)
        rest = ps ^ pt
        for k in range(1, m - 1):
            vals = np.maximum(g[-1][rest], best[k][pt])
            gk = np.full(full + 1, np.inf)
            np.minimum.at(gk, ps, vals)
            g.append(gk)

    subsets = [0] * m
    s = full
    value = float(best[0][full])
    for k in range(m - 1, 0, -1):
        sub = _submasks(s, n)
        vals = np.maximum(g[k - 1][s ^ sub], best[k][sub])
        i = int(np.argmin(vals))
        if k == m - 1:
            value = float(vals[i])
        subsets[k] = int(sub[i])
        s ^= subsets[k]
    subsets[0] = s
    routes = [_path(dp[k], step, subsets[k]) for k in range(m)]
    return value, routes


class RelaxedBoundSolver:
    """Lower-bound "method": its plans ignore the collision rule, so they are not valid plans."""

    name = "relaxed_bound"
    valid_plans = False

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        """One plan per instance with the bound as makespan; ``seed`` is unused (exact)."""
        plans = []
        for inst in instances:
            t0 = time.perf_counter()
            value, routes = relaxed_bound(inst)
            plan = back_to_back(inst, routes)
            plan.makespan, plan.solve_time_s = value, time.perf_counter() - t0
            plans.append(plan)
        return plans
