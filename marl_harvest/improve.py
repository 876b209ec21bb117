"""Self-improvement (``train --algo improve``): the policy imitates the best plan found so far
for each of its training instances.

Each update, for each instance (drawn from a finite pool per size, so an instance comes back,
and its best plan with it; :func:`pool_instance`):

1. **Proposals.** The policy's own sampled rollouts (the update's ``--pomo`` copies, on the
   instance's symmetric images) give the best of them; with ``--improve-evals E`` the local
   search of the anytime planner (:func:`~marl_harvest.solvers.policy_search.polish`, E
   evaluations: deterministic, no clock) polishes it, starting from the better of it and the
   plan kept so far.
2. **The buffer** (:class:`PlanBuffer`) keeps the best plan per instance. A proposal enters it
   only if the independent validator
   (:func:`~marl_harvest.problem.validate`) finds nothing wrong with it.
3. **Imitation.** The simulator follows the kept plan on the same images
   (:class:`~marl_harvest.sim.PlanTeacher`): what the policy sees at each of the plan's decisions
   (observation, mask, and the plan's action, WAIT and yields included) is recorded, and the
   loss is the cross-entropy of those actions. A row is left out when the simulator could not
   follow its plan (an illegal or missing pick), or ended at another makespan than the plan's,
   or the plan it made by following (yields included) fails the validator on the instance: the
   loop never trains on an invalid plan (:func:`imitable`).

``--improve-pomo C`` adds C times the POMO loss of the sampled rollouts (one gradient step on
both). The buffer is part of the checkpoint, so ``--resume`` continues exactly.

Anchors: LEHD and BQ-NCO imitate solver solutions; "sample many, imitate the best" (Pirnay and
Grimm 2024) and SIL/SLIM drop the solver and imitate the model's own improved solutions; expert
iteration distils search into the policy. Here the improver is the planner's own sampling and
local search, at a small, fixed budget.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch

from marl_harvest.errors import HarvestError
from marl_harvest.policies.decoding import replay
from marl_harvest.problem import Instance, Pick, Plan, validate
from marl_harvest.scenario import MAX_ARMS, MAX_TARGETS, Scenario
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.policy_search import Budget, SearchConfig, polish

Key = tuple[int, int, int]  # (arms, targets, index in the pool of that size)

#: The most plans a buffer holds, and picks over all its plans (a checkpoint with more is
#: refused).
MAX_BUFFER = 1_000_000
MAX_BUFFER_PICKS = 50_000_000
#: How far a followed plan's makespan may be from the plan's (relative).
REPLAY_TOLERANCE = 1e-9


def pool_seed(seed: int, key: Key) -> np.random.SeedSequence:
    """The random stream of pool instance ``key`` of a run seeded ``seed``."""
    return np.random.SeedSequence([seed, *key])


def pool_instance(
    scenario: Scenario, seed: int, key: Key, margins: tuple[float, float] | None = None
) -> Instance:
    """Instance ``key`` = (arms, targets, index) of the run's pool: drawn from its own stream, so
    it is the same every time it comes back; with ``margins`` (LO, HI) its margin is drawn
    uniformly from them on that stream too."""
    m, n, _ = key
    ss = pool_seed(seed, key)
    draw_seed, margin_seed = (int(x) >> 1 for x in ss.generate_state(2, np.uint64))
    sized = scenario if (m, n) == (scenario.arms, scenario.targets) else scenario.sized(m, n)
    inst = sized.draw(1, draw_seed)[0]
    if margins is not None:
        g = float(np.random.default_rng(margin_seed).uniform(margins[0], margins[1]))
        try:
            inst = dataclasses.replace(inst, margin=g)
        except HarvestError as e:
            raise HarvestError(f"--mix-margins: {str(e).removeprefix('instance: ')}") from None
    return inst


def acceptable(inst: Instance, plan: Plan) -> bool:
    """A plan the loop may imitate: a finite makespan, and the validator finds nothing (it also
    checks every target is picked once, by an arm of the instance)."""
    return math.isfinite(plan.makespan) and not validate(inst, plan)


class PlanBuffer:
    """The best plan found so far for each pool instance, by key (arms, targets, index)."""

    def __init__(self) -> None:
        self.plans: dict[Key, Plan] = {}
        self.rejected = 0  # proposals the validator refused

    def __len__(self) -> int:
        return len(self.plans)

    def get(self, key: Key) -> Plan | None:
        return self.plans.get(key)

    def offer(self, key: Key, inst: Instance, plan: Plan | None) -> bool:
        """Keep ``plan`` for ``key`` if it is better than the kept one and acceptable."""
        if plan is None:
            return False
        kept = self.plans.get(key)
        if kept is not None and plan.makespan >= kept.makespan * (1 - REPLAY_TOLERANCE):
            return False
        if not acceptable(inst, plan):
            self.rejected += 1
            return False
        self.plans[key] = dataclasses.replace(plan, solve_time_s=0.0)
        return True

    # ------------------------------------------------------------------ checkpoints

    def state(self) -> dict[str, torch.Tensor]:
        """The buffer as four tensors (a checkpoint's ``improve_buffer`` entry): keys (K, 3),
        makespans (K,), and per plan its picks in route order, padded with -1: the arm
        (K, N) and target (K, N) of each, with its start time (K, N; padding inf). Yields
        are not kept: following a plan repeats them."""
        keys = sorted(self.plans)
        width = max((k[1] for k in keys), default=0)
        arm = np.full((len(keys), width), -1, dtype=np.int64)
        target = np.full((len(keys), width), -1, dtype=np.int64)
        start = np.full((len(keys), width), math.inf)
        for i, key in enumerate(keys):
            routes = self.plans[key].routes
            picks = [(k, p.target, p.start) for k, r in enumerate(routes) for p in r]
            if picks:
                a, t, st = zip(*picks, strict=True)
                arm[i, : len(a)], target[i, : len(a)], start[i, : len(a)] = a, t, st
        return {
            "keys": torch.tensor(keys, dtype=torch.long).reshape(-1, 3),
            "makespan": torch.tensor([self.plans[k].makespan for k in keys], dtype=torch.float64),
            "arm": torch.from_numpy(arm),
            "target": torch.from_numpy(target),
            "start": torch.from_numpy(start),
        }

    @classmethod
    def from_state(cls, where: str, state: object) -> PlanBuffer:
        """A buffer from :meth:`state`'s tensors, checked by content (one HarvestError line
        naming ``where`` and what is wrong). A plan that passes is still followed by the
        simulator and checked before it is imitated."""
        names = ("keys", "makespan", "arm", "target", "start")
        if not isinstance(state, dict) or set(state) != set(names):
            raise HarvestError(f"{where}: expected the tensors {list(names)}")
        for k in names:
            t = state[k]
            want = torch.float64 if k in ("makespan", "start") else torch.long
            ok = isinstance(t, torch.Tensor) and t.layout == torch.strided and t.dtype == want
            ok = ok and t.device.type == "cpu" and t.is_contiguous()  # (no zero-stride views)
            if not ok or t.untyped_storage().nbytes() < t.numel() * t.element_size():
                raise HarvestError(f"{where}: {k!r} must be a dense, contiguous {want} CPU "
                                   "tensor")  # fmt: skip
        keys, ms = state["keys"], state["makespan"]
        K = keys.shape[0] if keys.ndim == 2 else -1
        if keys.ndim != 2 or keys.shape[1] != 3 or not 0 <= K <= MAX_BUFFER:
            raise HarvestError(f"{where}: 'keys' must be (K, 3) with K <= {MAX_BUFFER}")
        width = state["arm"].shape[-1] if state["arm"].ndim == 2 else -1
        for k in ("arm", "target", "start"):
            if tuple(state[k].shape) != (K, width) or width > MAX_TARGETS:
                raise HarvestError(f"{where}: {k!r} must be (K, N) like 'arm', N <= {MAX_TARGETS}")
        if K * max(width, 0) > MAX_BUFFER_PICKS:
            raise HarvestError(f"{where}: more than {MAX_BUFFER_PICKS} picks in all")
        if tuple(ms.shape) != (K,) or not bool((torch.isfinite(ms) & (ms >= 0)).all()):
            raise HarvestError(f"{where}: 'makespan' must be K finite numbers >= 0")
        m, n, idx = keys[:, 0], keys[:, 1], keys[:, 2]
        ok = (m >= 1) & (m <= MAX_ARMS) & (n >= 1) & (n <= width) & (idx >= 0)
        if not bool(ok.all()):
            raise HarvestError(f"{where}: 'keys' must be (arms 1..{MAX_ARMS}, targets 1..N, "
                               "index >= 0)")  # fmt: skip
        if len({tuple(k) for k in keys.tolist()}) != K:
            raise HarvestError(f"{where}: 'keys' has a key twice")
        buf = cls()
        arms, targets, starts = state["arm"], state["target"], state["start"]
        for i, (mi, ni, ii) in enumerate(keys.tolist()):
            a, t, s = arms[i, :ni], targets[i, :ni], starts[i, :ni]
            good = bool(((a >= 0) & (a < mi)).all()) and sorted(t.tolist()) == list(range(ni))
            good = good and bool((torch.isfinite(s) & (s >= 0)).all())
            good = good and bool((arms[i, ni:] == -1).all() & (targets[i, ni:] == -1).all())
            if not good:
                raise HarvestError(f"{where}: plan {i} (key {mi}, {ni}, {ii}): its picks must "
                                   "name each target once, by an arm of the instance, at finite "
                                   "start times >= 0")  # fmt: skip
            routes: list[list[Pick]] = [[] for _ in range(mi)]
            for k, j, st in zip(a.tolist(), t.tolist(), s.tolist(), strict=True):
                routes[k].append(Pick(j, st))
            buf.plans[(mi, ni, ii)] = Plan(routes=routes, makespan=float(ms[i]))
        return buf


# ---------------------------------------------------------------------------- one update


def best_rollouts(sim: HarvestSim, instances: Sequence[Instance]) -> list[Plan | None]:
    """The best plan of each instance's rollouts: ``sim`` holds ``copies * len(instances)``
    rows, copy-major (row ``v * len(instances) + i`` is a copy of instance i, on an image that
    keeps its distances, heights and target order), maybe in float32; the best row's decisions
    are replayed on the instance itself in float64 (:func:`~marl_harvest.policies.decoding.
    replay`). None where every copy stranded a target."""
    groups = len(instances)
    ms = torch.as_tensor(np.asarray(sim.makespan, dtype=np.float64))
    ms = torch.where(torch.as_tensor(np.asarray(sim.truncated)), math.inf, ms)
    rows = (ms.view(-1, groups).argmin(0) * groups + torch.arange(groups)).tolist()
    plans = replay(instances, [sim.decisions(r) for r in rows])
    return [p if math.isfinite(float(ms[r])) else None for p, r in zip(plans, rows, strict=True)]


def propose(
    buffer: PlanBuffer,
    keys: Sequence[Key],
    instances: Sequence[Instance],
    sampled: Sequence[Plan | None],
    evals: int,
    rng: np.random.Generator,
) -> int:
    """Offer each instance's best sampled plan, then (``evals`` > 0) the local search's polish
    of the better of it and the kept plan; returns how many instances' plans improved."""
    better = 0
    for key, inst, plan in zip(keys, instances, sampled, strict=True):
        improved = buffer.offer(key, inst, plan)
        if evals > 0 and buffer.get(key) is not None:
            start = buffer.plans[key]
            cfg = SearchConfig(polish=1)
            improved |= buffer.offer(
                key, inst, polish(inst, [start], Budget(None, evals), rng, cfg)
            )
        better += improved
    return better


