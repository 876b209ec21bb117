"""Targets uniform in an axis-aligned box (the default scenario's: the unit cube)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from marl_harvest.generators.base import TargetSample


@dataclass(frozen=True)
class UniformBoxGenerator:
    low: tuple[float, float, float] = (0.0, 0.0, 0.0)
    high: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def sample(self, rng: np.random.Generator, n: int) -> TargetSample:
        return TargetSample(targets=rng.uniform(self.low, self.high, size=(n, 3)))
