"""The analytic backend: one episode on a batch-of-one HarvestSim, time kept by the duration
model (``docs/rules.md`` section 3), with numpy views cached per decision.

The AEC, parallel and Gymnasium environments are thin API layers over this class; the rules
themselves stay in :class:`marl_harvest.sim.HarvestSim`.
"""

from __future__ import annotations

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Outcomes, Plan, draw_outcomes, outcome_rng
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim


class Episode:
    """Holds the simulator of the current instance and its per-decision numpy arrays."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.n, self.m = scenario.targets, scenario.arms
        self._rng = np.random.default_rng()
        self.instance: Instance | None = None
        self.sim: HarvestSim | None = None
        #: The outcomes of the current episode (docs/rules.md §8); None: deterministic.
        self.outcomes: Outcomes | None = None

    def reset(
        self,
        seed: int | None = None,
        instance: Instance | None = None,
        outcomes: Outcomes | None = None,
        outcome_seed: int | None = None,
    ) -> None:
        """A new episode: ``instance``, or a draw of the scenario. ``outcomes`` (docs/rules.md
        §8) the luck it meets; without them, an instance with an outcome model draws its luck
        from ``outcome_rng(outcome_seed, 0)``, or without that from the episode's generator;
        otherwise the deterministic rules."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if instance is None:
            instance = self.scenario.draw(1, int(self._rng.integers(2**63 - 1)))[0]
        elif (instance.n_arms, instance.n_targets) != (self.m, self.n):
            raise HarvestError(
                f"options['instance'] has {instance.n_arms} arms and {instance.n_targets} "
                f"targets; this environment was built for {self.m} arms and {self.n} targets"
            )
        self.instance = instance
        model = instance.uncertainty
        if outcomes is None and model is not None:
            rng = self._rng if outcome_seed is None else outcome_rng(outcome_seed, 0)
            outcomes = draw_outcomes(model, instance.n_targets, rng)
        self.outcomes = outcomes
        self.sim = self._make_sim(instance)
        self._refresh()

    def _make_sim(self, instance: Instance) -> HarvestSim:
        luck = None if self.outcomes is None else [self.outcomes]
        return HarvestSim.from_instances([instance], backend="numpy", outcomes=luck)

    def _refresh(self) -> None:
        sim = self.sim
        legal, wait_ok = sim.masks()
        np_ = sim.ops.numpy  # the physics episode's simulator holds torch tensors
        self.legal = np_(legal[0])  # (m, n) bool
        self.wait_ok = np_(wait_ok[0])  # (m,)
        self._obs: np.ndarray | None = None
        self.actor = int(sim.actor[0])
        self.done = bool(sim.done[0])
        self.truncated = bool(sim.truncated[0])
        self.now = float(sim.now[0])

    @property
    def obs(self) -> np.ndarray:
        """(m, obs_dim) float32, computed on first use after each decision."""
        if self._obs is None:
            self._obs = self.sim.ops.numpy(self.sim.observations()[0]).astype(np.float32)
        return self._obs

    def mask(self, arm: int) -> np.ndarray:
        """(n + 1,) int8: arm's legal targets and WAIT, 1 = legal."""
        out = np.zeros(self.n + 1, dtype=np.int8)
        out[: self.n] = self.legal[arm]
        out[self.n] = self.wait_ok[arm]
        return out

    def step(self, action: int, arm: int | None = None) -> float:
        """Check, then apply one decision; return its reward. Raises ValueError if illegal."""
        r = self._apply(action, arm)
        self._refresh()
        return r

    def step_pair(self, action: int) -> float:
        """A single-policy action (already checked against ``sim.pair_mask()``)."""
        r = self._apply_pair(action)
        self._refresh()
        return r

    def _apply(self, action: int, arm: int | None) -> float:
        """Check and apply one decision to the simulator (the views are refreshed by callers)."""
        k = self.actor if arm is None else arm
        a = int(action)
        if not (0 <= a <= self.n and (self.legal[k, a] if a < self.n else self.wait_ok[k])):
            raise ValueError(self.sim.explain(0, k, a).removeprefix("instance 0: "))
        f = self.sim.ops.asarray
        r = self.sim.step(
            f([a], self.sim.ops.long), None if arm is None else f([k], self.sim.ops.long)
        )
        return float(r[0])

    def _apply_pair(self, action: int) -> float:
        return float(self.sim.step_pair(self.sim.ops.asarray([int(action)], self.sim.ops.long))[0])

    def outcome(
        self, num_steps: int, max_cycles: int | None, with_plan: bool = True
    ) -> tuple[bool, bool, dict]:
        """(terminated, truncated, info) after a decision, the same for every API.

        Terminated: every target started. Truncated: ``max_cycles`` decisions made, or a
        stall no yield breaks (docs/rules.md §5). ``info`` has the makespan and, at the end and
        ``with_plan``, the plan.
        """
        hit_limit = max_cycles is not None and num_steps >= max_cycles and not self.done
        truncated = self.truncated or hit_limit
        terminated = self.done and not self.truncated
        info: dict = {"makespan": float(self.sim.makespan[0])}
        if with_plan and (terminated or truncated):
            info["plan"] = self.plan()
        return terminated, truncated, info

    def state(self) -> np.ndarray:
        return self.sim.ops.numpy(self.sim.state()[0]).astype(np.float32)

    def plan(self) -> Plan:
        return self.sim.plans()[0]

    def rgb(self) -> np.ndarray:
        from marl_harvest.backends.drawing import draw_state

        return draw_state(self.sim, self.instance)

    def close(self) -> None:
        pass

    def status_line(self) -> str:
        sim = self.sim
        parts = [f"t={self.now:.3f}"]
        busy, lo, hi = (x[0] for x in sim.zones())
        picks_of = sim.picks_per_arm()[0].tolist()
        for k in range(self.m):
            picks = picks_of[k]
            if bool(busy[k]):
                zone = f"[{float(lo[k]):.2f},{float(hi[k]):.2f}]"
                st = f"busy->{float(sim.clock[0, k]):.3f} zone{zone}"
            elif bool(sim.waiting[0, k]):
                st = f"waiting z={float(lo[k]):.2f}"
            else:
                st = f"idle z={float(lo[k]):.2f}"
            parts.append(f"arm_{k}: {st} picks={picks}")
        left = int(sim.n_left[0])
        parts.append(f"claimed {self.n - left}/{self.n} makespan={float(sim.makespan[0]):.3f}")
        return " | ".join(parts)
