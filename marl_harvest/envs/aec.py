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
Both layouts, named and versioned, are in :mod:`marl_harvest.sim.features`.

The episode ends for all arms at once when the last target has been started
(``terminations``), or with ``truncations`` when ``max_cycles`` decisions have been
made or (only possible with ``margin > 0``) no arm can move any more. ``infos``
hold ``makespan`` only, at every step (TorchRL and Tianshou need fixed info keys);
``env.unwrapped.plan()`` is the plan (docs/rules.md §6), and ``info_plan=True`` adds it to the last
step's ``infos``.

An illegal action raises :class:`marl_harvest.problem.HarvestError` (a ValueError) naming
the arm, the action and why, and leaves the episode unchanged. Actions are Python or numpy
integers (or 0-d integer arrays); anything else (``1.7``, ``"2"``, ``True``, NaN) is refused
the same way, by the check every env shares (:mod:`marl_harvest.envs.base`), as are bad
constructor arguments (a ``max_cycles`` below 1, a ``render_mode`` or ``backend`` not listed),
a seed outside ``0..2**31 - 1`` and ``reset(options=...)`` other than a dict of the keys below.
``env()`` enforces PettingZoo's call order itself (``reset`` first, ``step`` between
``agent_iter`` iterations), so it needs no wrapper around it.

Arguments: ``scenario`` (a Scenario, a TOML path, or None for the default scenario with
10 targets and 2 arms), ``render_mode`` (``"ansi"``: a status line; ``"rgb_array"``: an
image), ``max_cycles`` (decisions before truncation, None = no limit), ``info_plan`` (the
plan in the last ``infos``), ``backend`` (``"analytic"``: the duration model ``d / v + g``;
``"pybullet"``: SCARA arms in PyBullet keep the time, see
:mod:`marl_harvest.backends.pybullet`), ``physics`` (a ``marl_harvest.physics.PhysicsConfig``)
and ``safety_mask`` (pybullet only: keep the analytic rule's mask on).
``reset(seed, options={"instance": Instance})`` plays a given instance instead of drawing one
(``options`` may also hold the key ``options``, ignored: PettingZoo's ``api_test`` sends it);
any other key is refused.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from pettingzoo import AECEnv
from pettingzoo.utils.env import AECIterable, AECIterator
from pettingzoo.utils.env_logger import EnvLogger

from marl_harvest.envs.base import HarvestEnvBase
from marl_harvest.errors import HarvestError
from marl_harvest.scenario import Scenario

#: What PettingZoo's OrderEnforcingWrapper refuses to show before the first reset().
_AFTER_RESET = frozenset(
    {"rewards", "terminations", "truncations", "infos", "agent_selection", "num_agents", "agents"}
)


class raw_env(HarvestEnvBase, AECEnv):  # noqa: N801 (PettingZoo's naming convention)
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
        self._setup(scenario, render_mode, max_cycles, info_plan, backend, physics, safety_mask)
        self._has_updated = False

    def __getattr__(self, name: str) -> Any:
        # Only reached when normal lookup fails, so the hot path does not pay for it.
        if name in _AFTER_RESET:
            raise AttributeError(f"{name} cannot be accessed before reset")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ API

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        self._reset_episode(seed, options)
        self.agents = self.possible_agents[:]
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self.infos = {a: {"makespan": 0.0} for a in self.agents}
        self.num_steps = 0
        self.agent_selection = self.possible_agents[self._episode.actor]
        self._has_updated = True

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        if not self._has_reset:
            self._need_reset("observe()")
        ep = self._episode
        k = self._index[agent]
        acting = agent == self.agent_selection and not ep.done and agent in self.agents
        return {
            "observation": ep.obs[k].copy(),
            "action_mask": self._mask(k) if acting else self._zeros.copy(),
        }

    def step(self, action: int | None) -> None:
        if not self._has_reset:
            self._need_reset("step()")
        self._has_updated = True
        agents = self.agents
        if not agents:
            EnvLogger.warn_step_after_terminated_truncated()
            return
        agent = self.agent_selection
        k = self._index[agent]
        if self.terminations[agent] or self.truncations[agent]:
            if action is not None:
                raise HarvestError(
                    f"arm {k} ({agent}): action {action!r:.60} after the episode ended: send None"
                )
            self._was_dead_step(action)
            return
        r = self._apply(k, self._action(k, action))
        ep = self._episode
        self.num_steps += 1
        term, trunc, info = ep.outcome(self.num_steps, self.max_cycles, self.info_plan)
        self.rewards = dict.fromkeys(agents, r)
        self.infos = {a: dict(info) for a in agents}
        if term or trunc:
            self.terminations = dict.fromkeys(agents, term)
            self.truncations = dict.fromkeys(agents, trunc)
        cumulative = self._cumulative_rewards
        cumulative[agent] = 0.0
        for a in agents:
            cumulative[a] += r
        self.agent_selection = self.possible_agents[ep.actor]
        if self.render_mode == "ansi":
            print(self.render())

    def agent_iter(self, max_iter: int = 2**63) -> AECIterable:
        """The agent to act, while any is left; ``step`` must come between two iterations."""
        self._need_reset("agent_iter()")
        return _OrderedIterable(self, max_iter)


class _OrderedIterable(AECIterable):
    def __iter__(self) -> AECIterator:
        return _OrderedIterator(self.env, self.max_iter)


class _OrderedIterator(AECIterator):
    """PettingZoo's AECOrderEnforcingIterator, for an env that enforces the order itself."""

    def __next__(self) -> str:
        agent = super().__next__()
        if not self.env._has_updated:
            raise HarvestError("step() or reset() must be called in a loop over agent_iter()")
        self.env._has_updated = False
        return agent


def env(**kwargs: Any) -> AECEnv:
    """The AEC environment; it checks PettingZoo's call order itself (no wrapper needed)."""
    return raw_env(**kwargs)
