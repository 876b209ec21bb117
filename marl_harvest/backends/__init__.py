"""Backends: what keeps an episode's time.

* ``analytic`` (:mod:`~marl_harvest.backends.analytic`): the duration model of
  ``docs/rules.md`` section 3, exactly as the simulator computes it;
* ``pybullet`` (:mod:`~marl_harvest.backends.pybullet`): moves are executed by the PyBullet
  world, which measures their ends and rejects the ones that collide.

Both play the same decision process; :mod:`~marl_harvest.backends.control` drives either with
a method acting one decision at a time. :data:`BACKENDS` is the one list of names: the command
line's ``choices=``, the environments and the logs all read it.
"""

from __future__ import annotations

from marl_harvest.backends.analytic import Episode
from marl_harvest.errors import HarvestError
from marl_harvest.scenario import Scenario

#: The backend names, in the order the command line lists them.
BACKENDS = ("analytic", "pybullet")


def check_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise HarvestError(f"backend {backend!r} is not one of {', '.join(BACKENDS)}")
    return backend


def make_episode(
    scenario: Scenario,
    backend: str = "analytic",
    physics: object | None = None,
    safety_mask: bool = True,
) -> Episode:
    """The episode of the chosen backend: analytic (the duration model) or PyBullet."""
    check_backend(backend)
    if backend == "analytic":
        if physics is not None or not safety_mask:
            raise HarvestError("physics= and safety_mask= only apply to backend='pybullet'")
        return Episode(scenario)
    from marl_harvest.backends.pybullet import PhysicsEpisode

    return PhysicsEpisode(scenario, physics, safety_mask)


__all__ = ["BACKENDS", "Episode", "check_backend", "make_episode"]
