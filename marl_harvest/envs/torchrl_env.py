"""harvest_v0 as a batched TorchRL environment: B sub-environments in one HarvestSim.

TorchRL users otherwise go through ``PettingZooWrapper`` one decision at a time; this env
steps B instances with one set of tensor operations. The arms are one agent group,
``"agents"`` (TorchRL's multi-agent convention, as in its VMAS wrapper):

* ``("agents", "observation")`` (B, m, obs_dim) float32: :meth:`HarvestSim.observations`;
* ``("agents", "action_mask")`` (B, m, n + 1) bool; ``("agents", "action")`` (B, m) int64
  (a target index, or WAIT = n);
* ``"state"`` (B, state_dim) float32 for a centralised critic; ``"makespan"`` (B, 1);
* ``("agents", "reward")`` (B, m, 1): the team reward, minus the growth of the makespan (the
  return is ``-makespan``); ``done``, ``terminated``, ``truncated`` (B, 1).

One step is one decision of each sub-environment, as in :mod:`marl_harvest.envs.parallel`:
the arm whose turn it is (``sim.actor``) sends a target or WAIT, every other arm must send
WAIT and its mask allows only WAIT. Finished sub-environments keep a WAIT-only mask for every
arm and ignore their actions until they are reset (``tensordict["_reset"]`` restarts only the
rows it marks). The action spec's mask follows the current masks, so ``rand_action`` is legal.

Action values are not checked by default (checking costs a host sync per step): with legal
actions (from the mask) the plans are those of harvest_v0; an illegal action gives undefined
results. ``check_actions=True`` refuses them with :class:`HarvestError` naming sub-env, arm and
why, as every env does (:func:`marl_harvest.envs.base.check_action`). The action tensor's
dtype (integers: no bool, no float) and shape are always checked (no sync), as are the
constructor's arguments (:func:`marl_harvest.envs.base.check_env_args`), the seed and
``_reset``.
Instances are drawn from the scenario by a seeded numpy Generator (see
:mod:`marl_harvest.envs.batched`), or are the fixed ``instances`` (sub-env i always replays
``instances[i]``, e.g. a test set). The simulator runs in float64 so plans validate.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from marl_harvest.envs.base import check_action_array, check_env_args, integer_dtype
from marl_harvest.envs.batched import BatchedEpisodes, check_batch
from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Plan
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim, observation_dim, state_dim

GROUP = "agents"


def _check_device(device: Any) -> torch.device:
    """``device`` as a torch device this machine has."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise HarvestError(f"device {device!r:.40} is not a torch device") from None
    if dev.type == "cuda" and not (dev.index or 0) < torch.cuda.device_count():
        raise HarvestError(f"device {device!r}: this machine has no such CUDA device")
    return dev


