"""``random``: the idle arm picks uniformly among its legal targets (the thesis's lower bound)."""

from __future__ import annotations

import torch

from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.base import BatchedRuleSolver, target_or_wait


class RandomSolver(BatchedRuleSolver):
    name = "random"

    def decide(self, sim: HarvestSim, gen: torch.Generator) -> torch.Tensor:
        legal = sim.action_mask()[:, : sim.n]
        has = legal.any(1)
        weights = torch.where(has[:, None], legal, True).to(torch.float64)
        choice = torch.multinomial(weights, 1, generator=gen).squeeze(1)
        return target_or_wait(sim, choice, has)
