"""Run a policy through the batched simulator: greedy or sampled, recorded for learning.

Decoding is separate from the model (which only maps observations to logits) and from
the learning algorithm (which only consumes :class:`Trajectory`). It talks to the
simulator through its public API: observations, state, masks, step.

Symmetry augmentation: the eight reflections/rotations of the horizontal plane about
(0.5, 0.5) (x -> 1 - x, y -> 1 - y, x <-> y and their products) preserve every distance
and every height, so an instance and its images have the same plans and optimum.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from marl_harvest.policies.model import HarvestPolicy
from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim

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


def rollout(
    policy: HarvestPolicy,
    sim: HarvestSim,
    greedy: bool = True,
    generator: torch.Generator | None = None,
    record: bool = False,
    first: Tensor | None = None,
) -> Trajectory | Tensor:
    """Decode every instance of ``sim`` to the end. Returns the makespans (B,), or the
    :class:`Trajectory` when ``record``. No gradients are kept (learning re-evaluates).

    ``first`` (B,) forces each row's first decision to its ``first[b] % L``-th legal action
    (L legal actions): POMO's diverse starts, so copies of one instance explore apart."""
    single = policy.cfg.formulation == "single"
    B = sim.B
    param = next(policy.parameters())
    dt, dev = param.dtype, param.device  # the simulator stays on the CPU; the policy may not
    xyz = sim.targets.to(dev, dt)
    rec: dict[str, list[Tensor]] = {k: [] for k in ("inputs", "state", "mask", "action",
                                                      "logp", "reward", "valid")}  # fmt: skip
    ar = torch.arange(B)
    with torch.no_grad():
        enc = policy.encode(xyz)
        for step in range(64 * sim.max_steps):
            live = ~sim.done
            if not bool(live.any()):
                break
            state = sim.state().to(dt)
            if single:
                mask = sim.pair_mask()
                inputs = state
            else:
                mask = sim.action_mask()
                inputs = sim.observations()[ar, sim.actor].to(dt)
            mask = mask | ~live[:, None] & (torch.arange(mask.shape[1]) == mask.shape[1] - 1)
            logits = (
                policy.single_logits(enc, inputs.to(dev), mask.to(dev))
                if single
                else policy.actor_logits(enc, inputs.to(dev), mask.to(dev))
            ).cpu()
            if greedy:
                a = logits.argmax(1)
            else:
                a = torch.multinomial(logits.softmax(1), 1, generator=generator).squeeze(1)
            if first is not None and step == 0:
                want = first % mask.sum(1)
                a = ((mask.cumsum(1) == (want + 1)[:, None]) & mask).int().argmax(1)
            r = sim.step_pair(a) if single else sim.step(a)
            if record:
                logp = logits.log_softmax(1).gather(1, a[:, None]).squeeze(1)
                for k, v in (("inputs", inputs), ("state", state), ("mask", mask), ("action", a),
                             ("logp", logp), ("reward", r.to(dt)), ("valid", live)):  # fmt: skip
                    rec[k].append(v)
        else:
            raise RuntimeError("decoding did not finish")
    makespan = sim.makespan.clone()  # the simulator's precision, on the CPU
    if not record:
        return makespan
    return Trajectory(
        xyz=xyz.cpu(), makespan=makespan.to(dt), **{k: torch.stack(v) for k, v in rec.items()}
    )


def solve(
    policy: HarvestPolicy,
    instances: Sequence[Instance],
    samples: int = 0,
    augment: bool = False,
    seed: int = 0,
) -> list[Plan]:
    """Plans for ``instances``: greedy, or the best of greedy and ``samples`` sampled rollouts,
    over the eight symmetric images when ``augment``. The chosen decisions are replayed on
    the original instance, so every plan is the simulator's own (valid by construction)."""
    views = 8 if augment else 1
    copies = [transform(inst, v) for inst in instances for v in range(views)]
    gen = torch.Generator().manual_seed(seed)
    runs = [(True, 1)] + ([(False, samples)] if samples > 0 else [])
    best_ms = torch.full((len(instances),), float("inf"), dtype=torch.float64)
    best_dec: list[list[tuple[int, int, float]]] = [[] for _ in instances]
    for greedy, reps in runs:
        sim = HarvestSim.from_instances(copies * reps)
        ms = rollout(policy, sim, greedy=greedy, generator=gen).to(torch.float64)
        per = ms.view(reps, len(instances), views).permute(1, 0, 2).reshape(len(instances), -1)
        i = per.argmin(1)
        for b in range(len(instances)):
            if per[b, i[b]] < best_ms[b]:
                best_ms[b] = per[b, i[b]]
                r, v = divmod(int(i[b]), views)
                best_dec[b] = sim.decisions(r * len(copies) + b * views + v)
    sim = HarvestSim.from_instances(list(instances))
    actions = _decisions_to_steps(best_dec, sim.n)
    for a, k in actions:
        sim.step(a, k)
    return sim.plans()


def _decisions_to_steps(decs: list[list[tuple[int, int, float]]], n: int):
    """Column-wise (action, arm) tensors replaying each instance's decisions; padded rows
    that are already done ignore their entries."""
    T = max(len(d) for d in decs)
    for t in range(T):
        a = torch.tensor([d[t][1] if t < len(d) else n for d in decs])
        k = torch.tensor([d[t][0] if t < len(d) else 0 for d in decs])
        yield a, k
