"""The rules of docs/rules.md §3–5, once, as a batched torch state machine.

Every environment, baseline, policy and backend drives this class; none keeps a
copy of the rules. One ``HarvestSim`` holds ``B`` instances with the same number
of arms ``m`` and targets ``n`` (velocity, grasp time, margin and homes may differ
per instance) and advances all of them with the same tensor operations: no
Python loop over the batch, no ``.item()`` and no Python ``if`` on a tensor in
``step``.

Decision process (docs/rules.md §5). At each decision one idle arm that has not yet
decided at the current instant (by default the lowest index, which is also the arm
whose clock is earliest) chooses a target or WAIT (action index ``n``). When every
idle arm has decided, time jumps to the next moment an action ends and the arms
that waited wake up. The per-step reward is minus the growth of the makespan so
far, so an episode's return is exactly ``-makespan``.

Choices where the rules are silent (docs/rules.md §7):

* ``step(action, arm=...)`` may name any idle, undecided arm instead of the
  lowest-index one (the thesis's single policy chooses the arm). Zones at one
  instant are disjoint pairwise whichever order the arms decide in, so this
  reaches exactly the plans of the arm-index order.
* With ``margin > 0`` an instance can deadlock (no arm busy, no arm with a legal
  target while targets remain). The episode then ends with ``truncated`` set and
  an incomplete plan.
* A zero-duration action (target at the arm's point, ``g = 0``) ends at the instant
  it starts: the arm is idle and undecided again, and the arms that already chose WAIT
  at this instant wake up (it is "the next moment some arm finishes an action"), so with
  margin 0 an episode still never deadlocks.

``dtype`` float64 (default) gives plans that pass the validator; float32 is faster
and fine for training rollouts, but its start times are too coarse for the validator's
1e-9 tolerance. ``backend="torch"`` (default) holds torch tensors; ``backend="numpy"`` runs the same
code on numpy arrays, which is faster for the batch-of-one environments (see
:mod:`marl_harvest.sim.backend`). Parity tests run both.

Batch of one. A numpy simulator of one analytic float64 instance (the environments, the exact
solver, plan replays) makes its decisions on Python floats (``_step_one``, ``_zones_one``,
``_masks_one``, ``_features_one``): at B = 1 the batched code's ~150 numpy calls per decision
cost far more than their arithmetic. These methods do the batched operations in the same
order on IEEE doubles, so the results are the same to the bit, and a hypothesis test replays
random episodes on both paths and compares every array after every decision. Every other
case (B > 1, torch, float32, open-ended moves, given durations or failures, ``rows``) runs
the batched code.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from marl_harvest.problem import HarvestError, Instance, Pick, Plan, action_end
from marl_harvest.sim import features as feat
from marl_harvest.sim.backend import Array, get_ops
from marl_harvest.sim.features import (  # noqa: F401 (their old home: re-exported)
    ARM_FEATURES,
    TARGET_FEATURES,
    observation_dim,
    split_observation,
    split_state,
    state_dim,
)

Tensor = Array  # a torch.Tensor or a np.ndarray, by backend

#: Whether the arm features are in the order _features_one writes from its lists.
_ARM_ORDER = feat.ARM_FIELDS == ("x", "y", "z", "zone_low", "zone_high", "busy_until")

#: Relative tolerance under which two action ends count as the same instant (far below the
#: validator's 1e-9, so plans stay valid).
TIE_RTOL = 1e-12


class HarvestSim:
    """B harvesting episodes advanced in lock-step. Build with :meth:`from_instances`."""

    def __init__(
        self,
        targets: Tensor,
        homes: Tensor,
        velocity: Tensor,
        grasp_time: Tensor,
        margin: Tensor,
        backend: str = "torch",
        dtype: Any = None,
        device: str | torch.device = "cpu",
        open_ended: bool = False,
    ) -> None:
        self.ops = ops = get_ops(backend, dtype, device)
        self.open_ended = open_ended
        self.backend = backend
        self.xp = torch if backend == "torch" else np  # where/minimum/maximum/amin/argmin/isinf
        self.dtype = ops.float
        self.B, self.n, _ = targets.shape
        self.m = homes.shape[1]
        # Static data. Row n of the padded targets is a dummy slot that WAIT writes into.
        self.targets = ops.asarray(targets)
        self._targets_pad = ops.cat([self.targets, ops.zeros((self.B, 1, 3))], 1)
        self.homes = ops.asarray(homes)
        self.velocity = ops.asarray(velocity)
        self.grasp_time = ops.asarray(grasp_time)
        self.margin = ops.asarray(margin)
        # Static: with every margin 0, "z - hi > 0" is exactly "z > hi" in IEEE arithmetic
        # (a difference of finite floats is 0 only when they are equal), so the masks can
        # skip two subtractions per decision. Decided once here, never inside step().
        self._zero_margin = not bool((np.asarray(margin) != 0).any())
        self._tz = ops.copy(self.targets[:, None, :, 2])  # (B, 1, n), contiguous for the masks
        self._ar = ops.arange(self.B)
        self._target_ids = ops.arange(self.n)[None, None, :]
        self._arm_ids = ops.arange(self.m)[None, :]
        self._eye = ops.asarray(np.eye(self.m))
        self._inf = ops.full((self.B, 1), float("inf"), ops.float)
        self._ninf = -self._inf
        self._nan = ops.full((1, 1, 1), float("nan"), ops.float)
        self._one: tuple | None = None  # see _one_ready()
        self._zone_lists: tuple | None = None  # see _zones_one()
        self._tz_for = self._tz_open = None  # see _masks_one()
        self.reset()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_instances(
        cls,
        instances: Sequence[Instance],
        backend: str = "torch",
        dtype: Any = None,
        device: str | torch.device = "cpu",
        open_ended: bool = False,
    ) -> HarvestSim:
        if not instances:
            raise HarvestError("HarvestSim needs at least one instance")
        n, m = instances[0].n_targets, instances[0].n_arms
        for i, inst in enumerate(instances):
            if inst.n_targets != n or inst.n_arms != m:
                raise HarvestError(
                    f"instance {i}: has {inst.n_arms} arms and {inst.n_targets} targets; a batch "
                    f"needs the same shape as instance 0 ({m} arms, {n} targets)"
                )

        return cls(
            targets=np.stack([i.targets for i in instances]),
            homes=np.stack([i.homes for i in instances]),
            velocity=np.array([i.velocity for i in instances]),
            grasp_time=np.array([i.grasp_time for i in instances]),
            margin=np.array([i.margin for i in instances]),
            backend=backend,
            dtype=dtype,
            device=device,
            open_ended=open_ended,
        )

    def reset(self) -> None:
        B, m, n, ops = self.B, self.m, self.n, self.ops
        # (B, m, 6) per arm: x, y, z of the end of its last action, that action's zone low and
        # high, and the time the arm is next idle. One tensor, so a decision is one update.
        self.arms = ops.cat(
            [self.homes, self.homes[..., 2:], self.homes[..., 2:], 0 * self.homes[..., :1]], 2
        )
        self.waiting = ops.zeros((B, m), ops.bool)
        self.current = ops.full((B, m), n, ops.long)  # the arm's last target (n: none yet)
        self.now = ops.zeros((B,))
        self.makespan = ops.zeros((B,))
        self.actor = ops.zeros((B,), ops.long)
        self.done = ops.zeros((B,), ops.bool)
        self.truncated = ops.zeros((B,), ops.bool)
        self.n_left = ops.full((B,), n, ops.long)
        self.claimed = ops.zeros((B, n), ops.bool)
        # Open-ended moves (physics backends, see finish()): busy until finish() says otherwise.
        self.pending = ops.zeros((B, m), ops.bool)
        self.origin = ops.copy(self.homes)  # where each pending move began
        self.pending_col = ops.zeros((B, m), ops.long)  # its column in the decision log
        # (B, m, n): targets the backend just refused to an arm (see finish()).
        self.blocked = ops.zeros((B, m, n), ops.bool)
        # Decision log, one column per step: who decided, what (n = WAIT, -1 = episode over), when.
        # n picks, and at most m waits per instant; instants are time 0, the ends of actions
        # (<= n) and the re-decisions after zero-duration actions (<= n).
        self.max_steps = n + m * (2 * n + 1) + 1
        self.log_arm = ops.full((B, self.max_steps), -1, ops.long)
        self.log_action = ops.full((B, self.max_steps), -1, ops.long)
        self.log_time = ops.zeros((B, self.max_steps))
        self.t = 0  # decisions so far (the same for every row; done rows log -1)
        self._masks: tuple[Tensor, Tensor] | None = None
        self._zones: tuple[Tensor, Tensor, Tensor] | None = None
        self._obs_buf: Tensor | None = None  # see _features()
        self._obs_views: tuple | None = None  # its target and arm blocks, and now's slice
        self._obs_for: tuple | None = None

    #: The attributes that change as the episode goes on (``snapshot`` and ``take`` copy them).
    _DYNAMIC = (
        "arms", "waiting", "current", "now", "makespan", "actor", "done", "truncated", "n_left",
        "claimed", "log_arm", "log_action", "log_time", "pending", "origin", "pending_col",
        "blocked",
    )  # fmt: skip
    _STATIC = ("targets", "_targets_pad", "_tz", "homes", "velocity", "grasp_time", "margin")

    def snapshot(self) -> dict[str, Any]:
        """A copy of the episode state, for search: ``restore`` returns to it."""
        snap = {k: self.ops.copy(getattr(self, k)) for k in self._DYNAMIC}
        snap["t"] = self.t
        return snap

    def restore(self, snap: dict[str, Any]) -> None:
        for k in self._DYNAMIC:
            setattr(self, k, self.ops.copy(snap[k]))
        self.t = snap["t"]
        self._masks = self._zones = None

    def take(self, rows: Tensor) -> HarvestSim:
        """A new simulator holding copies of the given rows (repeats allowed), state included.

        For search and multi-start decoding: e.g. ``sim.take(rows)`` with each row repeated
        once per candidate action, then one batched ``step``.
        """
        new = object.__new__(HarvestSim)
        new.__dict__.update(self.__dict__)
        for k in self._STATIC + self._DYNAMIC:
            setattr(new, k, self.ops.copy(getattr(self, k)[rows]))
        new.B = int(len(rows))
        new._ar = self.ops.arange(new.B)
        new._inf = self.ops.full((new.B, 1), float("inf"), self.ops.float)
        new._ninf = -new._inf
        new._masks = new._zones = new._obs_buf = new._one = None
        return new

    def replace_rows(self, rows: Any, fresh: HarvestSim) -> None:
        """Start ``fresh``'s episodes (one row each) in the rows ``rows`` (indices) of this
        simulator, whose other rows go on: auto-reset for vector environments. The restarted
        rows' decision logs are emptied; the log's length (``t``) is shared, so it stays."""
        at = self.ops.asarray(rows, self.ops.long)
        for k in self._STATIC + self._DYNAMIC:
            if not k.startswith("log_"):
                getattr(self, k)[at] = getattr(fresh, k)
        self.log_arm[at] = -1
        self.log_action[at] = -1
        self.log_time[at] = 0
        self._masks = self._zones = self._obs_for = self._one = self._tz_for = None
        if self._obs_buf is not None:  # the observation buffer's rows, static columns included
            self._obs_buf[at] = fresh._features()

    # ------------------------------------------------------------------ rules

    @property
    def pos(self) -> Tensor:
        """(B, m, 3): where each arm is, or will be when its current action ends."""
        return self.arms[..., :3]

    @property
    def zone_lo(self) -> Tensor:
        return self.arms[..., 3]

    @property
    def zone_hi(self) -> Tensor:
        return self.arms[..., 4]

    @property
    def clock(self) -> Tensor:
        """(B, m): when each arm is next idle."""
        return self.arms[..., 5]

    def zones(self) -> tuple[Tensor, Tensor, Tensor]:
        """(busy, lo, hi), each (B, m): busy arms occupy their action's interval, others a point."""
        if self._zones is None and self._one_ready():
            self._zones = self._zones_one()
        if self._zones is None:  # once per decision: masks, observations and views share it
            z = self.pos[..., 2]
            busy = self.clock > self.now[:, None]
            if self.open_ended:
                busy = busy | self.pending
            w = self.xp.where
            self._zones = busy, w(busy, self.zone_lo, z), w(busy, self.zone_hi, z)
        return self._zones

    def masks(self) -> tuple[Tensor, Tensor]:
        """(legal (B, m, n), wait_ok (B, m)) for every arm at the current decision.

        ``legal[b, a, j]``: arm a is idle and undecided, target j is unclaimed, and the zone
        from a's height to j's is more than margin from every other arm's zone. Zones are
        disjoint and ordered by arm at all times (docs/rules.md §4: arms never pass), so only
        the two neighbours can block: j's height must lie more than margin above the zone of
        arm a-1 and more than margin below the zone of arm a+1.
        ``wait_ok[b, a]``: arm a may WAIT (docs/rules.md §5).
        """
        if self._masks is None and self._one_ready():
            self._masks = self._masks_one()
        if self._masks is None:
            busy, lo, hi = self.zones()
            cat, pad, w, ops = self.ops.cat, self._inf, self.xp.where, self.ops
            idle = ~(busy | self.waiting | self.done[:, None])
            # The height window open to each arm (shut for arms that cannot act), compared in
            # the validator's form (z - hi > margin), so the two agree to the last bit.
            hi_below = w(idle, cat([self._ninf, hi[:, :-1]], 1), pad)[:, :, None]  # (B, m, 1)
            lo_above = cat([lo[:, 1:], pad], 1)[:, :, None]
            # Claimed targets' heights become NaN, which compares False: one op less per decision.
            tz = w(self.claimed[:, None, :], self._nan, self._tz)
            if self._zero_margin:
                legal = (tz > hi_below) & (lo_above > tz)
            else:
                margin = self.margin[:, None, None]
                legal = ((tz - hi_below) > margin) & ((lo_above - tz) > margin)
            if self.open_ended:
                # Refused targets stay shut unless nothing else could move (no arm busy, no
                # other legal target): then retries are all that is left.
                open_ = legal & ~self.blocked
                none = ~open_.any(2).any(1) & ~busy.any(1)
                legal = w(none[:, None, None], legal, open_)
            ready = legal.any(-1)
            # Some other arm is busy or has a legal target (busy or ready, counted once).
            moving = ops.to_long(busy | ready)
            others = (ops.sum_keep(moving, 1) - moving) > 0
            wait_ok = idle & (~ready | others)
            self._masks = (legal, wait_ok)
        return self._masks

    def action_mask(self, arm: Tensor | None = None) -> Tensor:
        """(B, n + 1) bool: the legal actions (targets, then WAIT) of ``arm`` (default: actor)."""
        legal, wait_ok = self.masks()
        k = self.actor if arm is None else arm
        return self.ops.cat([legal[self._ar, k], wait_ok[self._ar, k, None]], 1)

    def step(
        self,
        action: Tensor,
        arm: Tensor | None = None,
        rows: Tensor | None = None,
        duration: Tensor | None = None,
        failed: Tensor | None = None,
    ) -> Tensor:
        """Apply one decision per instance; return the reward (B,). Done rows are left as they are,
        and so are rows where the bool mask ``rows`` is False (for decoders whose instances
        need different numbers of steps, e.g. the single policy's WAIT for every idle arm).

        A physical backend passes what really happened: ``duration`` (B,) replaces the
        analytic ``d / v + g`` of each move; ``failed`` (B,) marks moves the physics rejected
        (a collision): the arm is busy for ``duration`` in the zone it tried, then is back
        where it was, and the target stays free. Failed moves are logged as action
        ``n + 1 + target`` and are not part of the plan.

        Actions are not checked here (that would need a host sync): call :meth:`check` first
        when they come from outside (the environments do).
        """
        if rows is None and duration is None and failed is None and self._one_ready():
            one = self._step_one(action, arm)
            if one is not None:
                return one
        if self.t >= self.log_arm.shape[1]:  # steps that skip rows use log columns too: grow
            if self.t >= 64 * self.max_steps:
                raise RuntimeError(f"{self.t} decisions: the actions were not checked")
            ops, grow = self.ops, self.log_arm.shape[1]
            self.log_arm = ops.cat([self.log_arm, ops.full((self.B, grow), -1, ops.long)], 1)
            self.log_action = ops.cat([self.log_action, ops.full((self.B, grow), -1, ops.long)], 1)
            self.log_time = ops.cat([self.log_time, ops.zeros((self.B, grow))], 1)
        ar, n, xp, ops = self._ar, self.n, self.xp, self.ops
        w = xp.where
        k = self.actor if arm is None else arm
        active = ~self.done if rows is None else ~self.done & rows
        move = active & (action < n)
        idx = w(move, action, n)
        sel = self._arm_ids == k[:, None]  # (B, m) one-hot of the deciding arm
        msel = sel & move[:, None]
        p = self.arms[ar, k, :3]
        q = self._targets_pad[ar, idx]
        if duration is None:
            end = action_end(self.now, ops.norm(q - p), self.velocity, self.grasp_time)
        else:
            end = self.now + duration
        pz, qz = p[:, 2:], q[:, 2:]
        to = (
            q if failed is None else w(failed[:, None], p, q)
        )  # a rejected move ends where it began
        new = ops.cat([to, xp.minimum(pz, qz), xp.maximum(pz, qz), end[:, None]], 1)
        arms = w(msel[:, :, None], new[:, None, :], self.arms)
        self.current = w(msel, idx[:, None], self.current)
        if self.open_ended:
            # The move's outcome is the physics' to tell (finish()); ``end`` is only the
            # analytic estimate that observations show as "busy until".
            self.pending = self.pending | msel
            self.origin = w(msel[:, :, None], p[:, None, :], self.origin)
            self.pending_col = w(msel, self.t, self.pending_col)
            instant = move & False
            claim, picked = move, move & False
        else:
            # An action that ends at once (zero duration) is "the next moment some arm finishes
            # an action" for the arms already waiting at this instant: they wake, decide again.
            instant = move & (end <= self.now * (1 + TIE_RTOL) + TIE_RTOL)
            picked = move if failed is None else move & ~failed
            claim = picked
        waiting = (self.waiting & ~instant[:, None]) | (sel & (active & ~move)[:, None])
        self.claimed = self.claimed | ((self._target_ids[0] == action[:, None]) & claim[:, None])
        self.log_arm[:, self.t] = w(active, k, -1)
        logged = action if failed is None else w(failed & move, action + n + 1, action)
        self.log_action[:, self.t] = w(active, logged, -1)
        self.log_time[:, self.t] = self.now
        self.t += 1
        if self.open_ended:
            new_ms = self.makespan
        else:
            new_ms = w(move, xp.maximum(self.makespan, end), self.makespan)
        reward = self.makespan - new_ms
        self.makespan = new_ms
        self.n_left = self.n_left - ops.to_long(picked)
        self._advance(arms, waiting, active, self.n_left == 0)
        return reward

    def finish(self, end: Tensor, failed: Tensor) -> Tensor:
        """End open-ended moves (``open_ended=True``); return the reward (B,).

        A physics backend cannot know a move's duration when the arm decides, so with
        ``open_ended`` every move stays *pending* (busy, in the zone it occupies) until the
        backend reports it here: ``end`` (B, m) is the time each arm's pending move ended
        (``inf``: still going), ``failed`` (B, m) marks the moves the physics rejected (the
        arm is back where the move began, the target is free again, and the log keeps the move
        as action ``n + 1 + target``). Time then advances to the earliest reported end, as
        :meth:`step` does for analytic ends, and the arms that waited wake up.
        """
        ops, xp, n = self.ops, self.xp, self.n
        w = xp.where
        fin = self.pending & xp.isfinite(end)
        bad = fin & failed
        arms = ops.copy(self.arms)
        arms[..., 5] = w(fin, end, arms[..., 5])
        arms[..., :3] = w(bad[..., None], self.origin, arms[..., :3])
        hit = (self.current[:, :, None] == self._target_ids) & bad[:, :, None]
        self.claimed = self.claimed & ~hit.any(1)
        # The same move in the same world fails the same way: the target is not offered to
        # that arm again until some move of the instance succeeds (the world has changed).
        success = (fin & ~failed).any(1)
        self.blocked = (self.blocked & ~success[:, None, None]) | hit
        cols = ops.arange(self.log_action.shape[1])[None, None, :]
        relabel = ((self.pending_col[:, :, None] == cols) & bad[:, :, None]).any(1)
        self.log_action = w(relabel, self.log_action + n + 1, self.log_action)
        self.pending = self.pending & ~fin
        self.n_left = self.n_left - ops.to_long(fin & ~failed).sum(1)
        new_ms = xp.maximum(self.makespan, xp.amax(w(fin, end, -self._inf), 1))
        reward = self.makespan - new_ms
        self.makespan = new_ms
        # A move that ended at this very instant is still "the next moment some arm finishes an
        # action" for the arms that already waited (as for zero-duration moves in step()).
        instant = fin & (end <= self.now[:, None] * (1 + TIE_RTOL) + TIE_RTOL)
        waiting = self.waiting & ~instant.any(1)[:, None]
        self._advance(arms, waiting, ~self.done, self.n_left == 0)
        return reward

    def set_margin(self, margin: Tensor) -> None:
        """Change the instances' margins (B,) between decisions, e.g. a physics backend that keeps
        a larger clearance than the instance's and relaxes it where that would deadlock."""
        self.margin = self.ops.asarray(margin)
        self._zero_margin = not bool((self.ops.numpy(self.margin) != 0).any())
        self._masks = self._zones = None

    def truncate(self, rows: Tensor) -> None:
        """End the rows ``rows`` (B,) bool as truncated: a backend gave up on them."""
        self.truncated = self.truncated | (rows & ~self.done)
        self.done = self.done | rows
        self._masks = self._zones = None

    def idle_undecided(self) -> Tensor:
        """(B,) bool: some arm can decide now. False with moves pending: the physics must run."""
        busy = self.zones()[0]
        return (~busy & ~self.waiting).any(1) & ~self.done

    def _advance(self, arms: Tensor, waiting: Tensor, active: Tensor, finished: Tensor) -> None:
        """End the instant once no idle arm is undecided; the arms that waited wake up.

        Actions ending within TIE_RTOL of the next instant end *at* it: float rounding (which
        differs between backends) must not decide who is idle at the same instant. Pending
        moves (open-ended) end only through :meth:`finish`, so they hold time still.
        """
        xp = self.xp
        w = xp.where
        clock = arms[..., 5]
        asleep = waiting | self.pending if self.open_ended else waiting
        tmin = self.ops.amin(w(asleep, self._inf, clock), 1)
        advance = (tmin > self.now) & active & ~finished
        never = xp.isinf(tmin)
        stuck = advance & never
        if self.open_ended:
            stuck = stuck & ~self.pending.any(1)
        go = advance & ~never
        self.now = w(go, tmin, self.now)
        now = self.now[:, None]
        woke = waiting & go[:, None]
        arrive = go[:, None] & (woke | (clock <= now + TIE_RTOL * (abs(now) + 1.0)))
        if self.open_ended:
            arrive = arrive & ~self.pending
        arms[..., 5] = clock = w(arrive, now, clock)
        self.arms = arms
        self.waiting = waiting & ~woke
        self.actor = w(asleep & ~woke, self._inf, clock).argmin(1)
        self.truncated = self.truncated | stuck
        self.done = self.done | finished | stuck
        self._masks = self._zones = None

    # ------------------------------------------------------------------ one instance, on floats

    #: Switch off on an instance (``sim._fast = False``) to run one instance through the batched
    #: code: tests compare the two paths step by step, bit for bit.
    _fast = True

    def _one_ready(self) -> bool:
        """Whether this simulator takes the batch-of-one path: numpy, B = 1, float64, analytic.

        With one instance each numpy call costs more than the arithmetic it does (about 150
        calls per decision), so :meth:`_step_one`, :meth:`_zones_one` and :meth:`_masks_one`
        do the batched code's operations on Python floats, in the same order (IEEE float64
        gives the same bits), and leave the same arrays. ``tests/test_simulator.py`` replays
        random episodes on both paths and compares every array after every decision.
        """
        one = self._one
        if one is None:
            ok = self._fast and self.backend == "numpy" and self.B == 1 and not self.open_ended
            if ok and self.dtype == np.float64:
                one = (self.targets[0].tolist(), float(self.velocity[0]),
                       float(self.grasp_time[0]), self._tz[0, 0])  # fmt: skip
            else:
                one = ()
            self._one = one
        return bool(one)

    def _step_one(self, action: Tensor, arm: Tensor | None) -> Tensor | None:
        """:meth:`step` of the one instance (None: out of range or log full, use the batched)."""
        a = int(action[0])
        k = int(self.actor[0] if arm is None else arm[0])
        n, m, t = self.n, self.m, self.t
        if not (0 <= a <= n and 0 <= k < m) or t >= self.log_arm.shape[1]:
            return None
        targets, v, g, _ = self._one
        now, ms = float(self.now[0]), float(self.makespan[0])
        arms = self.arms[0].tolist()
        waiting = self.waiting[0].tolist()
        done = bool(self.done[0])
        n_left = int(self.n_left[0])
        reward = 0.0
        self.log_time[0, t] = now
        if done:
            self.log_arm[0, t] = self.log_action[0, t] = -1
        else:
            self.log_arm[0, t], self.log_action[0, t] = k, a
            if a < n:
                p, q = arms[k], targets[a]
                x, y, z = q[0] - p[0], q[1] - p[1], q[2] - p[2]
                end = now + math.sqrt(x * x + y * y + z * z) / v + g  # action_end's order
                pz, qz = p[2], q[2]
                arms[k] = [q[0], q[1], qz, min(pz, qz), max(pz, qz), end]
                current = self.current.copy()
                current[0, k] = a
                self.current = current
                claimed = self.claimed.copy()
                claimed[0, a] = True
                if self._tz_for is self.claimed:  # keep _masks_one's open heights up to date
                    self._tz_open = self._tz_open.copy()
                    self._tz_open[a] = np.nan
                    self._tz_for = claimed
                self.claimed = claimed
                if end <= now * (1 + TIE_RTOL) + TIE_RTOL:  # an instant action wakes the waiters
                    waiting = [False] * m
                new_ms = max(ms, end)
                reward = ms - new_ms
                ms = new_ms
                n_left -= 1
                self.n_left = np.array([n_left])
            else:
                waiting[k] = True
                reward = ms - ms
        self.t = t + 1
        # _advance, on the one instance.
        inf = math.inf
        clock = [r[5] for r in arms]
        tmin = min(inf if w_ else c for w_, c in zip(waiting, clock, strict=True))
        finished = n_left == 0
        advance = tmin > now and not done and not finished
        stuck = advance and tmin == inf
        if advance and not stuck:
            now = tmin
            near = now + TIE_RTOL * (abs(now) + 1.0)
            for j in range(m):
                if waiting[j] or clock[j] <= near:
                    clock[j] = arms[j][5] = now
            waiting = [False] * m
        asleep = [inf if w_ else c for w_, c in zip(waiting, clock, strict=True)]
        self.arms = np.array([arms])
        self.waiting = np.array([waiting])
        self.now = np.array([now])
        self.makespan = np.array([ms])
        self.actor = np.array([asleep.index(min(asleep))])  # argmin: the first of the earliest
        if stuck:
            self.truncated = np.array([True])
        if finished or stuck:
            self.done = np.array([True])
        self._masks = self._zones = None
        return np.array([reward])

    def _zones_one(self) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`zones` of the one instance (its lists kept for :meth:`_masks_one`)."""
        now = float(self.now[0])
        busy, lo, hi = [], [], []
        for x in self.arms[0].tolist():
            b = x[5] > now
            busy.append(b)
            lo.append(x[3] if b else x[2])
            hi.append(x[4] if b else x[2])
        lohi = np.array([[lo], [hi]])  # one array, two (1, m) views
        zones = np.array([busy]), lohi[0], lohi[1]
        self._zone_lists = zones, busy, lo, hi
        return zones

    def _masks_one(self) -> tuple[Tensor, Tensor]:
        """:meth:`masks` of the one instance: each idle arm's window, one row compare each."""
        zones = self.zones()
        kept = self._zone_lists
        if kept is not None and kept[0] is zones:
            _, busy, lo, hi = kept
        else:
            busy, lo, hi = (x[0].tolist() for x in zones)
        m, inf = self.m, math.inf
        done = bool(self.done[0])
        idle = [not (b or w_ or done) for b, w_ in zip(busy, self.waiting[0].tolist(), strict=True)]
        legal = np.zeros((1, m, self.n), dtype=bool)
        ready = [False] * m
        if any(idle):
            if self._tz_for is not self.claimed:  # claimed heights become NaN, as in masks()
                self._tz_open = np.where(self.claimed[0], np.nan, self._one[3])
                self._tz_for = self.claimed
            tz, margin = self._tz_open, float(self.margin[0])
            for j in range(m):
                if not idle[j]:
                    continue
                below = hi[j - 1] if j > 0 else -inf
                above = lo[j + 1] if j < m - 1 else inf
                row = legal[0, j]
                if self._zero_margin:
                    np.greater(tz, below, out=row)
                    row &= above > tz
                else:
                    np.greater(tz - below, margin, out=row)
                    row &= (above - tz) > margin
                ready[j] = bool(row[row.argmax()])  # row.any(), without its dispatch
        moving = [b or r for b, r in zip(busy, ready, strict=True)]
        count = sum(moving)
        wait_ok = [
            i and (not r or count - mv > 0) for i, r, mv in zip(idle, ready, moving, strict=True)
        ]
        return legal, np.array([wait_ok])

    # ------------------------------------------------------------------ the single policy

    def pair_mask(self) -> Tensor:
        """(B, m * n + 1) for the thesis's single policy: action ``k * n + j`` starts idle,
        undecided arm k on target j; the last, WAIT, makes every undecided arm wait, which is
        legal when some arm is busy (or when no pair is legal: a deadlock, margin > 0 only).
        Done rows have no legal action."""
        legal, _ = self.masks()
        busy = self.zones()[0].any(1)
        pairs = legal.reshape(self.B, -1)
        wait = (busy | ~pairs.any(1)) & ~self.done
        return self.ops.cat([pairs, wait[:, None]], 1)

    def step_pair(self, action: Tensor) -> Tensor:
        """Apply single-policy actions (see :meth:`pair_mask`); return the reward (B,).

        WAIT is one step per undecided arm (at most m), each skipping the rows that are done
        with their instant; a pair is one step with ``arm=k``."""
        n, w = self.n, self.xp.where
        wait = action == self.m * n
        t0 = self.ops.copy(self.now)
        reward = self.step(w(wait, n, action % n), w(wait, self.actor, action // n))
        more = self.idle_undecided if self.open_ended else lambda: ~self.done  # pending: hold
        rows = wait & more() & (self.now == t0)
        while bool(rows.any()):
            reward = reward + self.step(self.ops.full((self.B,), n, self.ops.long), rows=rows)
            rows = rows & more() & (self.now == t0)
        return reward

    # ------------------------------------------------------------------ checks (host side)

    def check(self, action: Tensor, arm: Tensor | None = None) -> None:
        """Raise ValueError naming instance, arm, action and why, if any action is illegal."""
        k = self.actor if arm is None else arm
        mask = self.action_mask(k)
        a = self.ops.to_long(action)
        in_range = (a >= 0) & (a <= self.n)
        ok = (in_range & mask[self._ar, self.xp.clip(a, 0, self.n)]) | self.done
        bad = self.ops.flatnonzero(~ok)
        if bad:
            b = bad[0]
            raise ValueError(self.explain(b, int(k[b]), int(a[b])))

    def explain(self, b: int, arm: int, action: int) -> str:
        """A readable reason why ``action`` of ``arm`` is illegal in instance ``b`` now."""
        n, now = self.n, float(self.now[b])
        head = f"instance {b}: arm {arm}: action {action}"
        if not 0 <= arm < self.m:
            return f"instance {b}: arm {arm} does not exist (arms 0..{self.m - 1})"
        if not 0 <= action <= n:
            return f"{head} is out of range (targets 0..{n - 1}, WAIT = {n})"
        busy, lo, hi = (x[b] for x in self.zones())
        legal, wait_ok = (x[b] for x in self.masks())
        if bool(self.done[b]):
            return f"{head}: the episode is over"
        if bool(busy[arm]):
            return (
                f"{head}: the arm is busy until t={float(self.clock[b, arm]):.6g} (now {now:.6g})"
            )
        if bool(self.waiting[b, arm]):
            return f"{head}: the arm already chose WAIT at t={now:.6g}"
        if action == n:
            if bool(wait_ok[arm]):
                return f"{head}: WAIT is legal"
            targets = self.ops.flatnonzero(legal[arm])
            return (
                f"{head} (WAIT) is illegal: no other arm is busy and no other idle arm has a legal "
                f"target, so this arm must take one of its legal targets {targets}"
            )
        if bool(self.claimed[b, action]):
            taken = self.ops.flatnonzero(self.log_action[b, : self.t] == action)
            who = int(self.log_arm[b, taken[0]])
            return f"{head}: target {action} was already taken by arm {who}"
        z = float(self.pos[b, arm, 2])
        tz = float(self.targets[b, action, 2])
        zl, zh = min(z, tz), max(z, tz)
        margin = float(self.margin[b])
        for c in range(self.m):
            if c == arm:
                continue
            cl, ch = float(lo[c]), float(hi[c])
            if max(zl - ch, cl - zh) <= margin:
                return (
                    f"{head}: target {action}'s zone [{zl:.6g}, {zh:.6g}] is within margin "
                    f"{margin:g} of arm {c}'s zone [{cl:.6g}, {ch:.6g}] at t={now:.6g}"
                )
        return f"{head} is legal"

    # ------------------------------------------------------------------ views

    def decisions(self, b: int) -> list[tuple[int, int, float]]:
        """Instance b's decisions so far, in order: (arm, action, time); action n is WAIT.

        For logs and replays: unlike a plan, this keeps the waits.
        """
        np_ = self.ops.numpy
        arm = np_(self.log_arm[b, : self.t])
        act = np_(self.log_action[b, : self.t])
        when = np_(self.log_time[b, : self.t])
        return [
            (int(k), int(a), float(t)) for k, a, t in zip(arm, act, when, strict=True) if k >= 0
        ]

    def picks_per_arm(self) -> Tensor:
        """(B, m) long: how many targets each arm has started so far."""
        a, act = self.log_arm[:, : self.t], self.log_action[:, : self.t]
        moved = (act >= 0) & (act < self.n)
        return ((a[:, :, None] == self._arm_ids[:, None, :]) & moved[:, :, None]).sum(1)

    def actor_position(self) -> Tensor:
        """(B, 3): where the arm that decides now stands."""
        return self.pos[self._ar, self.actor]

    def target_status(self) -> tuple[Tensor, Tensor, Tensor]:
        """(free, being_picked, picked) bool (B, n)."""
        claimed = self.claimed
        busy = self.zones()[0]
        on = self.xp.where(busy, self.current, self.n)  # (B, m): target of each busy arm
        picking = (on[:, :, None] == self._target_ids).any(1)
        return ~claimed, picking, claimed & ~picking

    def _features(self) -> Tensor:
        """The (B, m, obs_dim) buffer of :meth:`observations`, filled in for this decision.

        The layout is :mod:`marl_harvest.sim.features`. The static columns (coordinates, who
        observes) are written once; each decision writes only the target flags, the arm
        features and the time, the same values into every arm's row, through (B, m, n, 6) and
        (B, m, m, 6) views of the buffer. Callers copy it.
        """
        B, m, n, ops = self.B, self.m, self.n, self.ops
        buf = self._obs_buf
        if buf is None:
            buf = ops.zeros((B, m, feat.observation_dim(n, m)))
            at = feat.observation_slices(n, m)
            tv = buf[:, :, at["targets"]].reshape(B, m, n, feat.TARGET_FEATURES)
            av = buf[:, :, at["arms"]].reshape(B, m, m, feat.ARM_FEATURES)
            tv[..., feat.TARGET_XYZ] = self.targets[:, None]
            buf[:, :, at["me"]] = self._eye[None]
            self._obs_buf, self._obs_views, self._obs_for = buf, (tv, av, at["now"]), None
        zones = self.zones()
        if self._obs_for is not zones and self._one_ready():
            self._features_one(zones)
            self._obs_for = zones
        if self._obs_for is not zones:  # the zones are recomputed once per decision
            tv, av, now = self._obs_views
            free, picking, picked = self.target_status()
            tv[..., feat.TARGET_FREE] = free[:, None, :]
            tv[..., feat.TARGET_BEING_PICKED] = picking[:, None, :]
            tv[..., feat.TARGET_PICKED] = picked[:, None, :]
            _, lo, hi = zones
            av[..., feat.ARM_XYZ] = self.pos[:, None]
            av[..., feat.ARM_ZONE_LOW] = lo[:, None, :]
            av[..., feat.ARM_ZONE_HIGH] = hi[:, None, :]
            busy_until = self.xp.maximum(self.clock, self.now[:, None])
            av[..., feat.ARM_BUSY_UNTIL] = busy_until[:, None, :]
            buf[:, :, now] = self.now[:, None, None]
            self._obs_for = zones
        return buf

    def _features_one(self, zones: tuple[Tensor, Tensor, Tensor]) -> None:
        """:meth:`_features` of the one instance: arm 0's row, then copied to the other rows."""
        tv, av, now_at = self._obs_views
        n, buf = self.n, self._obs_buf
        busy, lo, hi = zones
        kept = self._zone_lists
        if kept is None or kept[0] is not zones:
            kept = None
        claimed = self.claimed[0]
        picking = np.zeros(n, dtype=bool)
        busy_l = busy[0].tolist() if kept is None else kept[1]
        for b, c in zip(busy_l, self.current[0].tolist(), strict=True):
            if b and c < n:  # the target of each busy arm
                picking[c] = True
        t = tv[0, 0]
        t[:, feat.TARGET_FREE] = ~claimed
        t[:, feat.TARGET_BEING_PICKED] = picking
        t[:, feat.TARGET_PICKED] = claimed & ~picking
        a, arms, now = av[0, 0], self.arms[0], self.now[0]
        if kept is not None and _ARM_ORDER:
            t_now = float(now)  # one write of the whole block, from the zones' lists
            a[:] = [
                [x[0], x[1], x[2], lo_, hi_, x[5] if x[5] > t_now else t_now]
                for x, lo_, hi_ in zip(arms.tolist(), kept[2], kept[3], strict=True)
            ]
        else:
            a[:, feat.ARM_XYZ] = arms[:, :3]
            a[:, feat.ARM_ZONE_LOW] = lo[0]
            a[:, feat.ARM_ZONE_HIGH] = hi[0]
            a[:, feat.ARM_BUSY_UNTIL] = np.maximum(arms[:, 5], now)
        shared = feat.shared_prefix(n, self.m)[0]  # the targets and arms blocks
        buf[0, 1:, shared] = buf[0, 0, shared]
        buf[0, :, now_at] = now

    def observations(self) -> Tensor:
        """(B, m, obs_dim) float: what each arm sees (the same layout for every arm), as
        :mod:`marl_harvest.sim.features` describes and :func:`split_observation` splits it."""
        return self.ops.copy(self._features())

    def state(self) -> Tensor:
        """(B, state_dim) float: the global state for a centralised critic.

        Targets and arms as in the observation, arms waiting (m), one-hot of the actor (m),
        now: :mod:`marl_harvest.sim.features`, split by :func:`split_state`.
        """
        shared, rest = feat.shared_prefix(self.n, self.m)
        f = self.ops.to_float
        own = {"waiting": f(self.waiting), "actor": self._eye[self.actor], "now": self.now[:, None]}
        return self.ops.cat([self._features()[:, 0, shared], *(own[name] for name in rest)], 1)

    def plans(self, solve_time_s: float | Sequence[float] = 0.0) -> list[Plan]:
        """The plan of each instance so far (routes in pick order, with start times)."""
        np_ = self.ops.numpy
        arm = np_(self.log_arm[:, : self.t])
        act = np_(self.log_action[:, : self.t])
        when = np_(self.log_time[:, : self.t])
        ms = np_(self.makespan)
        times = [solve_time_s] * self.B if isinstance(solve_time_s, int | float) else solve_time_s
        out = []
        for b in range(self.B):
            routes: list[list[Pick]] = [[] for _ in range(self.m)]
            for i in np.flatnonzero((act[b] >= 0) & (act[b] < self.n)):
                routes[arm[b, i]].append(Pick(int(act[b, i]), float(when[b, i])))
            out.append(Plan(routes=routes, makespan=float(ms[b]), solve_time_s=float(times[b])))
        return out
