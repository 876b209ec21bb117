"""B episodes of one scenario on one batched HarvestSim, each restartable on its own.

The batched environments (:mod:`marl_harvest.envs.torchrl_env`, :mod:`marl_harvest.envs.vector`)
share this: they restart finished sub-environments while the others go on, which the simulator
does not do by itself (it resets all rows at once). A restart builds a small simulator for the
restarted rows and copies its rows into the big one; no rule is re-implemented here.

Instances: sub-environment ``i`` either replays a fixed instance (``instances=``) or draws a
new one at each restart from the scenario's generator with this object's numpy Generator
(seeded by ``seed``: deterministic). The unit-cube generator is drawn for all restarted rows in
one call; other generators one instance at a time.

The simulator's decision log has one column per batched step for all rows; restarts would
make it grow without end, so every ``max_steps`` steps each row's entries are moved to the
front (their order kept): ``sim.plans()`` stays the plan of each row's current episode.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from marl_harvest.envs.base import check_env_args, check_seed, is_integer
from marl_harvest.errors import HarvestError
from marl_harvest.generators.uniform import UniformBoxGenerator
from marl_harvest.inputs import MAX_INSTANCES, MAX_POINTS
from marl_harvest.problem import Instance
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.sim.backend import get_ops


def check_batch(batch: Any) -> int:
    """``batch`` as an int in ``1..MAX_INSTANCES`` (instances of one call); anything else
    (a bool, a float, a string) is refused."""
    if not is_integer(batch) or not 1 <= int(batch) <= MAX_INSTANCES:
        raise HarvestError(
            f"batch size must be an integer in 1..{MAX_INSTANCES}, got {batch!r:.60}"
        )
    return int(batch)


class BatchedEpisodes:
    """``batch`` episodes of ``scenario`` held in one :class:`HarvestSim` (``self.sim``)."""

    def __init__(
        self,
        scenario: Scenario | str | os.PathLike | None,
        batch: int,
        seed: int | None = None,
        instances: Sequence[Instance] | None = None,
        backend: str = "torch",
        dtype: Any = None,
        device: str | torch.device = "cpu",
    ) -> None:
        self.scenario, _ = check_env_args(scenario, backend=None)
        self.B = check_batch(batch)
        self.n, self.m = self.scenario.targets, self.scenario.arms
        if self.B * self.n > MAX_POINTS:
            raise HarvestError(
                f"{self.B} sub-environments of {self.n} targets: more than {MAX_POINTS} targets "
                "in all, the limit of one call"
            )
        try:  # the simulator's own check of its backend, before anything is built
            get_ops(backend, dtype, device)
        except (ValueError, TypeError, RuntimeError) as e:
            raise HarvestError(f"backend {backend!r:.40}: {e}") from None
        self._kw = {"backend": backend, "dtype": dtype, "device": device}
        self.fixed = None if instances is None else self.check_instances(instances)
        self.seed(seed)
        self.sim = self._fresh(np.arange(self.B))
        self.seed(seed)  # the first reset draws the stream's first instances, as after seed()

    def seed(self, seed: int | None) -> None:
        """Restart the instance stream (None: from fresh OS entropy)."""
        self._rng = np.random.default_rng(check_seed(seed))

    def check_instances(self, instances: Sequence[Instance], count: int | None = None) -> list:
        """``instances`` as a list of ``count`` (default B) instances of this env's shape."""
        count = self.B if count is None else count
        if not isinstance(instances, Sequence) or isinstance(instances, str | bytes):
            raise HarvestError(
                f"instances must be a list of Instance, got {type(instances).__name__}"
            )
        instances = list(instances)
        if len(instances) != count:
            raise HarvestError(f"{len(instances)} instances given, expected {count}")
        for i, inst in enumerate(instances):
            if not isinstance(inst, Instance):
                raise HarvestError(f"instance {i} is a {type(inst).__name__}, not an Instance")
            if (inst.n_arms, inst.n_targets) != (self.m, self.n):
                raise HarvestError(
                    f"instance {i} has {inst.n_arms} arms and {inst.n_targets} targets; this "
                    f"environment was built for {self.m} arms and {self.n} targets"
                )
        return instances

    def _fresh(self, idx: np.ndarray, instances: Sequence[Instance] | None = None) -> HarvestSim:
        """A simulator for the rows ``idx``: given instances, the fixed ones, or new draws."""
        if instances is None and self.fixed is not None:
            instances = [self.fixed[i] for i in idx]
        if instances is not None:
            return HarvestSim.from_instances(instances, **self._kw)
        k, sc, gen = len(idx), self.scenario, self.scenario.generator
        if type(gen) is UniformBoxGenerator:  # one draw for all rows
            targets = self._rng.uniform(gen.low, gen.high, size=(k, self.n, 3))
        else:
            targets = np.stack([gen.sample(self._rng, self.n).targets for _ in range(k)])
        return HarvestSim(
            targets=targets,
            homes=np.tile(sc.homes, (k, 1, 1)),
            velocity=np.full(k, sc.velocity),
            grasp_time=np.full(k, sc.grasp_time),
            margin=np.full(k, sc.margin),
            **self._kw,
        )

    def reset_rows(
        self, rows: np.ndarray, instances: Sequence[Instance] | None = None
    ) -> HarvestSim | None:
        """Start new episodes in the rows where ``rows`` (B,) bool is True; the others go on.

        ``instances``: one per restarted row, instead of the fixed or drawn ones. Returns the
        simulator of the restarted rows alone (``self.sim`` itself when all restarted; None when
        none did), whose views are those rows' first observations.
        """
        idx = np.flatnonzero(rows)
        if instances is not None:
            instances = self.check_instances(instances, len(idx))
        if len(idx) == 0:
            return None
        fresh = self._fresh(idx, instances)
        if len(idx) == self.B:
            self.sim = fresh
            return fresh
        self.sim.replace_rows(idx, fresh)
        return fresh

    def compact_log(self) -> None:
        """Move each row's logged decisions to the front once the log is ``2 * max_steps`` long.

        A row holds at most ``max_steps`` entries (one episode); their order is kept.
        """
        sim = self.sim
        if sim.t < 2 * sim.max_steps:
            return
        keep = sim.max_steps
        if sim.backend == "torch":
            order = torch.sort((sim.log_arm < 0).to(torch.int8), dim=1, stable=True).indices
            cols = order[:, :keep]

            def take(x: Any) -> Any:
                return torch.gather(x, 1, cols)

        else:
            cols = np.argsort(sim.log_arm < 0, axis=1, kind="stable")[:, :keep]

            def take(x: Any) -> Any:
                return np.take_along_axis(x, cols, 1)

        sim.log_arm, sim.log_action, sim.log_time, sim.log_z = (
            take(sim.log_arm),
            take(sim.log_action),
            take(sim.log_time),
            take(sim.log_z),
        )
        sim.t = keep
