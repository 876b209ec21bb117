"""What every target generator returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from marl_harvest.errors import HarvestError


class GenerationError(HarvestError, RuntimeError):
    """A generator could not draw what was asked (its rejection sampling gave up)."""


@dataclass(frozen=True)
class TargetSample:
    """Targets (n, 3); for trees also the skeleton segments (S, 2, 3) and the drawn parameters."""

    targets: np.ndarray
    skeleton: np.ndarray | None = None
    #: -1 for a trunk segment, else the branch index (S,), when there is a skeleton.
    segment_branch: np.ndarray | None = None
    #: The random draws behind the sample, by name (for tests and for drawing).
    params: dict[str, np.ndarray] = field(default_factory=dict)


class TargetGenerator(Protocol):
    """A seeded generator: all randomness comes from the ``rng`` passed in."""

    def sample(self, rng: np.random.Generator, n: int) -> TargetSample: ...
