"""harvest_v0 as a PettingZoo ParallelEnv, for algorithms that only speak the parallel API.

Every live arm sends an action each step, but one step is one decision of the AEC
environment: the arm whose turn it is (the idle arm with the earliest clock, ties
by index) sends a target or WAIT; every other arm must send WAIT, and its
``action_mask`` says so (only WAIT is 1). Because arms that become idle at the same
instant decide one after another (docs/rules.md §5), the lower-index arm's choice is
already in the masks of the next step. Observations, state, rewards and endings are
those of :mod:`marl_harvest.envs.aec`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from marl_harvest.envs.aec import AgentSpaces, setup_agents
from marl_harvest.envs.views import EpisodeViews
from marl_harvest.scenario import Scenario


class HarvestParallelEnv(AgentSpaces, EpisodeViews, ParallelEnv):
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
        n = setup_agents(
            self, scenario, render_mode, max_cycles, info_plan, backend, physics, safety_mask
        )
        self.agents: list[str] = []
        self._wait_only = np.zeros(n + 1, dtype=np.int8)
        self._wait_only[n] = 1

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        ep = self._episode
        return {
            a: {
                "observation": ep.obs[k].copy(),
                "action_mask": ep.mask(k) if k == ep.actor else self._wait_only.copy(),
            }
            for k, a in enumerate(self.possible_agents)
            if a in self.agents
        }

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict, dict]:
        self._episode.reset(seed, (options or {}).get("instance"))
        self.agents = self.possible_agents[:]
        self.num_steps = 0
        return self._observations(), {a: {"makespan": 0.0} for a in self.agents}

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        ep = self._episode
        n = ep.n
        for k, a in enumerate(self.agents):
            if a not in actions:
                raise ValueError(f"arm {k} ({a}): no action given; every live arm must act")
            if k != ep.actor and int(actions[a]) != n:
                raise ValueError(
                    f"arm {k} ({a}): action {actions[a]} is illegal: it is arm {ep.actor}'s turn, "
                    f"every other arm must send WAIT ({n})"
                )
        r = ep.step(int(actions[self.possible_agents[ep.actor]]))
        self.num_steps += 1
        agents = self.agents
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
