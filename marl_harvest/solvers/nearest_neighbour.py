"""``nearest_neighbour``: the arm idle earliest takes its nearest legal target, else WAITs."""

from __future__ import annotations

from typing import cast

import torch

from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.base import BatchedRuleSolver, target_or_wait


class NearestNeighbourSolver(BatchedRuleSolver):
    name = "nearest_neighbour"

    def decide(self, sim: HarvestSim, gen: torch.Generator) -> torch.Tensor:
        legal = cast(torch.Tensor, sim.action_mask())[:, : sim.n]  # a torch-backend sim
        p = cast(torch.Tensor, sim.actor_position())
        dist = torch.linalg.vector_norm(cast(torch.Tensor, sim.targets) - p[:, None, :], dim=-1)
        dist = torch.where(legal, dist, torch.inf)
        return target_or_wait(sim, dist.argmin(1), legal.any(1))
