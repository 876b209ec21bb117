"""Run a policy through the batched simulator: greedy or sampled, recorded for learning.

Decoding is separate from the model (which only maps observations to logits) and from
the learning algorithm (which only consumes :class:`Trajectory`). It talks to the
simulator through its public API: observations, state, masks, step.

Planning one instance greedily (the common case for a solver call or an agent inside
``harvest_v0``) does not need the batch machinery: :class:`GreedyOne` decides on numpy
arrays of one instance, with its encoding cached, through the same network operations on
tensors of the same shapes as :func:`rollout` with a batch of one, so the plans are the same.

Symmetry augmentation: the eight reflections/rotations of the horizontal plane about
(0.5, 0.5) (x -> 1 - x, y -> 1 - y, x <-> y and their products) preserve every distance
and every height, so an instance and its images have the same plans and optimum.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (torch's own spelling)

from marl_harvest.errors import HarvestError
from marl_harvest.policies.model import (
    Decoder,
    Encoded,
    HarvestPolicy,
    arm_role,
    masked_logits,
    pointer_logits,
    rail_context,
)
from marl_harvest.policies.thesis import Carry
from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim, PlanTeacher
from marl_harvest.sim import features as feat

Tensor = torch.Tensor

#: (swap x and y, flip x, flip y) for the eight symmetries; the first is the identity.
SYMMETRIES = [(s, fx, fy) for s in (False, True) for fx in (False, True) for fy in (False, True)]


def transform(inst: Instance, k: int) -> Instance:
    """Instance k of the eight symmetric images (k = 0 is the instance itself)."""
    swap, fx, fy = SYMMETRIES[k % 8]

    def f(p: np.ndarray) -> np.ndarray:
        q = p.copy()
        if swap:
            q[:, [0, 1]] = q[:, [1, 0]]
        if fx:
            q[:, 0] = 1.0 - q[:, 0]
        if fy:
            q[:, 1] = 1.0 - q[:, 1]
        return q

    return Instance(f(inst.homes), f(inst.targets), inst.velocity, inst.grasp_time, inst.margin)


@dataclass
class Trajectory:
    """One batched rollout, step-major: entries [t, b] are valid where ``valid[t, b]``."""

    xyz: Tensor  # (B, n, 3) static coordinates (for re-encoding)
    inputs: Tensor  # (T, B, D): the acting arm's observation (multi) or the state (single)
    state: Tensor  # (T, B, S): the global state, for the critic
    mask: Tensor  # (T, B, A) bool
    action: Tensor  # (T, B)
    logp: Tensor  # (T, B) log-probability under the sampling policy
    reward: Tensor  # (T, B)
    valid: Tensor  # (T, B) bool
    makespan: Tensor  # (B,)
    # The GRU decoder's carry before each decision (policies/thesis.py); None without one.
    hidden: Tensor | None = None  # (T, B, H)
    prev: Tensor | None = None  # (T, B) long


def illegal_pick(
    row: int | None, decision: int | None, arm: int, action: int, n: int, m: int | None = None
) -> str:
    """The one line of a decoder's illegal pick, naming the row (None: a batch of one), the
    decision (None: not counted), the arm and the action; ``m``: a single policy's arm count,
    whose actions are (arm, target) pairs, then WAIT."""
    who = f"arm {arm}"
    if m is not None and 0 <= action < m * n:  # a pair names its arm
        arm, action = divmod(action, n)
        who = f"arm {arm}"
    elif m is not None:  # m * n: WAIT for every idle arm
        who, action = "the single policy", n + action - m * n
    what = "WAIT" if action == n else f"target {action}"
    at = "".join(f", {k} {v}" for k, v in (("row", row), ("decision", decision)) if v is not None)
    return (f"policy decoding{at}: {who} picked {what}, which its mask forbids (no legal "
            "action has a usable logit)")  # fmt: skip


def _check_one(
    action: int, mask: np.ndarray, decision: int | None, arm: int, n: int, m: int | None = None
) -> int:
    """``action`` if ``mask`` (one row, numpy bool) allows it; else :func:`illegal_pick`."""
    if not (0 <= action < len(mask) and mask[action]):
        raise HarvestError(illegal_pick(None, decision, arm, action, n, m))
    return action


def check_picks(
    mask: Tensor, action: Tensor, actor: Tensor, decision: int, n: int, m: int | None = None
) -> None:
    """HarvestError naming the first row whose pick ``action`` (B,) its ``mask`` (B, A) forbids:
    one vectorised reduction and one read on the host per call (batch-safe, no per-row
    Python). ``actor`` (B,): the deciding arms; ``m``: the arm count of pair actions (single
    policy), None for a multi-agent decoder's (targets, then WAIT)."""
    width = mask.shape[1]
    ok = mask.gather(1, action.clamp(0, width - 1)[:, None])[:, 0]
    ok &= (action >= 0) & (action < width)
    if bool(ok.all()):
        return
    b = int((~ok).nonzero()[0, 0])
    raise HarvestError(illegal_pick(b, decision, int(actor[b]), int(action[b]), n, m))


