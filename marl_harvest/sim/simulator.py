"""The rules of docs/rules.md §3–5, once: a state machine over a batch of instances.

Every environment, baseline, policy and backend drives this class; none keeps a
copy of the rules. One ``HarvestSim`` holds ``B`` instances with the same number
of arms ``m`` and targets ``n`` (velocity, grasp time, margin and homes may differ
per instance) and advances all of them with one call of a per-row kernel
(:mod:`marl_harvest.sim.kernel`) per decision.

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
* With ``margin > 0`` the arms can stall (no arm busy, no arm with a legal target while
  targets remain). Then one arm's WAIT is a *yield* (docs/rules.md §5): it slides along its
  rail to make room for the taker of the lowest unpicked target (``yields()`` says where).
  Only a stall no yield can break (an instance built around the checks) ends the episode
  with ``truncated`` set and an incomplete plan.
* A zero-duration action (target at the arm's point, ``g = 0``) ends at the instant
  it starts: the arm is idle and undecided again, and the arms that already chose WAIT
  at this instant wake up (it is "the next moment some arm finishes an action").

Outcomes (docs/rules.md §8): built with ``outcomes`` (per row, apple and attempt: whether the
grasp fails and the factor on its duration), a pick is an attempt that takes its realised time
and may leave the apple on the tree; observations show nominal ends (``shown``), the log keeps
realised ends and failures (``trace``), and ``nominal_view`` is the state as a planner knows it.
Without outcomes every array and result is what it was before, to the bit.

``dtype`` float64 (default) gives plans that pass the validator; float32 is faster
and fine for training rollouts, but its start times are too coarse for the validator's
1e-9 tolerance. ``backend="torch"`` (default) holds torch tensors; ``backend="numpy"`` numpy
arrays, which costs less per call for the batch-of-one environments (see
:mod:`marl_harvest.sim.backend`). Tensors on another device than the CPU work too, copied to
the host and back at every decision (slowly). Parity tests run both backends.

One implementation. The rules are the per-row loops of :mod:`marl_harvest.sim.kernel`
(compiled with numba where it is installed), which update this class's arrays in place:
numpy arrays, or CPU tensors through their ``.numpy()`` views, without a copy. The same code
runs one instance (the environments, the exact solver, plan replays) and a batch of
thousands (training); row b of a batch is exactly that instance run alone, to the bit. The
state arrays are updated in place by every decision: copy what you keep (``snapshot``).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import Any, cast

import numpy as np
import torch

from marl_harvest.errors import HarvestError
from marl_harvest.problem import Instance, Outcomes, Pick, Plan, Yield, yield_step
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
from marl_harvest.traces import Attempt, Slide, Trace

Tensor = Array  # a torch.Tensor or a np.ndarray, by backend


def YIELD(n: int) -> int:  # noqa: N802 (a constant of n)
    """The decision log's code of a yield (targets are 0..n-1, WAIT n, refused moves
    n + 1 + target, a refused yield YIELD(n) + n + 1)."""
    return 2 * n + 1


#: Relative tolerance under which two action ends count as the same instant (far below the
#: validator's 1e-9, so plans stay valid).
TIE_RTOL = 1e-12


@cache
def _kernel() -> Any:
    """:mod:`marl_harvest.sim.kernel`, imported with the first simulator: numba's import costs
    a noticeable part of a second, which commands that simulate nothing do not pay."""
    from marl_harvest.sim import kernel

    return kernel


class HarvestSim:
    """B harvesting episodes advanced in lock-step. Build with :meth:`from_instances`."""

    B: int  # instances (rows)
    n: int  # targets per instance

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
        rail: Tensor | None = None,
        outcomes: tuple[np.ndarray, np.ndarray] | None = None,
        retry_at_once: bool = False,
    ) -> None:
        self.ops = ops = get_ops(backend, dtype, device)
        self._k = _kernel()
        self.open_ended = open_ended
        self.backend = backend
        self.xp = torch if backend == "torch" else np  # where, clip (outside the kernels)
        self.dtype = ops.float
        self.B, self.n, _ = targets.shape
        self.m = homes.shape[1]
        self.targets = ops.asarray(targets)
        self.homes = ops.asarray(homes)
        self.velocity = ops.asarray(velocity)
        self.grasp_time = ops.asarray(grasp_time)
        self.margin = ops.asarray(margin)
        # (B, 2): each instance's rail span (docs/rules.md §2), unbounded unless given.
        span = np.tile([-np.inf, np.inf], (self.B, 1)) if rail is None else rail
        self.rail = ops.asarray(span)
        self._tz = ops.copy(self.targets[..., 2])  # (B, n) targets' heights, contiguous
        # docs/rules.md §8: per row, apple and attempt, whether the grasp fails and the factor on
        # its duration (B, n, A); absent: one attempt per apple, at its nominal time.
        self.has_outcomes = outcomes is not None
        self.retry_at_once = bool(retry_at_once)
        fail, factor = (
            (np.zeros((self.B, self.n, 1), bool), np.ones((self.B, self.n, 1)))
            if outcomes is None
            else outcomes
        )
        if np.shape(fail) != np.shape(factor) or np.shape(fail)[:2] != (self.B, self.n):
            raise HarvestError(
                f"HarvestSim: outcomes of shape {np.shape(fail)} and {np.shape(factor)}; expected "
                f"({self.B}, {self.n}, attempts) each"
            )
        self.outcome_failed = ops.asarray(np.ascontiguousarray(fail, bool), ops.bool)
        self.outcome_factor = ops.asarray(np.ascontiguousarray(factor, np.float64))
        self._eye = ops.asarray(np.eye(self.m))
        self._arm_ids = ops.arange(self.m)[None, :]
        # The kernels' floating constants in the simulator's dtype (a float32 simulator
        # computes in float32): TIE_RTOL, 1 + TIE_RTOL and 1.
        f = self._host_float = ops.np_float
        self._consts = (f.type(TIE_RTOL), f.type(1 + TIE_RTOL), f.type(1.0))
        self._batch_size(self.B)
        self.reset()

    def _batch_size(self, B: int) -> None:
        """The helpers that depend on the batch size only."""
        self.B = B
        self._ar = self.ops.arange(B)
        self._no_rows = np.zeros(B, bool)  # placeholders for step()'s absent arguments
        self._no_float = np.zeros(B, self._host_float)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_instances(
        cls,
        instances: Sequence[Instance],
        backend: str = "torch",
        dtype: Any = None,
        device: str | torch.device = "cpu",
        open_ended: bool = False,
        outcomes: Sequence[Outcomes] | None = None,
        retry_at_once: bool = False,
    ) -> HarvestSim:
        """``outcomes``: one :class:`~marl_harvest.problem.Outcomes` per instance (docs/rules.md
        §8, e.g. ``draw_outcomes``); None: every grasp succeeds at its nominal time.
        ``retry_at_once``: an arm whose grasp failed must retry that apple next (the hindsight
        search's class of plans, and open-loop execution)."""
        if not instances:
            raise HarvestError("HarvestSim needs at least one instance")
        n, m = instances[0].n_targets, instances[0].n_arms
        for i, inst in enumerate(instances):
            if inst.n_targets != n or inst.n_arms != m:
                raise HarvestError(
                    f"instance {i}: has {inst.n_arms} arms and {inst.n_targets} targets; a batch "
                    f"needs the same shape as instance 0 ({m} arms, {n} targets)"
                )

        tables = None
        if outcomes is not None:
            if len(outcomes) != len(instances):
                raise HarvestError(
                    f"HarvestSim: {len(outcomes)} outcome tables for {len(instances)} instances"
                )
            depth = max(o.failed.shape[1] for o in outcomes)
            fail = np.zeros((len(instances), n, depth), bool)
            factor = np.ones((len(instances), n, depth))
            for i, o in enumerate(outcomes):
                if o.failed.shape[0] != n:
                    raise HarvestError(
                        f"instance {i}: outcomes for {o.failed.shape[0]} apples, it has {n}"
                    )
                a = o.failed.shape[1]
                fail[i, :, :a], factor[i, :, :a] = o.failed, o.factor
            tables = (fail, factor)
        return cls(
            targets=np.stack([i.targets for i in instances]),
            homes=np.stack([i.homes for i in instances]),
            velocity=np.array([i.velocity for i in instances]),
            grasp_time=np.array([i.grasp_time for i in instances]),
            margin=np.array([i.margin for i in instances]),
            rail=np.array([i.rail for i in instances]),
            backend=backend,
            dtype=dtype,
            device=device,
            open_ended=open_ended,
            outcomes=tables,
            retry_at_once=retry_at_once,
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
        # docs/rules.md §8: attempts so far per apple; per arm, whether its attempt fails or
        # failed (kernel.FAILING, kernel.MISSED, else 0), and its action's nominal end, which
        # the observations show (a realised end is not known in advance).
        self.attempts = ops.zeros((B, n), ops.long)
        self.miss = ops.zeros((B, m), ops.long)
        self.shown = ops.zeros((B, m))
        # Decision log, one column per step: who decided, what (n = WAIT, -1 = episode over), when.
        # n picks, and at most m waits per instant; instants are time 0, the ends of actions
        # (<= n) and the re-decisions after zero-duration actions (<= n).
        width = self.max_steps = n + m * (2 * n + 1) + 1
        if self.has_outcomes:  # a failed attempt is one more pick, and one more instant
            fails = int(self.ops.numpy(self.outcome_failed).sum((1, 2)).max())
            self.max_steps += fails * (m + 2)  # the bound; the log grows as it is needed
        self.log_arm = ops.full((B, width), -1, ops.long)
        self.log_action = ops.full((B, width), -1, ops.long)
        self.log_time = ops.zeros((B, width))
        self.log_z = ops.zeros((B, width))  # a yield's height (YIELD entries only)
        self.log_end = ops.zeros((B, width))  # when the action ended (realised)
        self.log_missed = ops.zeros((B, width), ops.bool)  # its grasp failed (§8)
        self.t = 0  # decisions so far (the same for every row; done rows log -1)
        self._obs_buf: np.ndarray | None = None  # see _features()
        self._changed()

    #: The attributes that change as the episode goes on (``snapshot`` and ``take`` copy them).
    _DYNAMIC = (
        "arms", "waiting", "current", "now", "makespan", "actor", "done", "truncated", "n_left",
        "claimed", "log_arm", "log_action", "log_time", "log_z", "pending", "origin",
        "pending_col", "blocked", "attempts", "miss", "shown", "log_end", "log_missed",
    )  # fmt: skip
    _STATIC = ("targets", "_tz", "homes", "velocity", "grasp_time", "margin", "rail",
               "outcome_failed", "outcome_factor")  # fmt: skip

    def snapshot(self) -> dict[str, Any]:
        """A copy of the episode state, for search: ``restore`` returns to it."""
        snap = {k: self.ops.copy(getattr(self, k)) for k in self._DYNAMIC}
        snap["t"] = self.t
        return snap

    def restore(self, snap: dict[str, Any]) -> None:
        for k in self._DYNAMIC:
            setattr(self, k, self.ops.copy(snap[k]))
        self.t = snap["t"]
        self._changed()

    def take(self, rows: Tensor) -> HarvestSim:
        """A new simulator holding copies of the given rows (repeats allowed), state included.

        For search and multi-start decoding: e.g. ``sim.take(rows)`` with each row repeated
        once per candidate action, then one batched ``step``.
        """
        new = object.__new__(HarvestSim)
        new.__dict__.update(self.__dict__)
        for k in self._STATIC + self._DYNAMIC:
            setattr(new, k, self.ops.copy(getattr(self, k)[rows]))
        new._batch_size(int(len(rows)))
        new._obs_buf = None
        new._changed()
        return new

    def nominal_view(self) -> HarvestSim:
        """A copy of the episodes as a planner knows them (docs/rules.md §8): outcomes are not
        known in advance, so the copy has none; a busy arm ends at its action's nominal end (at
        once, where it has overrun that); an attempt that will fail looks like a pick."""
        xp = self.xp
        new = self.take(self.ops.arange(self.B))
        new.has_outcomes = False
        busy = new.zones()[0]
        now = new.now[:, None]
        eps = float(np.finfo(self._host_float).eps)
        soon = now + max(1e-9, 8 * eps) * (abs(now) + 1.0)  # later than now in its dtype
        end = xp.where(busy, xp.maximum(new.shown, soon), new.arms[..., 5])
        new.arms[..., 5] = end
        # The makespan so far from what is known: ends that happened, and the nominal ones.
        new.makespan = xp.amax(end, 1)
        failing = new.miss == 1  # kernel.FAILING
        new.n_left = new.n_left - self.ops.to_long(failing).sum(1)
        new.miss = new.miss * 0
        new.done = new.done | (new.n_left == 0)
        new._changed()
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
        self.log_z[at] = 0
        self.log_end[at] = 0
        self.log_missed[at] = False
        self._changed()
        if self._obs_buf is not None:  # the observation buffer's rows, static columns included
            fresh._features()
            self._obs_buf[self.ops.host_arg(at, np.int64)] = fresh._obs_buf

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

    def _changed(self) -> None:
        """The state changed: the decision's zones, masks and observations are out of date."""
        self._decision: tuple[Tensor, Tensor, Tensor, Tensor, Tensor] | None = None
        self._yield_z: np.ndarray | None = None  # host (B, m): see _decide()
        self._obs_fresh = False

    def _run(self, fn: Any, names: tuple[str, ...], *args: Any) -> Any:
        """``fn(*args, *state)``, the state arrays ``names`` updated in place (through host
        views; copied back where the tensors live on another device)."""
        ops, d = self.ops, self.__dict__
        arrays = [ops.host(d[k]) for k in names]
        out = fn(*args, *arrays)
        if not ops.on_host:
            for k, a in zip(names, arrays, strict=True):
                ops.write_back(d[k], a)
        return out

    def _decide(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """(busy, lo, hi, legal, wait_ok) of the current decision, computed once per decision;
        also ``_yield_z`` (host, (B, m)): the height WAIT slides each arm to in a stall, NaN
        where WAIT only waits (docs/rules.md §5)."""
        if self._decision is None:
            B, m, n, h, f = self.B, self.m, self.n, self.ops.host, self._host_float
            busy, lo, hi = np.empty((B, m), bool), np.empty((B, m), f), np.empty((B, m), f)
            legal, wait_ok = np.empty((B, m, n), bool), np.empty((B, m), bool)
            yz = np.empty((B, m), f)
            rail = h(self.rail)
            self._k.decision(
                h(self.arms), h(self.now), h(self.waiting), h(self.done), h(self.claimed),
                h(self.blocked), h(self.pending), h(self._tz), h(self.margin), self.open_ended,
                np.ascontiguousarray(yield_step(h(self.margin))), np.ascontiguousarray(rail[:, 0]),
                np.ascontiguousarray(rail[:, 1]), self.retry_at_once, h(self.miss),
                h(self.current), busy, lo, hi, legal, wait_ok, yz,
            )  # fmt: skip
            fh = self.ops.from_host
            self._decision = (fh(busy), fh(lo), fh(hi), fh(legal), fh(wait_ok))
            self._yield_z = yz
        return self._decision

    def yields(self) -> Tensor:
        """(B, m): where each arm's WAIT would slide it now (a yield, in a stall), NaN where
        WAIT just waits."""
        self._decide()
        return self.ops.from_host(self._yield_z)

    def zones(self) -> tuple[Tensor, Tensor, Tensor]:
        """(busy, lo, hi), each (B, m): busy arms occupy their action's interval, others a point."""
        return self._decide()[:3]

    def masks(self) -> tuple[Tensor, Tensor]:
        """(legal (B, m, n), wait_ok (B, m)) for every arm at the current decision.

        ``legal[b, a, j]``: arm a is idle and undecided, target j is unclaimed, and the zone
        from a's height to j's is more than margin from every other arm's zone. Zones are
        disjoint and ordered by arm at all times (docs/rules.md §4: arms never pass), so only
        the two neighbours can block: j's height must lie more than margin above the zone of
        arm a-1 and more than margin below the zone of arm a+1 (:func:`kernel.decision`).
        ``wait_ok[b, a]``: arm a may WAIT (docs/rules.md §5).
        """
        return self._decide()[3:]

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

        Actions are not checked for legality here (that would need a host sync): call
        :meth:`check` first when they come from outside (the environments do). An action or
        arm out of range raises :class:`HarvestError` and changes nothing.
        """
        if self.t >= self.log_arm.shape[1]:  # steps that skip rows use log columns too: grow
            if self.t >= 64 * self.max_steps:
                raise RuntimeError(f"{self.t} decisions: the actions were not checked")
            ops, grow = self.ops, self.log_arm.shape[1]
            self.log_arm = ops.cat([self.log_arm, ops.full((self.B, grow), -1, ops.long)], 1)
            self.log_action = ops.cat([self.log_action, ops.full((self.B, grow), -1, ops.long)], 1)
            self.log_time = ops.cat([self.log_time, ops.zeros((self.B, grow))], 1)
            self.log_z = ops.cat([self.log_z, ops.zeros((self.B, grow))], 1)
            self.log_end = ops.cat([self.log_end, ops.zeros((self.B, grow))], 1)
            self.log_missed = ops.cat([self.log_missed, ops.zeros((self.B, grow), ops.bool)], 1)
        B, ops, f = self.B, self.ops, self._host_float
        h = ops.host
        a = self._rows_arg(action, np.int64)
        k = h(self.actor) if arm is None else self._rows_arg(arm, np.int64)
        r = self._no_rows if rows is None else self._rows_arg(rows, bool)
        dur = self._no_float if duration is None else self._rows_arg(duration, f)
        bad = self._no_rows if failed is None else self._rows_arg(failed, bool)
        reward = np.empty(B, f)
        self._decide()
        row = self._run(
            self._k.step, self._STEP,
            h(self.targets), h(self.velocity), h(self.grasp_time), a, k, r, dur, bad, self._yield_z,
            rows is not None, duration is not None, failed is not None, self.open_ended,
            self.t, *self._consts, reward, self.has_outcomes, h(self.outcome_failed),
            h(self.outcome_factor),
        )  # fmt: skip
        if row >= 0:
            raise HarvestError(self.explain(row, int(k[row]), int(a[row])))
        self.t += 1
        self._changed()
        return ops.from_host(reward)

    #: The state arrays :func:`kernel.step` and :func:`kernel.finish` update, in their order.
    _STEP = ("arms", "current", "waiting", "claimed", "done", "truncated", "n_left", "now",
             "makespan", "actor", "pending", "origin", "pending_col", "log_arm", "log_action",
             "log_time", "log_z", "attempts", "miss", "shown", "log_end",
             "log_missed")  # fmt: skip
    _FINISH = ("arms", "current", "waiting", "claimed", "blocked", "done", "truncated",
               "n_left", "now", "makespan", "actor", "pending", "origin", "pending_col",
               "log_action", "attempts", "miss", "shown", "log_end", "log_missed")  # fmt: skip

    def _rows_arg(self, x: Any, dtype: Any) -> np.ndarray:
        """A per-row argument as a contiguous (B,) host array of ``dtype``."""
        out = self.ops.host_arg(x, dtype)
        if out.shape != (self.B,):
            try:
                out = np.ascontiguousarray(np.broadcast_to(out, (self.B,)))
            except ValueError:
                raise HarvestError(
                    f"step: expected one value per instance ({self.B}), got shape {out.shape}"
                ) from None
        return out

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
        shape = (self.B, self.m)
        e = np.broadcast_to(self.ops.host_arg(end, self._host_float), shape)
        bad = np.broadcast_to(self.ops.host_arg(failed, bool), shape)
        reward = np.empty(self.B, self._host_float)
        self._run(self._k.finish, self._FINISH, np.ascontiguousarray(e),
                  np.ascontiguousarray(bad), *self._consts, reward)  # fmt: skip
        self._changed()
        return self.ops.from_host(reward)

    def set_margin(self, margin: Tensor) -> None:
        """Change the instances' margins (B,) between decisions, e.g. a physics backend that keeps
        a larger clearance than the instance's and relaxes it where no yield could break a stall."""
        self.margin = self.ops.asarray(margin)
        if self._obs_buf is not None:  # a static column of the observations
            at = feat.observation_slices(self.n, self.m)["margin"]
            self._obs_buf[:, :, at] = self.ops.host(self.margin)[:, None, None]
        self._changed()

    def truncate(self, rows: Tensor) -> None:
        """End the rows ``rows`` (B,) bool as truncated: a backend gave up on them."""
        self.truncated = self.truncated | (rows & ~self.done)
        self.done = self.done | rows
        self._changed()

    def idle_undecided(self) -> Tensor:
        """(B,) bool: some arm can decide now. False with moves pending: the physics must run."""
        busy = self.zones()[0]
        return (~busy & ~self.waiting).any(1) & ~self.done

    # ------------------------------------------------------------------ the single policy

    def pair_mask(self) -> Tensor:
        """(B, m * n + 1) for the thesis's single policy: action ``k * n + j`` starts idle,
        undecided arm k on target j; the last, WAIT, makes every undecided arm wait, which is
        legal when some arm is busy (or when no pair is legal: a stall, where one WAIT yields).
        Done rows have no legal action."""
        legal, _ = self.masks()
        busy = self.zones()[0].any(1)
        pairs = legal.reshape(self.B, -1)
        # One backend per sim: a tensor with tensors, an array with arrays (mypy sees the mix).
        wait = (busy | ~pairs.any(1)) & ~self.done  # type: ignore[operator]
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

    def decisions(self, b: int, raw: bool = False) -> list[tuple[Any, ...]]:
        """Instance b's decisions so far, in order: (arm, action, time); action n is WAIT, or a
        yield where the rules made it one (replaying the decisions repeats it).

        For logs and replays: unlike a plan, this keeps the waits. ``raw``: (arm, code, time,
        z) with the log's own codes (a yield as ``YIELD(n)``, ``z`` its height; NaN for the
        other entries).
        """
        np_ = self.ops.numpy
        arm = np_(self.log_arm[b, : self.t])
        act = np_(self.log_action[b, : self.t])
        when = np_(self.log_time[b, : self.t])
        if raw:
            zs = np.where(act == YIELD(self.n), np_(self.log_z[b, : self.t]), np.nan)
            return [
                (int(k), int(a), float(t), float(z))
                for k, a, t, z in zip(arm, act, when, zs, strict=True)
                if k >= 0
            ]
        act = np.where(act == YIELD(self.n), self.n, act)
        return [
            (int(k), int(a), float(t)) for k, a, t in zip(arm, act, when, strict=True) if k >= 0
        ]

    def trace(self, b: int, meta: dict[str, Any] | None = None) -> Trace:
        """Instance b's attempts so far as a :class:`~marl_harvest.traces.Trace` (docs/rules.md
        §8): every pick with its realised end and whether its grasp failed, and the yields.
        Moves a physics backend rejected are left out (they are not the plan's)."""
        np_, n = self.ops.numpy, self.n
        arm, act = np_(self.log_arm[b, : self.t]), np_(self.log_action[b, : self.t])
        start, end = np_(self.log_time[b, : self.t]), np_(self.log_end[b, : self.t])
        missed, zs = np_(self.log_missed[b, : self.t]), np_(self.log_z[b, : self.t])
        tz = np_(self.targets[b, :, 2])
        z = [float(v) for v in np_(self.homes[b, :, 2])]
        attempts, slides = [], []
        for i in np.flatnonzero((arm >= 0) & ((act < n) | (act == YIELD(n)))):
            k, a = int(arm[i]), int(act[i])
            to = float(tz[a]) if a < n else float(zs[i])
            if a < n:
                attempts.append(Attempt(k, a, float(start[i]), float(end[i]), not bool(missed[i]),
                                        z[k], to))  # fmt: skip
            else:
                slides.append(Slide(k, float(start[i]), float(end[i]), z[k], to))
            z[k] = to
        return Trace(float(self.margin[b]), float(self.makespan[b]), attempts, slides, meta or {},
                     {"arms": self.m, "targets": self.n})  # fmt: skip

    def picks_per_arm(self) -> Tensor:
        """(B, m) long: how many targets each arm has started so far."""
        a, act = self.log_arm[:, : self.t], self.log_action[:, : self.t]
        moved = (act >= 0) & (act < self.n)
        return ((a[:, :, None] == self._arm_ids[:, None, :]) & moved[:, :, None]).sum(1)

    def actor_position(self) -> Tensor:
        """(B, 3): where the arm that decides now stands."""
        return self.pos[self._ar, self.actor]

    def target_status(self) -> tuple[Tensor, Tensor, Tensor]:
        """(free, being_picked, picked) bool (B, n), as the observations show them."""
        at = feat.observation_slices(self.n, self.m)["targets"]
        flags = self._features()[:, 0, at].reshape(self.B, self.n, feat.TARGET_FEATURES)
        return cast(
            "tuple[Tensor, Tensor, Tensor]",
            tuple(
                flags[..., i] > 0
                for i in (feat.TARGET_FREE, feat.TARGET_BEING_PICKED, feat.TARGET_PICKED)
            ),
        )

    def _features(self) -> Tensor:
        """The (B, m, obs_dim) buffer of :meth:`observations`, filled in for this decision.

        The layout is :mod:`marl_harvest.sim.features`. The static columns (coordinates, who
        observes) are written once; :func:`kernel.features` writes the others (target flags,
        arm features, the time) once per decision, the same values into every arm's row.
        Callers copy it.
        """
        B, m, n = self.B, self.m, self.n
        buf = self._obs_buf
        at = feat.observation_slices(n, m)
        if buf is None:
            buf = np.zeros((B, m, feat.observation_dim(n, m)), self._host_float)
            tv = buf[:, :, at["targets"]].reshape(B, m, n, feat.TARGET_FEATURES)
            tv[..., feat.TARGET_XYZ] = self.ops.host(self.targets)[:, None]
            buf[:, :, at["me"]] = np.eye(m)[None]
            buf[:, :, at["margin"]] = self.ops.host(self.margin)[:, None, None]
            self._obs_buf, self._obs_fresh = buf, False
            self._obs = self.ops.from_host(buf)
        if not self._obs_fresh:
            h = self.ops.host
            self._k.features(
                h(self.arms), h(self.now), h(self.pending), self.open_ended, h(self.claimed),
                h(self.current), h(self.shown), buf,
                at["targets"].start, feat.TARGET_FEATURES, feat.TARGET_FREE,
                feat.TARGET_BEING_PICKED, feat.TARGET_PICKED,
                at["arms"].start, feat.ARM_FEATURES, feat.ARM_XYZ.start, feat.ARM_ZONE_LOW,
                feat.ARM_ZONE_HIGH, feat.ARM_BUSY_UNTIL, at["now"].start,
            )  # fmt: skip
            self._obs_fresh = True
            if not self.ops.on_host:
                self._obs = self.ops.from_host(buf)
        return self._obs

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
        own = {"waiting": f(self.waiting), "actor": self._eye[self.actor], "now": self.now[:, None],
               "margin": self.ops.to_float(self.margin)[:, None]}  # fmt: skip
        return self.ops.cat([self._features()[:, 0, shared], *(own[name] for name in rest)], 1)

    def plans(self, solve_time_s: float | Sequence[float] = 0.0) -> list[Plan]:
        """The plan of each instance so far (routes in pick order, with start times; the yields
        of each arm, docs/rules.md §5)."""
        np_, n = self.ops.numpy, self.n
        arm = np_(self.log_arm[:, : self.t])
        act = np_(self.log_action[:, : self.t])
        when = np_(self.log_time[:, : self.t])
        zs = np_(self.log_z[:, : self.t])
        ms = np_(self.makespan)
        times = [solve_time_s] * self.B if isinstance(solve_time_s, int | float) else solve_time_s
        out = []
        missed = np_(self.log_missed[:, : self.t])
        for b in range(self.B):
            routes: list[list[Pick]] = [[] for _ in range(self.m)]
            yields: list[list[Yield]] = [[] for _ in range(self.m)]
            keep = (act[b] >= 0) & (((act[b] < n) & ~missed[b]) | (act[b] == YIELD(n)))
            for i in np.flatnonzero(keep):
                k = arm[b, i]
                if act[b, i] < n:
                    routes[k].append(Pick(int(act[b, i]), float(when[b, i])))
                else:
                    yields[k].append(Yield(len(routes[k]), float(when[b, i]), float(zs[b, i])))
            plan = Plan(routes=routes, makespan=float(ms[b]), solve_time_s=float(times[b]))
            if any(yields):
                plan.yields = yields
            out.append(plan)
        return out
