"""What the three environment APIs (AEC, parallel, Gymnasium) show of their episode alike."""

from __future__ import annotations

import numpy as np

from marl_harvest.backends.analytic import Episode
from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim


class EpisodeViews:
    """What the three environment APIs show of their :class:`Episode` the same way."""

    _episode: Episode
    render_mode: str | None

    def state(self) -> np.ndarray:
        """The global state (for a centralised critic)."""
        return self._episode.state()

    def plan(self) -> Plan:
        """The plan of the episode so far (complete once it has ended)."""
        return self._episode.plan()

    def render(self) -> str | np.ndarray | None:
        """``ansi``: a status line; ``rgb_array``: an image (PyBullet's camera, or a drawing)."""
        if self.render_mode is None:
            return None
        if self.render_mode == "rgb_array":
            return self._episode.rgb()
        return self._episode.status_line()

    def close(self) -> None:
        self._episode.close()

    @property
    def instance(self) -> Instance | None:
        """The instance being played."""
        return self._episode.instance

    @property
    def simulator(self) -> HarvestSim | None:
        """The underlying batch-of-one HarvestSim (read it, do not step it)."""
        return self._episode.sim

    @property
    def episode(self) -> Episode:
        """The backend's episode being played: an analytic :class:`Episode` or, with
        ``backend="pybullet"``, a :class:`~marl_harvest.backends.pybullet.PhysicsEpisode` (its
        moves as the physics measured them). Read it, do not step it."""
        return self._episode