def rollout(
    policy: HarvestPolicy,
    sim: HarvestSim,
    greedy: bool = True,
    generator: torch.Generator | None = None,
    record: bool = False,
    first: Tensor | None = None,
    enc: Encoded | None = None,
    teacher: PlanTeacher | None = None,
    keep_state: bool = True,
) -> Trajectory | Tensor:
    """Decode every instance of ``sim`` to the end. Returns the makespans (B,), or the
    :class:`Trajectory` when ``record``. No gradients are kept (learning re-evaluates).

    ``first`` (B,) forces each row's first decision to its ``first[b] % L``-th legal action
    (L legal actions): POMO's diverse starts, so copies of one instance explore apart.
    ``enc``: the policy's encoding of ``sim``'s targets, when the caller already has it.
    ``teacher``: the decisions are the teacher's (its plans, :class:`~marl_harvest.sim.
    PlanTeacher`), not the policy's: what the policy sees on the way is recorded (imitation
    learning), with log-probabilities 0; rows the teacher could not follow are in its ``off``.
    ``keep_state=False``: the recorded ``state`` is (T, B, 0) (no critic reads it; at n = 100 it
    is the largest record)."""
    single = policy.cfg.formulation == "single"
    B = sim.B
    param = next(policy.parameters())
    dt, dev = param.dtype, param.device  # the simulator stays on the CPU; the policy may not
    xyz = sim.targets.to(dev, dt)
    rec: dict[str, list[Tensor]] = {k: [] for k in ("inputs", "state", "mask", "action",
                                                      "logp", "reward", "valid")}  # fmt: skip
    ar = torch.arange(B)
    with torch.no_grad():
        if enc is None:
            enc = policy.encode(xyz)
        carry = policy.initial_carry(enc) if single else None  # None: no recurrence
        if carry is not None and record:
            rec |= {"hidden": [], "prev": []}
        for step in range(64 * sim.max_steps):
            live = ~sim.done
            if not bool(live.any()):
                break
            state = cast(Tensor, sim.state()).to(dt)  # a torch-backend sim
            if single:
                mask = sim.pair_mask()
                inputs = state
            else:
                mask = sim.action_mask()
                inputs = sim.observations()[ar, sim.actor].to(dt)
            mask = mask | ~live[:, None] & (torch.arange(mask.shape[1]) == mask.shape[1] - 1)
            if teacher is not None:  # the teacher's decisions (legal: it checks its own)
                a = cast(Tensor, teacher.pair(sim, mask) if single else teacher.action(sim, mask))
                logp = torch.zeros(B, dtype=dt)
            else:
                a, logp = _choose(policy, enc, inputs.to(dev), mask, carry, greedy, generator)
                if first is not None and step == 0:
                    want = first % mask.sum(1).clamp(min=1)
                    a = ((mask.cumsum(1) == (want + 1)[:, None]) & mask).int().argmax(1)
                check_picks(mask, a, sim.actor, step, sim.n, sim.m if single else None)
            r = sim.step_pair(a) if single else sim.step(a)
            if record:
                kept = state if keep_state else state[:, :0]
                for k, v in (("inputs", inputs), ("state", kept), ("mask", mask), ("action", a),
                             ("logp", logp.gather(1, a[:, None]).squeeze(1) if logp.ndim == 2
                              else logp), ("reward", cast(Tensor, r).to(dt)),
                             ("valid", live)):  # fmt: skip
                    rec[k].append(v)
                if carry is not None:
                    rec["hidden"].append(carry.hidden.cpu())
                    rec["prev"].append(carry.prev.cpu())
            if carry is not None:
                carry = policy.advance(enc, carry, a.to(dev), sim.m)
        else:
            raise RuntimeError("decoding did not finish")
    makespan = sim.makespan.clone()  # the simulator's precision, on the CPU
    if not record:
        return makespan
    return Trajectory(
        xyz=xyz.cpu(), makespan=makespan.to(dt), **{k: torch.stack(v) for k, v in rec.items()}
    )


