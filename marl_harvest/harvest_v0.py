"""PettingZoo entry point: ``env()``, ``raw_env`` and ``parallel_env()`` of harvest_v0."""

from __future__ import annotations

from typing import Any

from marl_harvest.envs import aec as _aec
from marl_harvest.envs.aec import env, raw_env
from marl_harvest.envs.parallel import HarvestParallelEnv

__doc__ = _aec.__doc__


def parallel_env(**kwargs: Any) -> HarvestParallelEnv:
    """The parallel view of the same environment (see :mod:`marl_harvest.envs.parallel`)."""
    return HarvestParallelEnv(**kwargs)


__all__ = ["env", "parallel_env", "raw_env"]
