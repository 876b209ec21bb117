"""``divide``: split the targets evenly by height into m bands; each arm picks its band upwards.

The bottom arm gets the lowest band. Ties in height keep the targets' index order. The
routes run through :func:`execute_routes`, so an arm waits while its next apple is blocked.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from marl_harvest.problem import Instance, Plan
from marl_harvest.solvers.base import solve_by_shape
from marl_harvest.solvers.routes import Routes, execute_routes


def divide_routes(inst: Instance) -> Routes:
    order = np.argsort(inst.targets[:, 2], kind="stable")
    return [band.tolist() for band in np.array_split(order, inst.n_arms)]


class DivideSolver:
    name = "divide"
    batched = True

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        def batch(group: Sequence[Instance]) -> list[Plan]:
            return execute_routes(group, [divide_routes(i) for i in group])[0]

        return solve_by_shape(instances, batch)
