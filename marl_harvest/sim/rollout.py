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


class PlanTeacher:
    """Follows plans' picks, one plan per row of ``sim``: an arm takes its next pick once its
    start time has come, and waits until then (docs/rules.md §5: WAIT in a stall is the
    plan's yield). For a plan made by the decision process (any valid plan whose starts fall on
    decision instants) this reproduces its start times exactly.

    A row whose plan cannot be followed (its next pick is due but illegal, or it must pick
    while its plan says wait) is marked in ``off`` and continues on its first legal action, so
    the batch still finishes; its decisions are not the plan's (imitation leaves it out)."""

    def __init__(self, sim: HarvestSim, plans: Sequence[Plan]) -> None:
        B, m, n, ops = sim.B, sim.m, sim.n, sim.ops
        route_np = np.full((B, m, n + 1), n, dtype=np.int64)
        start_np = np.full((B, m, n + 1), np.inf)
        for b, plan in enumerate(plans):
            for k, r in enumerate(plan.routes[:m]):
                for i, p in enumerate(r[:n]):
                    route_np[b, k, i] = p.target
                    start_np[b, k, i] = p.start
        self.n, self.m = n, m
        self.route, self.start = ops.asarray(route_np, ops.long), ops.asarray(start_np)
        self.ptr = ops.zeros((B, m), ops.long)
        self.off = ops.zeros((B,), bool)
        self._ar = ops.arange(B)
        self._arms = ops.asarray(np.broadcast_to(np.arange(m), (B, m)).copy(), ops.long)

    def _due(self, s: HarvestSim, k: Array) -> tuple[Array, Array]:
        """(next target, whether its start has come) of arm(s) ``k`` (B,) or (B, m)."""
        ar = self._ar if k.ndim == 1 else self._ar[:, None]
        i = self.ptr[ar, k]
        nxt, t0 = self.route[ar, k, i], self.start[ar, k, i]
        now = s.now if k.ndim == 1 else s.now[:, None]
        return nxt, (t0 <= now + 1e-9 * (abs(now) + 1.0)) & (nxt < self.n)

    def action(self, s: HarvestSim, mask: Array | None = None) -> Array:
        """The actor's action (B,): its next pick when due, else WAIT (``n``)."""
        n, ar, xp = self.n, self._ar, s.xp
        mask = s.action_mask() if mask is None else mask
        k = s.actor
        nxt, due = self._due(s, k)
        legal = mask[ar, xp.clip(nxt, 0, n)]
        take = due & legal
        act = xp.where(take, nxt, n)
        off = (due & ~legal) | (~take & ~mask[:, n])
        off = off & ~s.done
        self.off = self.off | off
        act = xp.where(off, s.ops.first_true(mask), act)
        self.ptr[ar, k] += s.ops.to_long(take & ~off)
        return act

    def pair(self, s: HarvestSim, mask: Array | None = None) -> Array:
        """The single policy's action (B,): the lowest idle, undecided arm whose next pick is
        due, on it (``k * n + j``); else WAIT (``m * n``). See ``HarvestSim.pair_mask``."""
        n, m, ar, xp, ops = self.n, self.m, self._ar, s.xp, s.ops
        mask = s.pair_mask() if mask is None else mask
        free = ~s.zones()[0] & ~s.waiting  # idle and undecided
        nxt, due = self._due(s, self._arms)
        due = due & free
        legal = ops.gather(mask, self._arms * n + xp.clip(nxt, 0, n - 1))
        go = due & legal
        any_go = go.any(1)
        k = ops.to_long(ops.first_true(go))
        act = xp.where(any_go, k * n + nxt[ar, k], m * n)
        off = ((due & ~legal).any(1) | (~any_go & ~mask[:, m * n])) & ~s.done
        self.off = self.off | off
        act = xp.where(off, ops.first_true(mask), act)
        self.ptr[ar, k] += ops.to_long(any_go & ~off)
        return act


def follow_plans(sim: HarvestSim, plans: Sequence[Plan]) -> Array:
    """Replay plans' picks in order (:class:`PlanTeacher`); returns the total reward."""
    return rollout(sim, PlanTeacher(sim, plans).action)