def teacher_plans(buffer: PlanBuffer, keys: Sequence[Key], copies: int) -> list[Plan]:
    """The kept plan of each row of ``copies * len(keys)`` copy-major rows; an instance with none
    gets an empty plan (its row cannot be followed and is left out)."""
    plans = [buffer.get(k) or Plan(routes=[], makespan=math.inf) for k in keys]
    return [plans[i] for _ in range(copies) for i in range(len(keys))]


def imitable(
    sim: HarvestSim, plans: Sequence[Plan], off: torch.Tensor, instances: Sequence[Instance]
) -> torch.Tensor:
    """(B,) bool: the rows of a finished ``sim`` (``copies * len(instances)`` rows, copy-major,
    the first copy on the instances themselves) that followed their plans: the teacher never
    went off it, nothing stranded, the plan's own makespan within :data:`REPLAY_TOLERANCE`, and
    the plan the simulator made by following it (yields included) passes the validator on the
    instance. A plan that fails leaves every copy of its instance out."""
    groups = len(instances)
    want = torch.tensor([p.makespan for p in plans], dtype=torch.float64)
    got = torch.as_tensor(np.asarray(sim.makespan, dtype=np.float64))
    same = (got - want).abs() <= REPLAY_TOLERANCE * (1.0 + want.abs())
    ok = same & ~off & ~torch.as_tensor(np.asarray(sim.truncated)) & torch.isfinite(want)
    first = torch.arange(groups)
    made = sim.take(first).plans()
    pairs = enumerate(zip(instances, made, strict=True))
    valid = torch.tensor([bool(ok[i]) and acceptable(inst, plan) for i, (inst, plan) in pairs])
    return ok & valid.repeat(sim.B // groups)