class HarvestTorchRLEnv(EnvBase):
    """B harvest_v0 episodes as one TorchRL ``EnvBase`` with ``batch_size=[B]``."""

    def __init__(
        self,
        scenario: Scenario | str | os.PathLike | None = None,
        batch_size: int = 1024,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        instances: Sequence[Instance] | None = None,
        check_actions: bool = False,
    ) -> None:
        B = check_batch(batch_size)
        scenario, _ = check_env_args(scenario, backend=None, flags={"check_actions": check_actions})
        super().__init__(device=_check_device(device), batch_size=torch.Size([B]))
        self._episodes = BatchedEpisodes(
            scenario, B, seed, instances, backend="torch", device=self.device
        )
        self.scenario = self._episodes.scenario
        self.check_actions = bool(check_actions)
        n, m = self.scenario.targets, self.scenario.arms
        self.n_targets, self.n_agents = n, m
        dev = self.device
        self._arm_ids = torch.arange(m, device=dev)[None, :]
        self._wait_only = torch.zeros(1, m, n + 1, dtype=torch.bool, device=dev)
        self._wait_only[..., n] = True
        self._make_specs(B, n, m)

    def _make_specs(self, B: int, n: int, m: int) -> None:
        dev = self.device
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    {
                        "observation": Unbounded((B, m, observation_dim(n, m)), device=dev),
                        "action_mask": Categorical(2, (B, m, n + 1), device=dev, dtype=torch.bool),
                    },
                    shape=(B, m),
                ),
                "state": Unbounded((B, state_dim(n, m)), device=dev),
                "makespan": Unbounded((B, 1), device=dev),
            },
            shape=(B,),
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    {"action": Categorical(n + 1, (B, m), device=dev, dtype=torch.int64)},
                    shape=(B, m),
                )
            },
            shape=(B,),
        )
        self.reward_spec = Composite(
            {GROUP: Composite({"reward": Unbounded((B, m, 1), device=dev)}, shape=(B, m))},
            shape=(B,),
        )
        flag = {"shape": (B, 1), "device": dev, "dtype": torch.bool}
        self.done_spec = Composite(
            {k: Categorical(2, **flag) for k in ("done", "terminated", "truncated")}, shape=(B,)
        )

    # ------------------------------------------------------------------ views

    @property
    def sim(self) -> HarvestSim:
        """The simulator holding the B sub-environments (replaced when all rows reset)."""
        return self._episodes.sim

    def plans(self) -> list[Plan]:
        """Each sub-environment's plan of its current (or just finished) episode."""
        return self.sim.plans()

    def _masks(self, sim: HarvestSim) -> torch.Tensor:
        legal, wait_ok = sim.masks()
        full = torch.cat([legal, wait_ok[..., None]], -1)
        turn = (self._arm_ids == sim.actor[:, None]) & ~sim.done[:, None]
        return torch.where(turn[..., None], full, self._wait_only)

    def _observe(self, reward: torch.Tensor | None, sim: HarvestSim) -> TensorDictBase:
        """The tensordict after a reset (``reward`` None) or a step."""
        mask = self._last_mask = self._masks(sim)
        self.full_action_spec[GROUP, "action"].update_mask(mask)
        f = torch.float32
        group = {"observation": sim.observations().to(f), "action_mask": mask}
        if reward is not None:
            group["reward"] = reward.to(f)[:, None, None].expand(-1, self.n_agents, 1).clone()
        data = {
            GROUP: TensorDict(group, batch_size=(self.batch_size[0], self.n_agents)),
            "state": sim.state().to(f),
            "makespan": sim.makespan[:, None].to(f),
            "done": sim.done[:, None].clone(),
            "terminated": (sim.done & ~sim.truncated)[:, None],
            "truncated": sim.truncated[:, None].clone(),
        }
        return TensorDict(data, batch_size=self.batch_size, device=self.device)

    # ------------------------------------------------------------------ EnvBase

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        rows = None if tensordict is None else tensordict.get("_reset", None)
        B = self.batch_size[0]
        if rows is None:
            restart = np.ones(B, dtype=bool)
        else:
            if rows.numel() != B or rows.dtype != torch.bool:
                raise HarvestError(
                    f"_reset must be {B} bools (one per sub-env), got shape "
                    f"{tuple(rows.shape)} dtype {rows.dtype}"
                )
            restart = rows.reshape(B).cpu().numpy()
        fresh = self._episodes.reset_rows(restart)
        if (
            fresh is None
            or fresh is self.sim
            or tensordict.get((GROUP, "observation"), None) is None
        ):
            return self._observe(None, self.sim)
        # A partial reset: TorchRL keeps the other rows' entries of ``tensordict`` (see
        # torchrl.envs.utils._update_during_reset), so only the restarted rows are observed.
        at = torch.as_tensor(np.flatnonzero(restart), device=self.device)
        mask = self._last_mask.clone()
        mask[at] = self._masks(fresh)
        self._last_mask = mask
        self.full_action_spec[GROUP, "action"].update_mask(mask)
        f = torch.float32

        def rows_of(x: torch.Tensor) -> torch.Tensor:
            out = torch.zeros((B, *x.shape[1:]), dtype=x.dtype, device=self.device)
            out[at] = x
            return out

        flag = torch.zeros((B, 1), dtype=torch.bool, device=self.device)
        group = {"observation": rows_of(fresh.observations().to(f)), "action_mask": mask}
        data = {
            GROUP: TensorDict(group, batch_size=(B, self.n_agents)),
            "state": rows_of(fresh.state().to(f)),
            "makespan": torch.zeros((B, 1), device=self.device),
            "done": flag,
            "terminated": flag.clone(),
            "truncated": flag.clone(),
        }
        return TensorDict(data, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        sim = self.sim
        self._episodes.compact_log()
        action = tensordict.get((GROUP, "action"))
        shape = (self.batch_size[0], self.n_agents)
        if tuple(action.shape) != shape or not integer_dtype(action.dtype):
            raise HarvestError(
                f"actions must be integers of shape {shape}, got shape {tuple(action.shape)} "
                f"dtype {action.dtype}"
            )
        action = action.to(torch.long)
        chosen = action.gather(1, sim.actor[:, None]).squeeze(1)
        if self.check_actions:
            self._check(action, chosen)
        reward = sim.step(chosen)
        return self._observe(reward, sim)

    def _check(self, action: torch.Tensor, chosen: torch.Tensor) -> None:
        """Refuse illegal actions (a host sync): out of range, out of turn, or against the mask."""
        sim, n = self.sim, self.n_targets
        live = ~sim.done[:, None]  # a finished sub-env ignores its actions until reset
        check_action_array(
            torch.where(live, action, n).cpu().numpy(),
            n + 1,
            tuple(action.shape),
            lambda at: f"sub-env {at[0]}: arm {at[1]}",
        )
        off_turn = (action != n) & (self._arm_ids != sim.actor[:, None]) & ~sim.done[:, None]
        if bool(off_turn.any()):
            b, k = (int(x) for x in off_turn.nonzero()[0])
            raise HarvestError(
                f"sub-env {b}: arm {k}: action {int(action[b, k])} is illegal: it is arm "
                f"{int(sim.actor[b])}'s turn, every other arm must send WAIT ({n})"
            )
        try:
            sim.check(chosen)
        except ValueError as e:
            raise HarvestError(f"sub-env {str(e).removeprefix('instance ')}") from None

    def _set_seed(self, seed: int | None) -> None:
        self._episodes.seed(seed)
