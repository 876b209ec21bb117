"""Drive a HarvestSim to the end with a batched decision rule."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Plan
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


class OpenLoop:
    """Executes plans open-loop under the outcome model (docs/rules.md §8), one plan per row.

    Each arm works through its route in order and retries a failed grasp at once. Durations
    differ from the plan's, so its start times cannot be kept; what is kept is the plan's
    *order* wherever it matters for the collision rule: an action waits (WAIT) until every
    action of another arm that it conflicts with (zones within ``margin``) and that ended before
    it began in the plan has been completed, its retries included. This is the action-dependency
    graph of robust multi-agent path execution (Hönig et al., 2019). The plan's order of
    conflicting actions is acyclic, and an action whose predecessors are all done is legal under
    the rule, so the execution never collides and never deadlocks. Without outcomes it plays
    the plan's routes, with waits where the plan had idle time.

    Plans with yields (margin > 0 stalls) are refused: their slides are not part of a route.
    """

    def __init__(self, sim: HarvestSim, instances: Sequence[Instance], plans: Sequence[Plan]):
        from marl_harvest.problem import arm_actions

        B, m, n = sim.B, sim.m, sim.n
        self.route = np.full((B, m, n + 1), n, dtype=np.int64)
        self.length = np.zeros((B, m), dtype=np.int64)
        # need[b, k, i, c]: how many of arm c's actions must be complete before (k, i) starts.
        self.need = np.zeros((B, m, n + 1, m), dtype=np.int64)
        for b, (inst, plan) in enumerate(zip(instances, plans, strict=True)):
            if any(plan.yields_of(k) for k in range(m)):
                raise HarvestError(
                    f"instance {b}: the plan has yields; open-loop execution follows routes only"
                )
            acts = [arm_actions(inst, k, plan.routes[k]) for k in range(m)]
            for k in range(m):
                self.length[b, k] = len(acts[k])
                for i, (s0, _, p, q, j) in enumerate(acts[k]):
                    self.route[b, k, i] = j
                    lo, hi = min(p[2], q[2]), max(p[2], q[2])
                    for c in range(m):
                        if c == k:
                            continue
                        for i2, (_, e2, p2, q2, _) in enumerate(acts[c]):
                            lo2, hi2 = min(p2[2], q2[2]), max(p2[2], q2[2])
                            conflict = max(lo - hi2, lo2 - hi) <= inst.margin
                            if conflict and e2 <= s0 + 1e-9 * (1.0 + abs(s0)):
                                self.need[b, k, i, c] = i2 + 1
        self.next = np.zeros((B, m), dtype=np.int64)  # route entries started, per arm
        self._ar = np.arange(B)

    def _complete(self, s: HarvestSim) -> np.ndarray:
        """(B, m): route actions each arm has completed (a failed grasp is not complete)."""
        busy = s.ops.numpy(s.zones()[0])
        missed = s.ops.numpy(s.miss) != 0
        return self.next - (busy | missed).astype(np.int64) * (self.next > 0)

    def action(self, s: HarvestSim) -> Array:
        """The actor's action (B,): retry a failed grasp, else the next pick of its route once
        the picks it waits for are complete, else WAIT (``n``)."""
        n, ar, np_ = s.n, self._ar, s.ops.numpy
        k = np_(s.actor)
        mask = np_(s.action_mask())
        done = np_(s.done)
        current = np_(s.current)[ar, k]
        retry = np_(s.miss)[ar, k] == 2  # kernel.MISSED
        i = self.next[ar, k]
        nxt = self.route[ar, k, i]
        ready = (self._complete(s) >= self.need[ar, k, i]).all(1) & (i < self.length[ar, k])
        act = np.where(retry, current, np.where(ready, nxt, n))
        ok = mask[ar, act] | done
        if not ok.all():
            b = int(np.flatnonzero(~ok)[0])
            why = s.explain(b, int(k[b]), int(act[b]))
            raise HarvestError(f"open-loop execution is stuck: {why}")
        self.next[ar, k] += (~retry & ready & ~done).astype(np.int64)
        return s.ops.asarray(act, s.ops.long)


def execute_open_loop(
    sim: HarvestSim, instances: Sequence[Instance], plans: Sequence[Plan]
) -> Array:
    """Play ``plans`` open-loop on ``sim`` (:class:`OpenLoop`); returns the total reward."""
    return rollout(sim, OpenLoop(sim, instances, plans).action)
