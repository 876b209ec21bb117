"""Execute fixed per-arm routes through the simulator, waiting where the rule demands.

Methods that plan routes without knowing the collision rule (divide, OR-Tools, the local
search's neighbours) get their start times here: each arm starts its next target as soon as
that is legal and WAITs while it is not. Fixed routes can get stuck: an arm must move (no
other arm is busy or able to) but its next target lies beyond another arm on the rail. Then
the route is *repaired*: of the targets the arm can reach now, it takes the one that is
cheapest to insert before its next target (usually another arm's blocked apple), which is
removed from its old route. Every returned plan is therefore valid, and complete unless
the instance stalls in a way no yield breaks (docs/rules.md §5; only for an instance built
around the checks): ``complete`` says which are.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim, rollout

Routes = list[list[int]]  # per arm, target indices in visiting order


def execute_routes(
    instances: Sequence[Instance], routes: Sequence[Routes]
) -> tuple[list[Plan], np.ndarray, np.ndarray]:
    """Plans (with start times) for the given routes, the number of repairs per instance, and
    whether each plan is complete (False: a target was stranded).

    All instances must have the same shape; they run as one batch. ``solve_time_s`` of the
    plans is the batch's execution time divided by its size.
    """
    t0 = time.perf_counter()
    sim = HarvestSim.from_instances(instances, backend="numpy")
    B, m, n = sim.B, sim.m, sim.n
    table = np.full((B, m, n + 1), n, dtype=np.int64)  # n pads the end of each route
    for b, rs in enumerate(routes):
        if len(rs) != m:
            raise ValueError(f"instance {b}: {len(rs)} routes for {m} arms")
        for k, r in enumerate(rs):
            table[b, k, : len(r)] = r
    ptr = np.zeros((B, m), dtype=np.int64)
    repairs = np.zeros(B, dtype=np.int64)
    ar = np.arange(B)

    def decide(s: HarvestSim) -> np.ndarray:
        k = s.actor
        mask = s.action_mask()
        nxt = table[ar, k, ptr[ar, k]]
        take = (nxt < n) & mask[ar, np.minimum(nxt, n)]
        action = np.where(take, nxt, n)
        stuck = ~take & ~mask[:, n] & ~s.done
        for b in np.flatnonzero(stuck):
            action[b] = _repair(s, table, ptr, int(b), int(k[b]))
            repairs[b] += 1
            take[b] = True
        ptr[ar, k] += take
        return action

    rollout(sim, decide)
    dt = (time.perf_counter() - t0) / B
    return sim.plans(dt), repairs, ~np.asarray(sim.truncated)


def _repair(sim: HarvestSim, table: np.ndarray, ptr: np.ndarray, b: int, k: int) -> int:
    """Put the cheapest-to-insert target that arm k can reach now at the head of its route."""
    n = sim.n
    legal = np.flatnonzero(sim.action_mask()[b, :n])
    p = sim.pos[b, k]
    head = table[b, k, ptr[b, k]]
    tg = sim.targets[b]
    cost = np.linalg.norm(tg[legal] - p, axis=1)
    if head < n:
        cost += np.linalg.norm(tg[legal] - tg[head], axis=1) - np.linalg.norm(tg[head] - p)
    j = int(legal[np.argmin(cost)])
    owner = np.argwhere(table[b] == j)  # its current owner and position, if it has one
    if len(owner):
        c, i = owner[0]
        row = table[b, c]
        table[b, c] = np.concatenate([row[:i], row[i + 1 :], [n]])
    row = table[b, k]
    at = ptr[b, k]
    table[b, k] = np.concatenate([row[:at], [j], row[at:-1]])
    return j
