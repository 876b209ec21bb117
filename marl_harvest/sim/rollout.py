"""Drive a HarvestSim to the end with a batched decision rule."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from marl_harvest.problem import Plan
from marl_harvest.sim.backend import Array
from marl_harvest.sim.simulator import HarvestSim

#: A decision rule: given the simulator, return one action per instance (B,) for its actor.
Policy = Callable[[HarvestSim], Array]


def rollout(sim: HarvestSim, policy: Policy, max_steps: int | None = None) -> Array:
    """Step ``sim`` with ``policy`` until every instance is done; return the total reward (B,)."""
    limit = max_steps if max_steps is not None else sim.max_steps
    total = sim.ops.zeros((sim.B,))
    for _ in range(limit):
        if bool(sim.done.all()):
            break
        total += sim.step(policy(sim))
    else:
        if not bool(sim.done.all()):
            raise RuntimeError(f"rollout did not finish within {limit} decisions")
    return total


def follow_plans(sim: HarvestSim, plans: Sequence[Plan]) -> Array:
    """Replay plans' picks in order: an arm takes its next pick once its start time has come.

    Returns the total reward. For a plan made by the decision process of docs/rules.md §5
    (any valid plan whose starts fall on decision instants) this reproduces its start times exactly.
    """
    B, m, n, ops = sim.B, sim.m, sim.n, sim.ops
    route_np = np.full((B, m, n + 1), n, dtype=np.int64)
    start_np = np.full((B, m, n + 1), np.inf)
    for b, plan in enumerate(plans):
        for k, r in enumerate(plan.routes):
            for i, p in enumerate(r):
                route_np[b, k, i] = p.target
                start_np[b, k, i] = p.start
    route, start = ops.asarray(route_np, ops.long), ops.asarray(start_np)
    ptr = ops.zeros((B, m), ops.long)
    ar = ops.arange(B)

    def policy(s: HarvestSim) -> Array:
        k = s.actor
        i = ptr[ar, k]
        nxt, t0 = route[ar, k, i], start[ar, k, i]
        due = t0 <= s.now + 1e-9 * (abs(s.now) + 1.0)
        take = due & s.action_mask()[ar, nxt] & (nxt < n)
        ptr[ar, k] += ops.to_long(take)
        return s.xp.where(take, nxt, n)

    return rollout(sim, policy)
