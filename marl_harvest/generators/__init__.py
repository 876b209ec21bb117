"""Seeded target generators: uniform in a box, and the thesis's tall-spindle apple tree."""

from marl_harvest.generators.apple_tree import AppleTreeGenerator
from marl_harvest.generators.base import GenerationError, TargetGenerator, TargetSample
from marl_harvest.generators.uniform import UniformBoxGenerator

__all__ = [
    "AppleTreeGenerator",
    "GenerationError",
    "TargetGenerator",
    "TargetSample",
    "UniformBoxGenerator",
]
