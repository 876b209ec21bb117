"""harvest_v0: multi-arm apple harvesting as a PettingZoo AEC environment.

Each arm of the platform is an agent (``arm_0`` is the lowest). The agent to act is
the idle arm whose clock is earliest (ties by arm index): an arm picks its next apple
when it becomes idle, or WAITs until the next moment some arm finishes an action.
The rules (docs/rules.md §3–5) come from :class:`marl_harvest.sim.HarvestSim`.

=================  ==========================================================
Import             ``from marl_harvest import harvest_v0``
Actions            Discrete(n + 1): target index 0..n-1, or WAIT = n
Agents             ``arm_0`` .. ``arm_{m-1}``
Observation        dict: ``observation`` Box(6n + 7m + 1), ``action_mask`` int8
State              Box(6n + 8m + 1) for centralised critics (``state()``)
Reward             team reward, minus the growth of the makespan: return = -makespan
=================  ==========================================================

Observation (float32, same layout for every arm): per target x, y, z, free, being
picked, picked; per arm in index order x, y, z, zone low, zone high, busy until;
a one-hot of the observing arm; the current time. ``action_mask`` (1 = legal) is
the arm's legal targets and WAIT when it is the agent to act, all zeros otherwise.
State: targets and arms as in the observation, then which arms are waiting, a
one-hot of the agent to act, and the time.

The episode ends for all arms at once when the last target has been started
(``terminations``), or with ``truncations`` when ``max_cycles`` decisions have been
made or (only possible with ``margin > 0``) no arm can move any more. ``infos``
hold ``makespan`` only, at every step (TorchRL and Tianshou need fixed info keys);
``env.unwrapped.plan()`` is the plan (docs/rules.md §6), and ``info_plan=True`` adds it to the last
step's ``infos``.

An illegal action raises ValueError naming the arm, the action and why, and leaves
the episode unchanged.

Arguments: ``scenario`` (a Scenario, a TOML path, or None for the default scenario with
10 targets and 2 arms), ``render_mode`` (``"ansi"``: a status line; ``"rgb_array"``: an
image), ``max_cycles`` (decisions before truncation, None = no limit), ``info_plan`` (the
plan in the last ``infos``), ``backend`` (``"analytic"``: the duration model ``d / v + g``;
``"pybullet"``: SCARA arms in PyBullet keep the time, see
:mod:`marl_harvest.backends.pybullet`), ``physics`` (a ``marl_harvest.physics.PhysicsConfig``)
and ``safety_mask`` (pybullet only: keep the analytic rule's mask on).
``reset(seed, options={"instance": Instance})`` plays a given instance instead of drawing one.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv
from pettingzoo.utils import wrappers

from marl_harvest.backends import make_episode
from marl_harvest.envs.views import EpisodeViews
from marl_harvest.scenario import Scenario, resolve_scenario
from marl_harvest.sim import observation_dim, state_dim


def observation_space_for(n: int, m: int) -> spaces.Dict:
    return spaces.Dict(
        {
            "observation": spaces.Box(-np.inf, np.inf, (observation_dim(n, m),), np.float32),
            "action_mask": spaces.Box(0, 1, (n + 1,), np.int8),
        }
    )


def setup_agents(
    env,
    scenario,
    render_mode,
    max_cycles,
    info_plan,
    backend="analytic",
    physics=None,
    safety_mask=True,
) -> int:
    """What the AEC and parallel envs set up alike; returns the number of targets."""
    if render_mode is not None and render_mode not in env.metadata["render_modes"]:
        raise ValueError(f"render_mode {render_mode!r} not in {env.metadata['render_modes']}")
    env.scenario = resolve_scenario(scenario)
    env.render_mode, env.max_cycles, env.info_plan = render_mode, max_cycles, info_plan
    n, m = env.scenario.targets, env.scenario.arms
    env.possible_agents = [f"arm_{k}" for k in range(m)]
    env.state_space = spaces.Box(-np.inf, np.inf, (state_dim(n, m),), np.float32)
    # One space object per agent, so each can be seeded on its own.
    env.observation_spaces = {a: observation_space_for(n, m) for a in env.possible_agents}
    env.action_spaces = {a: spaces.Discrete(n + 1) for a in env.possible_agents}
    env.backend = backend
    env._episode = make_episode(env.scenario, backend, physics, safety_mask)
    return n


class AgentSpaces:
    """PettingZoo's space accessors, from the per-agent dicts."""

    observation_spaces: dict
    action_spaces: dict

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]


class raw_env(AgentSpaces, EpisodeViews, AECEnv):  # noqa: N801 (PettingZoo's naming convention)
    metadata = {
        "name": "harvest_v0",
        "render_modes": ["ansi", "rgb_array"],
        "is_parallelizable": True,
    }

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
        super().__init__()
        n = setup_agents(
            self, scenario, render_mode, max_cycles, info_plan, backend, physics, safety_mask
        )
        self._index = {a: k for k, a in enumerate(self.possible_agents)}
        self._zeros = np.zeros(n + 1, dtype=np.int8)

    # ------------------------------------------------------------------ API

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        self._episode.reset(seed, (options or {}).get("instance"))
        self.agents = self.possible_agents[:]
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self.infos = {a: {"makespan": 0.0} for a in self.agents}
        self.num_steps = 0
        self.agent_selection = self.possible_agents[self._episode.actor]

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        ep = self._episode
        k = self._index[agent]
        acting = not ep.done and agent == self.agent_selection and agent in self.agents
        return {
            "observation": ep.obs[k].copy(),
            "action_mask": ep.mask(k) if acting else self._zeros.copy(),
        }

    def step(self, action: int | None) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        if action is None:
            raise ValueError(f"arm {self._index[agent]} ({agent}): action None for a live agent")
        ep = self._episode
        try:
            r = ep.step(int(action))
        except (TypeError, OverflowError):
            raise ValueError(
                f"arm {self._index[agent]}: action {action!r} is not an integer"
            ) from None
        self.num_steps += 1
        self._cumulative_rewards[agent] = 0.0
        term, trunc, info = ep.outcome(self.num_steps, self.max_cycles, self.info_plan)
        for a in self.agents:
            self.rewards[a] = r
            self.infos[a] = dict(info)
            self.terminations[a] = term
            self.truncations[a] = trunc
        self.agent_selection = self.possible_agents[ep.actor]
        self._accumulate_rewards()
        if self.render_mode == "ansi":
            print(self.render())


def env(**kwargs: Any) -> AECEnv:
    """The AEC environment with PettingZoo's order-enforcing wrapper."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))