def _choose(
    policy: HarvestPolicy,
    enc: Encoded,
    inputs: Tensor,
    mask: Tensor,
    carry: Carry | None,
    greedy: bool,
    generator: torch.Generator | None,
) -> tuple[Tensor, Tensor]:
    """The policy's actions (B,) at one decision, greedy or sampled, and the log-probabilities
    (B, A) of all actions."""
    dev = inputs.device
    single = policy.cfg.formulation == "single"
    logits = (
        policy.single_logits(enc, inputs, mask.to(dev), carry=carry)
        if single
        else policy.actor_logits(enc, inputs, mask.to(dev))
    ).cpu()
    if greedy:
        a = logits.argmax(1)
    else:
        try:
            a = torch.multinomial(logits.softmax(1), 1, generator=generator).squeeze(1)
        except RuntimeError:  # only a row with no legal action has no distribution:
            a = logits.argmax(1)  # its pick is illegal, and check_picks names it
    return a, logits.log_softmax(1)


def solve(
    policy: HarvestPolicy,
    instances: Sequence[Instance],
    samples: int = 0,
    augment: bool = False,
    seed: int = 0,
) -> list[Plan]:
    """Plans for ``instances`` (see :func:`solve_batched`). One instance planned greedily takes
    the batch-of-one fast path (:func:`plan_greedy`), which gives the same plan."""
    if len(instances) == 1 and samples == 0 and not augment:
        return [plan_greedy(policy, instances[0])]
    return solve_batched(policy, instances, samples, augment, seed)


