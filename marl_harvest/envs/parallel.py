"""harvest_v0 as a PettingZoo ParallelEnv, for algorithms that only speak the parallel API.

Every live arm sends an action each step, but one step is one decision of the AEC
environment: the arm whose turn it is (the idle arm with the earliest clock, ties
by index) sends a target or WAIT; every other arm must send WAIT, and its
``action_mask`` says so (only WAIT is 1). Because arms that become idle at the same
instant decide one after another (docs/rules.md §5), the lower-index arm's choice is
already in the masks of the next step. Observations, state, rewards, endings and the
checks of actions and seeds are those of :mod:`marl_harvest.envs.aec`; an action for an
agent that is not live is refused too.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from marl_harvest.envs.base import HarvestEnvBase
from marl_harvest.errors import HarvestError
from marl_harvest.scenario import Scenario


class HarvestParallelEnv(HarvestEnvBase, ParallelEnv):
    metadata = {"name": "harvest_v0", "render_modes": ["ansi", "rgb_array"]}

    def __init__(
        self,
        scenario: Scenario | str | os.PathLike | None = None,
        render_mode: str | None = None,
        max_cycles: int | None = None,
        info_plan: bool = False,
        backend: str = "analytic",
        physics: Any = None,
        safety_mask: bool = True,
    ) -> None:
        self._setup(scenario, render_mode, max_cycles, info_plan, backend, physics, safety_mask)
        self.agents: list[str] = []

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        ep = self._episode
        obs, actor, wait_only = ep.obs, ep.actor, self._wait_only
        return {
            a: {
                "observation": obs[k].copy(),
                "action_mask": self._mask(k) if k == actor else wait_only.copy(),
            }
            for k, a in enumerate(self.possible_agents)
            if a in self.agents
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict, dict]:
        self._reset_episode(seed, options)
        self.agents = self.possible_agents[:]
        self.num_steps = 0
        return self._observations(), {a: {"makespan": 0.0} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        agents = self.agents
        if not agents:
            self._need_reset("step()")
            raise HarvestError("the episode is over: call reset() before step()")
        if not isinstance(actions, Mapping):
            raise HarvestError(
                f"actions must be a dict of agent -> action, got {type(actions).__name__}"
            )
        ep = self._episode
        actor, n = ep.actor, self._n
        for k, a in enumerate(agents):  # every arm is live until the episode ends
            if a not in actions:
                raise HarvestError(f"arm {k} ({a}): no action given; every live arm must act")
            act = self._action(k, actions[a])
            if k != actor and act != n:
                raise HarvestError(
                    f"arm {k} ({a}): action {act} is illegal: it is arm {actor}'s turn, "
                    f"every other arm must send WAIT ({n})"
                )
            if k == actor:
                chosen = act
        if len(actions) != len(agents):
            extra = sorted(str(a) for a in actions if a not in self._index)
            raise HarvestError(f"actions for agents that are not live: {', '.join(extra)}")
        r = self._apply(actor, chosen)
        self.num_steps += 1
        term, truncate, info = ep.outcome(self.num_steps, self.max_cycles, self.info_plan)
        obs = self._observations()
        rewards = dict.fromkeys(agents, r)
        terminations = dict.fromkeys(agents, term)
        truncations = dict.fromkeys(agents, truncate)
        infos = {a: dict(info) for a in agents}
        if term or truncate:
            self.agents = []
        if self.render_mode == "ansi":
            print(self.render())
        return obs, rewards, terminations, truncations, infos
