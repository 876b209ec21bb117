"""The same episode with time kept by PyBullet instead of ``d / v + g``.

:class:`PhysicsEpisode` is an :class:`~marl_harvest.backends.analytic.Episode` whose simulator runs
with ``open_ended=True``: a decision starts a move in the physics world and leaves it *pending*;
once no arm can decide, the physics is stepped until the next move ends, and the simulator is
told what happened (``HarvestSim.finish``: the measured end, or a rejection after a collision
or a timeout). So the rules (who may act, masks, waits, zones) stay those of the simulator, and
the observations, masks, agents and ``state()`` are exactly those of the analytic backend.

Choices where the issue is silent:

* ``safety_mask=True`` (default): arms may only choose what the analytic rule allows, with the
  margin raised to ``PhysicsConfig.rule_margin`` (0.06 m): the rule's zones are heights without
  thickness, the links are 0.04 m thick, and with margin 0 the rule lets arms pass within a
  few centimetres of each other. Every collision the physics still detects is a disagreement
  between the rule and the physical arms; ``PhysicsConfig(rule_margin=0)`` shows how often
  that happens with the instance's own margin. A larger margin makes stalls (two arms a little
  more than the margin apart, the last apples between them); the rules break them with a
  yield (docs/rules.md §5), which the world performs as a slide of the rail joint
  (:meth:`~marl_harvest.physics.world.PhysicsWorld.begin_yield`). Only where no yield is
  possible does the instance's own margin apply for that decision (``record.relaxed``).
  ``safety_mask=False`` lets an arm take any free target; only the
  physics then keeps arms apart.
* After the physics rejects arm k's move to target j, the simulator blocks j for k until some
  move succeeds (the same move in the same world would fail the same way); k may WAIT while
  another arm can act, and where nothing else can move the block is lifted. A target whose
  move has failed ``max_failures`` times (default 3) ends the episode as truncated
  (otherwise an arm could retry an unpickable apple for ever).
* Rewards arrive when moves *end* (the physics is the only one who knows when): the step that
  lets the physics run gets minus the makespan's growth; returns still sum to ``-makespan``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from marl_harvest.backends.analytic import Episode
from marl_harvest.problem import Instance
from marl_harvest.scenario import Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.sim.simulator import YIELD


@dataclass
class PhysicsRecord:
    """What the physics reported during one episode, for tables and logs."""

    moves: list = field(default_factory=list)  # every MoveResult, in the order they ended
    relaxed: int = 0  # decisions where no yield could break a stall at the safety margin

    @property
    def failed(self) -> int:
        """Every rejected move (collisions, timeouts)."""
        return sum(mv.failed for mv in self.moves)

    @property
    def collisions(self) -> int:
        """Moves rejected because the physics saw a contact."""
        return sum(mv.failed and mv.other_arm is not None for mv in self.moves)

    def reasons(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for mv in self.moves:
            if mv.failed:
                key = mv.reason.split(" with ")[0]
                out[key] = out.get(key, 0) + 1
        return out


class PhysicsEpisode(Episode):
    """An Episode advanced by a :class:`marl_harvest.physics.PhysicsWorld`."""

    def __init__(
        self,
        scenario: Scenario,
        physics: object | None = None,
        safety_mask: bool = True,
        max_failures: int = 3,
    ) -> None:
        super().__init__(scenario)
        from marl_harvest.physics.world import PhysicsConfig

        self.config = physics if physics is not None else PhysicsConfig()
        if self.config.dwell is None and scenario.physics_dwell is not None:  # the robot's own
            self.config = dataclasses.replace(self.config, dwell=scenario.physics_dwell)
        self.safety_mask = safety_mask
        self.max_failures = max_failures
        self.world = None
        self.record = PhysicsRecord()

    def _make_sim(self, instance: Instance) -> HarvestSim:
        from marl_harvest.physics.world import PhysicsWorld

        if self.world is not None:
            self.world.close()
        self.world = PhysicsWorld(instance, self.config, skeleton=instance.skeleton)
        self.record = PhysicsRecord()
        self._fails = np.zeros(instance.n_targets, dtype=np.int64)
        self._relaxed = False
        margin = self.config.rule_margin if self.safety_mask else 0.0
        self._margins = (max(instance.margin, margin), instance.margin)  # safe, relaxed
        rules = dataclasses.replace(instance, margin=self._margins[0])
        # torch, so the batched decision rules (nearest neighbour, ...) can act on it directly.
        luck = None if self.outcomes is None else [self.outcomes]
        return HarvestSim.from_instances([rules], backend="torch", open_ended=True, outcomes=luck)

    def _refresh(self) -> None:
        sim = self.sim
        safe, relaxed = self._margins
        live = not bool(sim.done[0])
        if self._relaxed:  # the last decision ran on the instance's margin: back to the safe one
            sim.set_margin(sim.ops.asarray([safe]))
            self._relaxed = False
        if live and safe != relaxed and not self._can_progress():
            # A stall at the safety margin that no yield can break: no arm busy, none with a
            # legal target. Only then, for that decision, fall back to the instance's margin.
            sim.set_margin(sim.ops.asarray([relaxed]))
            self._relaxed = True
            self.record.relaxed += 1
        super()._refresh()
        if not self.safety_mask and live:
            np_ = sim.ops.numpy
            busy = np_(sim.zones()[0][0])
            idle = ~busy & ~np_(sim.waiting[0])
            free = ~np_(sim.claimed[0])
            self.legal = idle[:, None] & free[None, :] & ~np_(sim.blocked[0])
            others = busy.any() | (idle.sum() > 1)
            self.wait_ok = idle & (others | ~free.any())

    def _can_progress(self) -> bool:
        """Some arm is busy, or some idle arm has a legal target it was not just refused (the
        simulator offers refused ones again only when nothing else could move)."""
        legal, _ = self.sim.masks()
        if bool(self.sim.zones()[0].any()) or bool((legal & ~self.sim.blocked).any()):
            return True
        return bool(np.isfinite(np.asarray(self.sim.yields())).any())  # a stall the rules break

    def step(self, action: int, arm: int | None = None) -> float:
        k = self.actor if arm is None else arm
        z = float(self.sim.yields()[0, k])  # WAIT in a stall: a yield (docs/rules.md §5)
        r = self._apply(action, arm)
        if int(action) < self.n:  # the simulator drew the grasp's outcome (docs/rules.md §8)
            self.world.begin(k, int(action), grasp_fails=int(self.sim.miss[0, k]) == 1)
        elif math.isfinite(z):
            self.world.begin_yield(k, z)
        return r + self._run_physics()

    def step_pair(self, action: int) -> float:
        before = self.sim.t
        r = self._apply_pair(action)
        if int(action) < self.m * self.n:
            k, j = divmod(int(action), self.n)
            self.world.begin(k, j, grasp_fails=int(self.sim.miss[0, k]) == 1)
        else:  # the WAITs of the single policy: any of them may have been a yield
            self._begin_yields(before)
        return r + self._run_physics()

    def _begin_yields(self, since: int) -> None:
        sim, code = self.sim, YIELD(self.n)
        for i in range(since, sim.t):
            if int(sim.log_action[0, i]) == code:
                self.world.begin_yield(int(sim.log_arm[0, i]), float(sim.log_z[0, i]))

    def _run_physics(self) -> float:
        """Step the physics until some arm can decide (or the episode is over); refresh."""
        sim, total = self.sim, 0.0
        while not bool(sim.done[0]) and not bool(sim.idle_undecided()[0]):
            results = self.world.advance()
            ends = np.full((1, self.m), np.inf)
            failed = np.zeros((1, self.m), dtype=bool)
            for mv in results:
                ends[0, mv.arm] = mv.end
                failed[0, mv.arm] = mv.failed
                if mv.target >= 0:  # not a yield
                    self._fails[mv.target] += mv.failed
            self.record.moves += results
            f = sim.ops.asarray
            total += float(sim.finish(f(ends), f(failed, sim.ops.bool))[0])
            if (self._fails >= self.max_failures).any():
                sim.truncate(f([True], sim.ops.bool))
        self._refresh()
        return total

    def rgb(self) -> np.ndarray:
        return self.world.render()

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None