class GreedyOne:
    """Greedy decisions of a policy for one instance at a time, from numpy observations.

    The target encoding is computed once per instance (keyed by the coordinates) with its
    static keys; each decision then runs only the decoder, on tensors of the shapes that
    :func:`rollout` uses for a batch of one (so the logits are the same to the bit), with
    no gradient bookkeeping (``torch.inference_mode``). The simulator side stays in numpy.
    """

    def __init__(self, policy: HarvestPolicy) -> None:
        self.policy = policy.eval()
        self.single = policy.cfg.formulation == "single"
        self.relative = policy.cfg.arm_context == "relative"
        self._key: bytes | None = None
        self._enc: Encoded | None = None
        # Each decoder's weights, looked up once (nn.Module attribute access is slow); detached
        # views of the parameters, so they follow any later update of the weights.
        self._weights: list[tuple[Any, ...]] = []
        for dec in cast("Sequence[Decoder]", policy.decoders):
            lin1, _, lin2 = cast("tuple[nn.Linear, nn.Module, nn.Linear]", dec.ctx)
            ws = (lin1.weight, lin1.bias, lin2.weight, lin2.bias, dec.dyn.weight, dec.dyn.bias)
            # (detached: no autograd work per decision, and no grad mode to enter)
            arm_id = None if dec.arm_id is None else dec.arm_id.weight.detach()
            if dec.role is not None:  # a relative context's role table, indexed the same way
                arm_id = dec.role.weight.detach()
            wait = dec.wait_key.detach()
            self._weights.append((*(w.detach() for w in ws), wait, arm_id, dec.scale, dec.clip))

    def encode(self, xyz: np.ndarray) -> Encoded:
        """The encoding of targets ``xyz`` (n, 3) float32, cached for the last instance."""
        key = xyz.tobytes()
        if key != self._key:
            with torch.inference_mode():
                self._enc = self.policy.encode(torch.from_numpy(np.array(xyz))[None])
            self._key = key
        return cast(Encoded, self._enc)  # set above for this key

    def act(self, obs: np.ndarray, mask: np.ndarray, decision: int | None = None) -> int:
        """Multi-agent: the greedy action of the arm whose observation (obs_dim,) float32 this
        is, among ``mask`` (n + 1,) bool; HarvestError if the pick is illegal (``decision``:
        its index, for the message)."""
        logits, k = self._logits(obs, mask)
        masked = np.where(mask, logits.numpy()[0], -np.inf)
        a = int(masked.argmax())
        if not np.isfinite(masked[a]):  # NaN or inf logits: the decoders' one rule for them
            a = int(masked_logits(logits, torch.from_numpy(mask)[None]).argmax())
        return _check_one(a, mask, decision, k, len(mask) - 1)

    def logits(self, obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The logits (n + 1,) that ``HarvestPolicy.actor_logits`` gives this observation
        (before masking), bit for bit.

        The network's matrix products, reductions and transcendental functions run in torch on
        the shapes a batch of one has there; what numpy does instead (slicing, concatenating,
        and float32 additions, multiplications and divisions) is exact in both libraries.
        """
        return self._logits(obs, mask)[0].numpy()[0]

    def _logits(self, obs: np.ndarray, mask: np.ndarray) -> tuple[Tensor, int]:
        """:meth:`logits` as a (1, n + 1) tensor, and the deciding arm."""
        n = len(mask) - 1
        m = feat.arms_in_observation(len(obs), n)
        at = feat.observation_slices(n, m)
        k = int(obs[at["me"]].argmax())
        enc = self.encode(obs[at["targets"]].reshape(n, feat.TARGET_FEATURES)[:, feat.TARGET_XYZ])
        per_arm = len(self._weights)
        if per_arm > 1 and m != per_arm:
            raise ValueError(
                f"this policy has {per_arm} per-arm decoders; the observation is "
                f"of {m} arms (train with share_decoders to serve any arm count)"
            )
        j = k if per_arm > 1 else 0
        w1, b1, w2, b2, wd, bd, wait, arm_id, scale, clip = self._weights[j]
        targets = obs[at["targets"]].reshape(1, n, feat.TARGET_FEATURES)
        # The arm context (model._arm_context): own features and both neighbours', with
        # "busy until" made relative to now, then the margin.
        rel = obs[at["arms"]].reshape(m, feat.ARM_FEATURES).copy()
        busy = feat.ARM_BUSY_UNTIL
        rel[:, busy] = rel[:, busy] - obs[at["now"]]
        parts = [rel[k]]
        for nb in (k - 1, k + 1):
            ok = np.float32(0 <= nb < m)
            # (a numpy scalar indexes like a 0-d array; numpy's stubs say it does not)
            parts += [rel[min(max(nb, 0), m - 1)] * ok, ok[None]]  # type: ignore[index]
        parts.append(obs[at["margin"]])
        if self.relative:  # the rail features, by the model's own function on a batch of one
            arms = torch.from_numpy(obs[at["arms"]].reshape(1, m, feat.ARM_FEATURES))
            rail = rail_context(arms, torch.from_numpy(targets), torch.tensor([k]))
            parts.append(rail.numpy()[0])
        # The dynamic target features (model._dynamic); the norms are torch's reductions.
        diff = targets[..., feat.TARGET_XYZ] - rel[k, feat.ARM_XYZ][None, None, :]
        legal = mask[None, :n, None].astype(np.float32)
        # No grad mode needed: the weights are detached and the encodings inference tensors.
        norm = torch.linalg.vector_norm  # what Tensor.norm(dim=-1) calls
        d = torch.from_numpy(diff)
        h_dist = norm(d[..., feat.HORIZONTAL], 2, -1, True).numpy()
        dist = norm(d, 2, -1, True).numpy()
        status, height = targets[..., feat.TARGET_STATUS], diff[..., feat.HEIGHT]
        dyn = np.concatenate([status, legal, height, h_dist, dist], -1)
        # Decoder.query; its products are these batched ones (the same kernels)
        free = torch.from_numpy(targets)[..., feat.TARGET_FREE]
        graph = torch.bmm(free[:, None, :], enc.emb).numpy()[0]
        graph = graph / max(np.float32(targets[0, :, feat.TARGET_FREE].sum()), np.float32(1.0))
        x = torch.from_numpy(np.concatenate(parts + [graph[0]])[None])
        q = F.linear(torch.relu(F.linear(x, w1, b1)), w2, b2)
        if arm_id is not None:
            q = q + arm_id[int(arm_role(torch.tensor(k), m)) if self.relative else k]
        return pointer_logits(q, enc.keys[j], torch.from_numpy(dyn), wd, bd, wait, scale, clip), k

    def act_single(
        self, state: np.ndarray, mask: np.ndarray, xyz: np.ndarray, decision: int | None = None
    ) -> int:
        """Single policy: the greedy (arm, target) pair or WAIT for ``state`` (state_dim,)
        float32 among ``mask`` (m * n + 1,) bool; ``xyz`` (n, 3) float32 are the targets.
        HarvestError if the pick is illegal."""
        enc = self.encode(xyz)
        with torch.inference_mode():
            st = torch.from_numpy(state)[None]
            mk = torch.from_numpy(mask)[None]
            logits = self.policy.single_logits(enc, st, mk).numpy()[0]
        n = len(xyz)  # illegal actions are -inf already; the pick is checked all the same
        return _check_one(int(logits.argmax()), mask, decision, -1, n, (len(mask) - 1) // n)

    def initial_carry(self, xyz: np.ndarray) -> Carry | None:
        """A recurrent policy's carry at the start of an episode on targets ``xyz``; None for
        the pointer decoder (use :meth:`act_single`)."""
        if self.policy.thesis is None:
            return None
        enc = self.encode(xyz)
        with torch.inference_mode():
            return self.policy.initial_carry(enc)

    def act_recurrent(
        self,
        state: np.ndarray,
        mask: np.ndarray,
        xyz: np.ndarray,
        carry: Carry,
        decision: int | None = None,
    ) -> tuple[int, Carry]:
        """:meth:`act_single` for a recurrent (gru-decoder) policy: the action and the carry
        after it, the operations of :func:`rollout` on a batch of one."""
        enc = self.encode(xyz)
        with torch.inference_mode():
            st = torch.from_numpy(state)[None]
            mk = torch.from_numpy(mask)[None]
            logits = self.policy.single_logits(enc, st, mk, carry=carry)
            a = logits.argmax(1)
            n, m = len(xyz), (len(mask) - 1) // len(xyz)
            _check_one(int(a[0]), mask, decision, -1, n, m)
            return int(a[0]), cast(Carry, self.policy.advance(enc, carry, a, m))  # carry in, out


def plan_greedy(policy: HarvestPolicy | GreedyOne, instance: Instance) -> Plan:
    """The greedy plan of one instance: :func:`rollout`'s decisions, decoded on a batch-of-one
    numpy simulator with :class:`GreedyOne` (for repeated calls, pass one ``GreedyOne``)."""
    return greedy_episode(policy, instance).plans()[0]


def greedy_episode(policy: HarvestPolicy | GreedyOne, instance: Instance) -> HarvestSim:
    """The finished batch-of-one simulator of :func:`plan_greedy` (its decisions, its plan)."""
    actor = policy if isinstance(policy, GreedyOne) else GreedyOne(policy)
    sim = HarvestSim.from_instances([instance], backend="numpy")
    xyz = instance.targets.astype(np.float32)
    one = np.zeros(1, dtype=np.int64)
    carry = actor.initial_carry(xyz) if actor.single else None  # None: no recurrence
    for step in range(64 * sim.max_steps):  # every pick is checked against its mask
        if sim.done[0]:
            break
        if actor.single:
            mask = cast(np.ndarray, sim.pair_mask())[0]  # a numpy-backend sim
            state = cast(np.ndarray, sim.state())[0].astype(np.float32)
            if carry is None:
                one[0] = actor.act_single(state, mask, xyz, step)
            else:
                one[0], carry = actor.act_recurrent(state, mask, xyz, carry, step)
            sim.step_pair(one)
        else:
            k = int(sim.actor[0])
            obs = cast(np.ndarray, sim.observations())[0, k].astype(np.float32)
            one[0] = actor.act(obs, cast(np.ndarray, sim.action_mask())[0], step)
            sim.step(one)
    else:
        raise RuntimeError("decoding did not finish")
    return sim


def solve_batched(
    policy: HarvestPolicy,
    instances: Sequence[Instance],
    samples: int = 0,
    augment: bool = False,
    seed: int = 0,
) -> list[Plan]:
    """Plans for ``instances`` through the batched :func:`rollout`: greedy, or the best of
    greedy and ``samples`` sampled rollouts, over the eight symmetric images when ``augment``.
    The chosen decisions are replayed on the original instance, so every plan is the
    simulator's own (valid by construction)."""
    views = 8 if augment else 1
    copies = [transform(inst, v) for inst in instances for v in range(views)]
    gen = torch.Generator().manual_seed(seed)
    runs = [(True, 1)] + ([(False, samples)] if samples > 0 else [])
    best_ms = torch.full((len(instances),), float("inf"), dtype=torch.float64)
    best_dec: list[list[tuple[int, int, float]]] = [[] for _ in instances]
    for greedy, reps in runs:
        sim = HarvestSim.from_instances(copies * reps)
        ms = cast(Tensor, rollout(policy, sim, greedy=greedy, generator=gen)).to(torch.float64)
        ms = torch.where(torch.as_tensor(sim.truncated), float("inf"), ms)  # stranded: no plan
        per = ms.view(reps, len(instances), views).permute(1, 0, 2).reshape(len(instances), -1)
        i = per.argmin(1)
        for b in range(len(instances)):
            if per[b, i[b]] < best_ms[b]:
                best_ms[b] = per[b, i[b]]
                r, v = divmod(int(i[b]), views)
                best_dec[b] = sim.decisions(r * len(copies) + b * views + v)
    return replay(instances, best_dec)


def replay(instances: Sequence[Instance], decisions: Sequence[Sequence[tuple]]) -> list[Plan]:
    """The plans the simulator makes (float64) when each instance's decisions ((arm, action,
    ...) in order, from :meth:`HarvestSim.decisions`, of the instance or any of its images)
    are replayed on it. The actions are not checked: decisions from another precision can
    differ at a tie, so a plan meant to be trusted goes through the validator."""
    sim = HarvestSim.from_instances(list(instances))
    for a, k in _decisions_to_steps(decisions, sim.n):
        sim.step(a, k)
    return sim.plans()


def _decisions_to_steps(decs: Sequence[Sequence[tuple]], n: int):
    """Column-wise (action, arm) tensors replaying each instance's decisions; padded rows
    that are already done ignore their entries."""
    T = max(len(d) for d in decs)
    for t in range(T):
        a = torch.tensor([d[t][1] if t < len(d) else n for d in decs])
        k = torch.tensor([d[t][0] if t < len(d) else 0 for d in decs])
        yield a, k
