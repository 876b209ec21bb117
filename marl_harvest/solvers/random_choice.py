"""``random``: the idle arm picks uniformly among its legal targets (the thesis's lower bound)."""

from __future__ import annotations

from typing import cast

import torch

from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.base import BatchedRuleSolver, target_or_wait


class RandomSolver(BatchedRuleSolver):
    name = "random"

    def decide(self, sim: HarvestSim, gen: torch.Generator) -> torch.Tensor:
        legal = cast(torch.Tensor, sim.action_mask())[:, : sim.n]  # a torch-backend sim
        has = legal.any(1)
        weights = torch.where(has[:, None], legal, True).to(torch.float64)
        choice = torch.multinomial(weights, 1, generator=gen).squeeze(1)
        return target_or_wait(sim, choice, has)
