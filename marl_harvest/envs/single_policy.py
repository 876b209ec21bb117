"""``marl_harvest/Harvest-v0``: the thesis's single-policy formulation as a Gymnasium env.

One central policy sees the global state and, at each decision, chooses an
(arm, target) pair among the idle arms that have not yet decided at this instant,
or WAIT. Action ``k * n + j`` starts arm k on target j; action ``m * n`` is WAIT:
every idle arm that has not decided waits until the next moment an action ends
(legal when some arm is busy, or when no pair is legal). Letting the policy pick
the arm reaches the same plans as the arm-index order (see
:mod:`marl_harvest.sim.simulator`).

Observation: dict with ``observation`` = the state vector of
:meth:`HarvestSim.state` and ``action_mask`` (m * n + 1,) int8, 1 = legal; also
``action_masks()`` for libraries that ask for it. Reward: minus the growth of the
makespan, so the return is ``-makespan``; ``info["plan"]`` holds the plan at
the end. Arguments as for harvest_v0 (``scenario``, ``render_mode="ansi"``,
``max_cycles``, ``backend``, ``physics``), plus ``illegal_action``: ``"raise"`` (default)
raises :class:`~marl_harvest.problem.HarvestError` (a ValueError) saying why; ``"noop"``
leaves the state as it is instead (reward 0, the step counts towards ``max_cycles``,
``info["illegal_action"]`` says why), for learners that do not use the mask and for
Gymnasium's ``check_env``, which steps unmasked random actions. An action that is not an
integer (``"3"``, ``True``, ``1.9``, NaN) is refused in both modes, as in every env
(:func:`marl_harvest.envs.base.check_action`); so are bad arguments, seeds and
``reset(options=...)`` (``{"instance": Instance}``), as in harvest_v0.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from marl_harvest.backends import make_episode
from marl_harvest.envs.base import (
    check_action,
    check_env_args,
    check_options,
    check_seed,
    episode_options,
    is_integer,
)
from marl_harvest.envs.views import EpisodeViews
from marl_harvest.errors import HarvestError
from marl_harvest.scenario import Scenario
from marl_harvest.sim import state_dim


class HarvestSingleEnv(EpisodeViews, gym.Env):
    metadata = {"render_modes": ["ansi", "rgb_array"]}

    def __init__(
        self,
        scenario: Scenario | str | os.PathLike | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        illegal_action: str = "raise",
        backend: str = "analytic",
        physics: Any = None,
    ) -> None:
        self.scenario, self.max_cycles = check_env_args(
            scenario,
            max_cycles=max_cycles,
            render_mode=render_mode,
            render_modes=self.metadata["render_modes"],
            backend=backend,
            physics=physics,
            choices={"illegal_action": (illegal_action, ("raise", "noop"))},
        )
        self.illegal_action = illegal_action
        self.render_mode = render_mode
        self.n, self.m = self.scenario.targets, self.scenario.arms
        self.wait_action = self.n * self.m
        self._options = episode_options(self.n, self.m)
        self._hint = (
            f"send k * {self.n} + j to start arm k on target j, or WAIT = {self.wait_action}"
        )
        self.action_space = spaces.Discrete(self.n * self.m + 1)
        self.observation_space = spaces.Dict(
            {
                "observation": spaces.Box(
                    -np.inf, np.inf, (state_dim(self.n, self.m),), np.float32
                ),
                "action_mask": spaces.Box(0, 1, (self.n * self.m + 1,), np.int8),
            }
        )
        self._episode = make_episode(self.scenario, backend, physics)

    def action_masks(self) -> np.ndarray:
        """(m * n + 1,) bool: legal pairs, then WAIT."""
        sim = self._episode.sim
        return sim.ops.numpy(sim.pair_mask()[0])

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self._episode.state(),
            "action_mask": self.action_masks().astype(np.int8),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict, dict]:
        seed, opts = check_seed(seed), check_options(options, self._options)
        super().reset(seed=seed)
        self._episode.reset(seed, opts.get("instance"), outcome_seed=opts.get("outcome_seed"))
        self.num_steps = 0
        return self._obs(), {"makespan": 0.0}

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        ep = self._episode
        try:
            a = check_action(action, self.wait_action + 1, "single policy", self._hint)
        except HarvestError:
            if self.illegal_action == "raise" or not is_integer(action):
                raise
            a = int(action)  # an integer out of range: a no-op, as an illegal one
        mask = self.action_masks()
        if not (0 <= a <= self.wait_action) or not mask[a]:
            if 0 <= a < self.wait_action:
                why = ep.sim.explain(0, a // self.n, a % self.n).removeprefix("instance 0: ")
            elif a == self.wait_action:
                why = "WAIT is illegal: no arm is busy and some idle arm has a legal target"
            else:
                why = f"action {a} is out of range 0..{self.wait_action}"
            msg = f"single policy: action {a}: {why}"
            if self.illegal_action == "raise":
                raise HarvestError(msg)
            self.num_steps += 1
            truncated = self.max_cycles is not None and self.num_steps >= self.max_cycles
            return self._obs(), 0.0, False, truncated, {"illegal_action": msg}
        reward = ep.step_pair(a)
        self.num_steps += 1
        terminated, truncated, info = ep.outcome(self.num_steps, self.max_cycles)
        if self.render_mode == "ansi":
            print(self.render())
        return self._obs(), reward, terminated, truncated, info

    def close(self) -> None:
        self._episode.close()
