"""``marl_harvest/Harvest-v0`` (the single-policy formulation) as a Gymnasium vector env.

B sub-environments in one batched :class:`HarvestSim`, with the semantics of
:mod:`marl_harvest.envs.single_policy`: action ``k * n + j`` starts arm k on target j,
``m * n`` is WAIT (every idle arm that has not decided waits); the observation is a dict with
``observation`` (B, state_dim) float32 (the state) and ``action_mask`` (B, m * n + 1) int8;
the reward is minus the growth of the makespan; ``info["makespan"]`` (B,).

Autoreset follows Gymnasium 1.x's default, ``AutoresetMode.NEXT_STEP``: the step that ends a
sub-environment returns its final observation; the next ``step`` ignores that sub-env's
action, starts a new episode there and returns its first observation with reward 0 and no
ending. An illegal action (against the mask) raises :class:`HarvestError` naming the sub-env
and why, as the single env's default ``illegal_action="raise"`` does. ``reset`` takes
``options={"instances": [...]}`` (one per sub-env) to play given instances; otherwise, and at
every autoreset, instances are drawn from the scenario by the seeded generator of
:mod:`marl_harvest.envs.batched`.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from marl_harvest.envs.base import check_action_array, check_env_args, check_options, check_seed
from marl_harvest.envs.batched import BatchedEpisodes, check_batch
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Plan
from marl_harvest.scenario import Scenario
from marl_harvest.sim import state_dim


class HarvestVectorEnv(VectorEnv):
    """``num_envs`` single-policy harvest episodes stepped together."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        scenario: Scenario | str | os.PathLike | None = None,
        num_envs: int = 1024,
        max_cycles: int | None = None,
        backend: str = "torch",
    ) -> None:
        self.num_envs = check_batch(num_envs)
        scenario, self.max_cycles = check_env_args(scenario, max_cycles=max_cycles, backend=None)
        self._episodes = BatchedEpisodes(scenario, self.num_envs, backend=backend)
        self.scenario = self._episodes.scenario
        self.n, self.m = self.scenario.targets, self.scenario.arms
        self.wait_action = self.n * self.m
        self.single_action_space = spaces.Discrete(self.wait_action + 1)
        self.single_observation_space = spaces.Dict(
            {
                "observation": spaces.Box(
                    -np.inf, np.inf, (state_dim(self.n, self.m),), np.float32
                ),
                "action_mask": spaces.Box(0, 1, (self.wait_action + 1,), np.int8),
            }
        )
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, self.wait_action + 1))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._mask: np.ndarray | None = None

    @property
    def sim(self) -> Any:
        return self._episodes.sim

    def plans(self) -> list[Plan]:
        """Each sub-environment's plan of its current (or just finished) episode."""
        return self.sim.plans()

    def action_masks(self) -> np.ndarray:
        """(B, m * n + 1) bool: legal pairs, then WAIT (no legal action once done)."""
        if self._mask is None:
            self._mask = self.sim.ops.numpy(self.sim.pair_mask())
        return self._mask

    def _obs(self) -> dict[str, np.ndarray]:
        self._mask = None
        state = self.sim.ops.numpy(self.sim.state()).astype(np.float32)
        return {"observation": state, "action_mask": self.action_masks().astype(np.int8)}

    def _info(self) -> dict[str, np.ndarray]:
        ms = self.sim.ops.numpy(self.sim.makespan).astype(np.float64)
        return {"makespan": ms, "_makespan": np.ones(self.num_envs, dtype=bool)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start every sub-env; ``seed`` restarts the instance stream; ``options`` may hold
        ``instances`` (one Instance per sub-env, played instead of drawn ones)."""
        seed = check_seed(seed)
        opts = check_options(options, {"instances": self._instances_option})
        if seed is not None:
            self._episodes.seed(seed)
        rows = np.ones(self.num_envs, dtype=bool)
        self._episodes.reset_rows(rows, opts.get("instances"))
        self._autoreset[:] = False
        self._steps[:] = 0
        return self._obs(), self._info()

    def _instances_option(self, value: Any) -> list | None:
        """``options["instances"]``: one Instance per sub-env (None: drawn ones)."""
        return None if value is None else self._episodes.check_instances(value)

    def step(
        self, actions: Any
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        live = ~self._autoreset
        # Integers in range (ignored rows too: a NEXT_STEP autoreset row still sends one).
        a = check_action_array(
            actions, self.wait_action + 1, (self.num_envs,), lambda at: f"sub-env {at[0]}"
        )
        mask = self.action_masks()
        ok = mask[np.arange(self.num_envs), a]
        bad = np.flatnonzero(live & ~ok)
        if len(bad):
            b = int(bad[0])
            raise HarvestError(f"sub-env {b}: {self._why(b, int(a[b]))}")
        sim = self.sim
        act = sim.ops.asarray(np.where(live, a, self.wait_action), sim.ops.long)
        reward = sim.ops.numpy(sim.step_pair(act)).astype(np.float64)
        self._episodes.compact_log()
        self._steps += live
        done = sim.ops.numpy(sim.done)
        trunc_sim = sim.ops.numpy(sim.truncated)
        hit = np.zeros_like(done) if self.max_cycles is None else self._steps >= self.max_cycles
        terminated = live & done & ~trunc_sim
        truncated = live & (trunc_sim | (hit & ~done))
        restart = self._autoreset
        if restart.any():
            self._episodes.reset_rows(restart)
            self._steps[restart] = 0
            reward[restart] = 0.0
        self._autoreset = terminated | truncated
        return self._obs(), reward, terminated, truncated, self._info()

    def _why(self, b: int, a: int) -> str:
        """Why the in-range action ``a`` of sub-env ``b`` is illegal."""
        if a == self.wait_action:
            return f"action {a}: WAIT is illegal: no arm is busy, some idle arm has a legal target"
        why = self.sim.explain(b, a // self.n, a % self.n).removeprefix(f"instance {b}: ")
        return f"action {a}: {why}"

    def close_extras(self, **kwargs: Any) -> None:
        pass
