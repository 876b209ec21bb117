"""Drive a HarvestSim to the end with a batched decision rule."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from marl_harvest.problem import Plan
from marl_harvest.sim.simulator import HarvestSim

#: A decision rule: given the simulator, return one action per instance (B,) for its actor.
Policy = Callable[[HarvestSim], torch.Tensor]


def rollout(sim: HarvestSim, policy: Policy, max_steps: int | None = None) -> torch.Tensor:
    """Step ``sim`` with ``policy`` until every instance is done; return the total reward (B,)."""
    limit = max_steps if max_steps is not None else 4 * (sim.n + 1) * sim.m + 16
    total = torch.zeros(sim.B, dtype=sim.dtype, device=sim.device)
    for _ in range(limit):
        if bool(sim.done.all()):
            break
        total += sim.step(policy(sim))
    else:
        if not bool(sim.done.all()):
            raise RuntimeError(f"rollout did not finish within {limit} decisions")
    return total


def follow_plans(sim: HarvestSim, plans: Sequence[Plan]) -> torch.Tensor:
    """Replay plans' picks in order: an arm takes its next pick once its start time has come.

    Returns the total reward. For a plan made by the SPEC decision process (any valid plan
    whose starts fall on decision instants) this reproduces its start times exactly.
    """
    B, m, n = sim.B, sim.m, sim.n
    route = torch.full((B, m, n + 1), n, dtype=torch.long)
    start = torch.full((B, m, n + 1), float("inf"), dtype=sim.dtype)
    for b, plan in enumerate(plans):
        for k, r in enumerate(plan.routes):
            for i, p in enumerate(r):
                route[b, k, i] = p.target
                start[b, k, i] = p.start
    ptr = torch.zeros(B, m, dtype=torch.long)
    ar = torch.arange(B)

    def policy(s: HarvestSim) -> torch.Tensor:
        k = s.actor
        i = ptr[ar, k]
        nxt, t0 = route[ar, k, i], start[ar, k, i]
        due = t0 <= s.now + 1e-9 * torch.clamp(s.now.abs(), min=1.0)
        take = due & s.action_mask()[ar, nxt] & (nxt < n)
        ptr[ar, k] += take.long()
        return torch.where(take, nxt, n)

    return rollout(sim, policy)
