"""Planning methods behind one interface: ``get_solver(name).solve(instances, seed)``."""

from __future__ import annotations

from marl_harvest.problem import HarvestError
from marl_harvest.solvers.base import Solver
from marl_harvest.solvers.divide import DivideSolver
from marl_harvest.solvers.nearest_neighbour import NearestNeighbourSolver
from marl_harvest.solvers.random_choice import RandomSolver

SOLVERS: dict[str, type] = {
    "random": RandomSolver,
    "divide": DivideSolver,
    "nearest_neighbour": NearestNeighbourSolver,
}


def get_solver(name: str) -> Solver:
    if name not in SOLVERS:
        raise HarvestError(f"unknown method {name!r}; available: {sorted(SOLVERS)}")
    return SOLVERS[name]()


__all__ = ["SOLVERS", "Solver", "get_solver"]
