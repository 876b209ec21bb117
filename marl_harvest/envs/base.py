"""What the AEC and parallel views of harvest_v0 share: construction, spaces and input checks.

Both views hold one :class:`marl_harvest.backends.analytic.Episode` (the batch-of-one simulator)
and differ only in how actions arrive and results leave. Every bad argument, seed or action
raises :class:`marl_harvest.problem.HarvestError` (a ``ValueError``, as illegal actions
always were) with one line that names what is wrong, and, for actions, the arm.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from gymnasium import spaces

from marl_harvest.backends import make_episode
from marl_harvest.envs.views import EpisodeViews
from marl_harvest.problem import HarvestError
from marl_harvest.scenario import Scenario, resolve_scenario
from marl_harvest.sim import observation_dim, state_dim


def observation_space_for(n: int, m: int) -> spaces.Dict:
    """One arm's observation space: the flat observation and the int8 action mask."""
    return spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (observation_dim(n, m),), np.float32),
            "action_mask": spaces.Box(0, 1, (n + 1,), np.int8),
        }
    )


def _is_int(x: Any) -> bool:
    """A Python or numpy integer (a 0-d integer array too), never a bool."""
    if isinstance(x, bool | np.bool_):
        return False
    if isinstance(x, int | np.integer):
        return True
    return isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype.kind in "iu"


def check_seed(seed: Any) -> int | None:
    """``seed`` as an int, or None; anything but a non-negative integer is refused."""
    if seed is None:
        return None
    if not _is_int(seed) or int(seed) < 0:
        raise HarvestError(f"seed must be a non-negative integer or None, got {seed!r}")
    return int(seed)


class HarvestEnvBase(EpisodeViews):
    """Constructor, spaces and checks of the AEC env and the parallel env."""

    metadata: dict[str, Any]

    def _setup(
        self,
        scenario: Scenario | str | os.PathLike | None,
        render_mode: str | None,
        max_cycles: int | None,
        info_plan: bool,
        backend: str,
        physics: Any,
        safety_mask: bool,
    ) -> None:
        modes = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in modes:
            raise HarvestError(f"render_mode {render_mode!r} not in {modes}")
        if max_cycles is not None and (not _is_int(max_cycles) or int(max_cycles) < 1):
            raise HarvestError(f"max_cycles must be a positive integer or None, got {max_cycles!r}")
        self.scenario = resolve_scenario(scenario)
        self.render_mode, self.info_plan = render_mode, info_plan
        self.max_cycles = None if max_cycles is None else int(max_cycles)
        n, m = self.scenario.targets, self.scenario.arms
        self.possible_agents = [f"arm_{k}" for k in range(m)]
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        self.state_space = spaces.Box(-np.inf, np.inf, (state_dim(n, m),), np.float32)
        # One space object per agent, so each can be seeded on its own.
        self.observation_spaces = {a: observation_space_for(n, m) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(n + 1) for a in self.possible_agents}
        self.backend = backend
        self._episode = make_episode(self.scenario, backend, physics, safety_mask)
        self._n = n
        self._zeros = np.zeros(n + 1, dtype=np.int8)
        self._wait_only = np.zeros(n + 1, dtype=np.int8)
        self._wait_only[n] = 1
        self._has_reset = False

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ shared steps

    def _reset_episode(self, seed: Any, options: dict[str, Any] | None) -> None:
        if options is not None and not isinstance(options, dict):
            raise HarvestError(f"options must be a dict or None, got {type(options).__name__}")
        self._episode.reset(check_seed(seed), (options or {}).get("instance"))
        self._has_reset = True

    def _need_reset(self, what: str) -> None:
        if not self._has_reset:
            raise HarvestError(f"reset() must be called before {what}")

    def _action(self, k: int, action: Any) -> int:
        """``action`` of arm k as an int, if it is an integer; the range is the simulator's."""
        if type(action) is int:  # the usual case first: bool is a subclass, not this type
            return action
        if _is_int(action):
            return int(action)
        n = self._n
        what = "None" if action is None else f"{action!r} ({type(action).__name__})"
        if isinstance(action, float) and math.isnan(action):
            what = "NaN"
        raise HarvestError(
            f"arm {k} ({self.possible_agents[k]}): action {what} is not an integer: "
            f"send a target index 0..{n - 1} or WAIT = {n}"
        )

    def _apply(self, k: int, a: int) -> float:
        """One decision of arm k (the actor) on the episode; illegal ones raise, named."""
        try:
            return self._episode.step(a)
        except HarvestError:
            raise
        except ValueError as e:  # the simulator's explanation, already naming arm and action
            raise HarvestError(str(e)) from None

    def _mask(self, k: int) -> np.ndarray:
        """(n + 1,) int8: arm k's legal targets and WAIT."""
        ep = self._episode
        out = np.empty(self._n + 1, dtype=np.int8)
        out[:-1] = ep.legal[k]
        out[-1] = ep.wait_ok[k]
        return out

    # ------------------------------------------------------------------ views, after reset

    def state(self) -> np.ndarray:
        """The global state (for a centralised critic)."""
        self._need_reset("state()")
        return self._episode.state()

    def render(self) -> str | np.ndarray | None:
        """``ansi``: a status line; ``rgb_array``: an image (PyBullet's camera, or a drawing)."""
        if self.render_mode is not None:
            self._need_reset("render()")
        return super().render()
