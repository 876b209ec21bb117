"""The rules of SPEC sections 3 and 4, once, as a batched torch state machine.

Every environment, baseline, policy and backend drives this class; none keeps a
copy of the rules. One ``HarvestSim`` holds ``B`` instances with the same number
of arms ``m`` and targets ``n`` (velocity, grasp time, margin and homes may differ
per instance) and advances all of them with the same tensor operations: no
Python loop over the batch, no ``.item()`` and no Python ``if`` on a tensor in
``step``.

Decision process (SPEC section 4). At each decision one idle arm that has not yet
decided at the current instant (by default the lowest index, which is also the arm
whose clock is earliest) chooses a target or WAIT (action index ``n``). When every
idle arm has decided, time jumps to the next moment an action ends and the arms
that waited wake up. The per-step reward is minus the growth of the makespan so
far, so an episode's return is exactly ``-makespan``.

Choices where SPEC is silent, made explicit here:

* ``step(action, arm=...)`` may name any idle, undecided arm instead of the
  lowest-index one (the thesis's single policy chooses the arm). Zones at one
  instant are disjoint pairwise whichever order the arms decide in, so this
  reaches exactly the plans of SPEC's arm-index order.
* With ``margin > 0`` an instance can deadlock (no arm busy, no arm with a legal
  target while targets remain). The episode then ends with ``truncated`` set and
  an incomplete plan.
* A zero-duration action (target at the arm's point, ``g = 0``) leaves the arm
  idle and undecided at the same instant; it decides again.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from marl_harvest.problem import HarvestError, Instance, Pick, Plan

Tensor = torch.Tensor

#: Target features in observations: x, y, z, free, being picked, picked.
TARGET_FEATURES = 6
#: Arm features: x, y, z, zone low, zone high, busy until.
ARM_FEATURES = 6


class HarvestSim:
    """B harvesting episodes advanced in lock-step. Build with :meth:`from_instances`."""

    def __init__(
        self,
        targets: Tensor,
        homes: Tensor,
        velocity: Tensor,
        grasp_time: Tensor,
        margin: Tensor,
    ) -> None:
        self.B, self.n, _ = targets.shape
        self.m = homes.shape[1]
        self.dtype = targets.dtype
        self.device = targets.device
        dev, dt = self.device, self.dtype
        # Static data. Row n of the padded targets is a dummy slot that WAIT writes into.
        self.targets = targets
        self._targets_pad = torch.cat([targets, torch.zeros(self.B, 1, 3, dtype=dt, device=dev)], 1)
        self.homes = homes
        self.velocity = velocity
        self.grasp_time = grasp_time
        self.margin = margin
        self._ar = torch.arange(self.B, device=dev)
        self._eye = torch.eye(self.m, dtype=torch.bool, device=dev)
        self._inf = torch.tensor(float("inf"), dtype=dt, device=dev)
        self.reset()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_instances(
        cls,
        instances: Sequence[Instance],
        dtype: torch.dtype = torch.float64,
        device: str | torch.device = "cpu",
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

        def t(x: np.ndarray) -> Tensor:
            return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)

        return cls(
            targets=t(np.stack([i.targets for i in instances])),
            homes=t(np.stack([i.homes for i in instances])),
            velocity=t([i.velocity for i in instances]),
            grasp_time=t([i.grasp_time for i in instances]),
            margin=t([i.margin for i in instances]),
        )

    def reset(self) -> None:
        B, m, n, dev, dt = self.B, self.m, self.n, self.device, self.dtype
        self.pos = self.homes.clone()  # (B, m, 3): end point of each arm's last action
        self.zone_lo = self.homes[..., 2].clone()  # (B, m): zone of the current action
        self.zone_hi = self.homes[..., 2].clone()
        self.clock = torch.zeros(B, m, dtype=dt, device=dev)  # when each arm is next idle
        self.waiting = torch.zeros(B, m, dtype=torch.bool, device=dev)
        self.now = torch.zeros(B, dtype=dt, device=dev)
        self.makespan = torch.zeros(B, dtype=dt, device=dev)
        self.actor = torch.zeros(B, dtype=torch.long, device=dev)
        self.done = torch.zeros(B, dtype=torch.bool, device=dev)
        self.truncated = torch.zeros(B, dtype=torch.bool, device=dev)
        self.n_left = torch.full((B,), n, dtype=torch.long, device=dev)
        self.steps = torch.zeros(B, dtype=torch.long, device=dev)
        # Per target (+ the WAIT dummy column n): who picks it, when, in which decision.
        self.claimed = torch.zeros(B, n + 1, dtype=torch.bool, device=dev)
        self.target_arm = torch.full((B, n + 1), -1, dtype=torch.long, device=dev)
        self.target_start = torch.zeros(B, n + 1, dtype=dt, device=dev)
        self.target_end = torch.zeros(B, n + 1, dtype=dt, device=dev)
        self.target_seq = torch.zeros(B, n + 1, dtype=torch.long, device=dev)
        self._masks: tuple[Tensor, Tensor] | None = None

    # ------------------------------------------------------------------ rules

    def zones(self) -> tuple[Tensor, Tensor, Tensor]:
        """(busy, lo, hi), each (B, m): busy arms occupy their action's interval, others a point."""
        z = self.pos[..., 2]
        busy = self.clock > self.now[:, None]
        return busy, torch.where(busy, self.zone_lo, z), torch.where(busy, self.zone_hi, z)

    def masks(self) -> tuple[Tensor, Tensor]:
        """(legal (B, m, n), wait_ok (B, m)) for every arm at the current decision.

        ``legal[b, a, j]``: arm a is idle and undecided, target j is unclaimed and the zone
        from a's height to j's height is more than margin from every other arm's zone.
        ``wait_ok[b, a]``: arm a may WAIT (SPEC section 4).
        """
        if self._masks is None:
            busy, lo, hi = self.zones()
            z = self.pos[..., 2]
            tz = self.targets[..., 2]
            clo = torch.minimum(z[:, :, None], tz[:, None, :])  # (B, a, n)
            chi = torch.maximum(z[:, :, None], tz[:, None, :])
            sep = torch.maximum(
                clo[:, :, None, :] - hi[:, None, :, None], lo[:, None, :, None] - chi[:, :, None, :]
            )  # (B, a, c, n)
            clear = ((sep > self.margin[:, None, None, None]) | self._eye[None, :, :, None]).all(2)
            free = ~self.claimed[:, None, : self.n]
            idle = ~busy & ~self.waiting & ~self.done[:, None]
            can = clear & free
            has = can.any(-1)
            ready = idle & has
            others_busy = busy.sum(1, keepdim=True) - busy.long()
            others_ready = ready.sum(1, keepdim=True) - ready.long()
            wait_ok = idle & (~has | (others_busy > 0) | (others_ready > 0))
            self._masks = (can & idle[:, :, None], wait_ok)
        return self._masks

    def action_mask(self, arm: Tensor | None = None) -> Tensor:
        """(B, n + 1) bool: the legal actions (targets, then WAIT) of ``arm`` (default: actor)."""
        legal, wait_ok = self.masks()
        k = self.actor if arm is None else arm
        return torch.cat([legal[self._ar, k], wait_ok[self._ar, k, None]], 1)

    def step(self, action: Tensor, arm: Tensor | None = None) -> Tensor:
        """Apply one decision per instance; return the reward (B,). Done rows are left as they are.

        Actions are not checked here (that would need a host sync): call :meth:`check` first
        when they come from outside (the environments do).
        """
        ar, n = self._ar, self.n
        k = self.actor if arm is None else arm
        active = ~self.done
        is_wait = (action >= n) | ~active
        idx = torch.where(is_wait, n, action)
        p = self.pos[ar, k]
        q = self._targets_pad[ar, idx]
        dur = torch.linalg.vector_norm(q - p, dim=-1) / self.velocity + self.grasp_time
        end = self.now + dur
        move = ~is_wait
        self.pos[ar, k] = torch.where(move[:, None], q, p)
        self.zone_lo[ar, k] = torch.where(move, torch.minimum(p[:, 2], q[:, 2]), self.zone_lo[ar, k])
        self.zone_hi[ar, k] = torch.where(move, torch.maximum(p[:, 2], q[:, 2]), self.zone_hi[ar, k])
        self.clock[ar, k] = torch.where(move, end, self.clock[ar, k])
        self.waiting[ar, k] = self.waiting[ar, k] | (is_wait & active)
        self.claimed[ar, idx] = True
        self.target_arm[ar, idx] = k
        self.target_start[ar, idx] = self.now
        self.target_end[ar, idx] = end
        self.target_seq[ar, idx] = self.steps
        new_ms = torch.where(move, torch.maximum(self.makespan, end), self.makespan)
        reward = self.makespan - new_ms
        self.makespan = new_ms
        self.n_left = self.n_left - move.long()
        self.steps = self.steps + active.long()
        finished = self.n_left == 0
        # Advance: the instant ends once no idle arm is undecided.
        key = torch.where(self.waiting, self._inf, self.clock)
        tmin = key.min(1).values
        advance = (tmin > self.now) & active & ~finished
        stuck = advance & torch.isinf(tmin)
        new_now = torch.where(advance & ~stuck, tmin, self.now)
        woke = self.waiting & (advance & ~stuck)[:, None]
        self.clock = torch.where(woke, new_now[:, None], self.clock)
        self.waiting = self.waiting & ~woke
        self.now = new_now
        self.actor = torch.where(self.waiting, self._inf, self.clock).argmin(1)
        self.truncated = self.truncated | stuck
        self.done = self.done | finished | stuck
        self._masks = None
        return reward

    # ------------------------------------------------------------------ checks (host side)

    def check(self, action: Tensor, arm: Tensor | None = None) -> None:
        """Raise ValueError naming instance, arm, action and why, if any action is illegal."""
        k = self.actor if arm is None else arm
        mask = self.action_mask(k)
        a = action.to(torch.long)
        in_range = (a >= 0) & (a <= self.n)
        ok = in_range & mask[self._ar, a.clamp(0, self.n)] | self.done
        if bool(ok.all()):
            return
        b = int((~ok).nonzero()[0, 0])
        raise ValueError(self.explain(b, int(k[b]), int(a[b])))

    def explain(self, b: int, arm: int, action: int) -> str:
        """A readable reason why ``action`` of ``arm`` is illegal in instance ``b`` now."""
        n, now = self.n, float(self.now[b])
        head = f"instance {b}: arm {arm}: action {action}"
        if not 0 <= action <= n:
            return f"{head} is out of range (targets 0..{n - 1}, WAIT = {n})"
        busy, lo, hi = (x[b] for x in self.zones())
        legal, wait_ok = (x[b] for x in self.masks())
        if bool(self.done[b]):
            return f"{head}: the episode is over"
        if bool(busy[arm]):
            return f"{head}: the arm is busy until t={float(self.clock[b, arm]):.6g} (now {now:.6g})"
        if bool(self.waiting[b, arm]):
            return f"{head}: the arm already chose WAIT at t={now:.6g}"
        if action == n:
            if bool(wait_ok[arm]):
                return f"{head}: WAIT is legal"
            targets = legal[arm].nonzero().flatten().tolist()
            return (
                f"{head} (WAIT) is illegal: no other arm is busy and no other idle arm has a legal "
                f"target, so this arm must take one of its legal targets {targets}"
            )
        if bool(self.claimed[b, action]):
            who = int(self.target_arm[b, action])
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

    def actor_position(self) -> Tensor:
        """(B, 3): where the arm that decides now stands."""
        return self.pos[self._ar, self.actor]

    def target_status(self) -> tuple[Tensor, Tensor, Tensor]:
        """(free, being_picked, picked) bool (B, n)."""
        claimed = self.claimed[:, : self.n]
        picked = claimed & (self.target_end[:, : self.n] <= self.now[:, None])
        return ~claimed, claimed & ~picked, picked

    def _shared_features(self) -> tuple[Tensor, Tensor]:
        free, picking, picked = self.target_status()
        dt = self.dtype
        tf = torch.cat(
            [self.targets, free[..., None].to(dt), picking[..., None].to(dt), picked[..., None].to(dt)],
            -1,
        )  # (B, n, 6)
        _, lo, hi = self.zones()
        busy_until = torch.maximum(self.clock, self.now[:, None])
        af = torch.cat([self.pos, lo[..., None], hi[..., None], busy_until[..., None]], -1)
        return tf, af  # (B, m, 6)

    def observations(self) -> Tensor:
        """(B, m, obs_dim) float: what each arm sees (see :func:`observation_layout`).

        Targets (x, y, z, free, being picked, picked), then every arm in index order
        (x, y, z, zone lo, zone hi, busy until), then a one-hot of the observing arm, then now.
        """
        tf, af = self._shared_features()
        B, m = self.B, self.m
        shared = torch.cat([tf.reshape(B, -1), af.reshape(B, -1)], 1)
        return torch.cat(
            [
                shared[:, None, :].expand(B, m, shared.shape[1]),
                self._eye.to(self.dtype)[None].expand(B, m, m),
                self.now[:, None, None].expand(B, m, 1),
            ],
            2,
        )

    def state(self) -> Tensor:
        """(B, state_dim) float: the global state for a centralised critic.

        Targets (6 features), arms (6 features), arms waiting (m), one-hot of the actor (m), now.
        """
        tf, af = self._shared_features()
        dt = self.dtype
        actor = torch.nn.functional.one_hot(self.actor, self.m).to(dt)
        return torch.cat(
            [tf.reshape(self.B, -1), af.reshape(self.B, -1), self.waiting.to(dt), actor, self.now[:, None]],
            1,
        )

    def plans(self, solve_time_s: float | Sequence[float] = 0.0) -> list[Plan]:
        """The SPEC plan of each instance so far (routes in pick order, with start times)."""
        arm = self.target_arm[:, : self.n].cpu().numpy()
        start = self.target_start[:, : self.n].cpu().numpy()
        seq = self.target_seq[:, : self.n].cpu().numpy()
        ms = self.makespan.cpu().numpy()
        times = [solve_time_s] * self.B if isinstance(solve_time_s, int | float) else solve_time_s
        out = []
        for b in range(self.B):
            routes = []
            for k in range(self.m):
                js = np.flatnonzero(arm[b] == k)
                js = js[np.argsort(seq[b, js], kind="stable")]
                routes.append([Pick(int(j), float(start[b, j])) for j in js])
            out.append(Plan(routes=routes, makespan=float(ms[b]), solve_time_s=float(times[b])))
        return out


def observation_dim(n: int, m: int) -> int:
    return TARGET_FEATURES * n + ARM_FEATURES * m + m + 1


def state_dim(n: int, m: int) -> int:
    return TARGET_FEATURES * n + ARM_FEATURES * m + 2 * m + 1
