"""Train a harvesting policy: ``marl-harvest train`` or ``python -m marl_harvest.train``.

Read it top to bottom: a typed, documented config; instances drawn from the scenario by a
seeded generator; batched rollouts through the simulator (no per-step Python env); one of
the learning rules below; greedy validation on a fixed held-out set; the best checkpoint
kept; metrics in a CSV with fixed column names.

Learning rules (``--algo``, ``--baseline``):

* ``reinforce`` + ``shared`` (default): each instance is rolled out ``--pomo`` times
  (on its symmetric images when ``--augment``); every episode's advantage is its
  makespan's distance from its group's mean (POMO's shared baseline). One gradient step.
* ``a2c`` + ``critic``: the thesis's A2C with GAE (gamma, lambda) on the per-step
  rewards (minus the growth of the makespan, so they are in makespan units already) and
  the centralised critic V(state) (``--critic pointer``: a pointer-network critic for all
  arms, see ``policies.model``). Centralised training made stable as MAPPO does it: value
  normalisation (the critic learns normalised targets), a clipped value loss
  (``--value-clip``), advantage normalisation, large updates, and linear learning-rate and
  entropy schedules (``--schedule linear``).
* ``ppo``: the same advantages, clipped surrogate (clip 0.2), up to ``--ppo-steps``
  gradient steps on minibatches, stopped early when the approximate KL passes 0.01.
* ``shared+critic``: both baselines: each step's advantage is the sum of the normalised
  POMO advantage of its episode and its normalised GAE advantage; the critic is trained too.
* ``--critic-target mc``: the critic regresses on the Monte-Carlo returns of the pomo
  rollouts instead of the GAE (lambda) returns.
* ``improve``: self-improvement (:mod:`marl_harvest.improve`): instances come from a finite
  pool per size (``--improve-pool``), each keeping the best plan found so far (the best of
  its pomo rollouts, polished by ``--improve-evals`` of the planner's local search, checked
  by the validator); the policy imitates it (cross-entropy on each decision, recorded by the
  simulator following the plan), plus ``--improve-pomo`` times the POMO loss. The buffer of
  plans is in the checkpoint.

With a critic, every validation also reports the critic's explained variance on the held-out
states of the greedy validation rollouts (``critic_ev`` in ``metrics.csv``).

Both formulations train the same way: ``--formulation multi`` (per-arm actors reading
their own observation, one shared critic) or ``single`` (the thesis's one pointer
network over (arm, target) pairs).

Sizes: one scenario's, or a mix (``--mix-arms 1-4 --mix-targets 10-50``): each update draws
its arm and target counts from the ranges (every instance of an update has the same sizes,
so the batch stays one simulator), and validation runs on a grid of sizes, its figure the
mean over the grid of the greedy mean makespan divided by nearest neighbour's.

Speed: reinforce differentiates the rollout's own encoding (one encoder pass per update),
and re-evaluates all stored states of an instance against its encoding in one batched
product (``policies.model.RowGroups``) rather than gathering a copy per state.

Checkpoints (``last.pt``, ``best.pt``) hold the model, optimizer and every random
generator's state, written atomically, so ``--resume DIR`` continues exactly (with the same
``--threads``: torch's multi-threaded CPU kernels are not bit-reproducible); a resumed
checkpoint is checked by content first (:func:`load_checkpoint`). SIGTERM or SIGINT (Ctrl-C,
or ``kill -INT`` of a background job) stops a run after the update in progress, validated,
checkpointed and with its summary, so it can be resumed and published; the exit status is then
143 or 130 (:class:`StopRequest`; a second signal stops at once). Data
parallel: ``torchrun --nproc_per_node=N -m marl_harvest.train ...`` (gloo on CPU, NCCL
on GPU); every rank draws its own instances, gradients are averaged, rank 0 writes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import re
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Literal, cast, get_args

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from marl_harvest.atomic import OutputGate, Terminated, atomic_text, atomic_torch_save
from marl_harvest.fields import add_dataclass_arguments, from_args, knob
from marl_harvest.improve import (
    MAX_BUFFER,
    Key,
    PlanBuffer,
    best_rollouts,
    imitable,
    pool_instance,
    propose,
    teacher_plans,
)
from marl_harvest.inputs import MAX_BUDGET_EVALS, MAX_THREADS, check_seed
from marl_harvest.policies.decoding import Trajectory, rollout, transform
from marl_harvest.policies.model import (
    Architecture,
    Encoded,
    HarvestPolicy,
    PolicyConfig,
    ValueNorm,
    check_choices,
    check_weights,
    formulation_of,
    load_policy,
    save_policy,
    size_problem,
    widen_to_relative,
)
from marl_harvest.policies.thesis import Carry
from marl_harvest.problem import (
    HarvestError,
    Uncertainty,
    draw_outcomes,
    outcome_rng,
    read_instances,
)
from marl_harvest.scenario import MAX_ARMS, MAX_TARGETS, Scenario, load_scenario
from marl_harvest.sim import HarvestSim, PlanTeacher
from marl_harvest.version import git_commit

METRICS = ["update", "episodes", "wall_s", "train_makespan", "val_makespan", "loss", "entropy",
           "grad_norm", "kl", "lr", "value_loss", "critic_ev", "cpu_s", "teacher_makespan",
           "imitated"]  # fmt: skip

#: The choices of the training's own fields (the network's are in policies.model).
Algo = Literal["reinforce", "a2c", "ppo", "improve"]
#: The baselines (``--baseline``): all but ``shared`` train the critic.
Baseline = Literal["shared", "critic", "shared+critic"]
BASELINES = get_args(Baseline)
CriticTarget = Literal["gae", "mc"]
Schedule = Literal["constant", "linear"]
Clock = Literal["wall", "cpu"]


@dataclass
class TrainConfig(Architecture):
    """Every knob of a training run (defaults: the thesis's Table 4 where it has one); the
    architecture's fields come from :class:`~marl_harvest.policies.model.Architecture`."""

    scenario: str = knob("", "a scenario TOML; '' is the default (cube, 10 targets, 2 arms)")
    instances: str = knob("", "train on the instances of this file instead of fresh draws")
    mix_arms: str = knob(
        "",
        "LO-HI: each update draws its arm count from this range (default homes; needs a "
        "shared decoder); '' : the scenario's",
    )
    mix_targets: str = knob(
        "", "LO-HI: each update draws its target count from this range; '' : the scenario's"
    )
    mix_margins: str = knob(
        "",
        "LO-HI (metres): each instance draws its margin uniformly from this range, and the "
        "validation set spreads evenly over it; '' : the scenario's margin",
    )
    noise: str = knob(
        "",
        "P,S: train under the outcome model (docs/rules.md §8), domain-randomised: each "
        "instance draws its grasp-failure probability uniformly in [0, P] and its duration "
        "noise in [0, S], and its outcomes; validation runs at (P, S); '' : deterministic",
    )
    pool_epochs: bool = knob(
        False, "--instances: go through the pool in shuffled epochs (thesis 7.2), not at random"
    )
    val_on_pool: bool = knob(
        True, "--instances: validate on the pool's first instances (else the scenario's draws)"
    )
    algo: Algo = knob(
        "reinforce", "reinforce | a2c | ppo | improve (imitate the best plan found so far)"
    )
    improve_pool: int = knob(
        4096, "--algo improve: instances per size in the pool (each keeps its best plan)"
    )
    improve_evals: int = knob(
        0, "--algo improve: local-search evaluations per instance and update (0: samples alone)"
    )
    improve_pomo: float = knob(0.0, "--algo improve: weight of the POMO loss added to imitation")
    improve_steps: int = knob(
        1, "--algo improve: gradient steps per update, each on a shuffled share of its episodes"
    )
    baseline: Baseline = knob("shared", "shared (POMO group mean) | critic | shared+critic (both)")
    critic_target: CriticTarget = knob(
        "gae", "what the critic regresses on: gae (lambda) returns | mc"
    )
    value_clip: float = knob(0.2, "clip of the value loss around the old values (0: unclipped)")
    updates: int = knob(2000, "policy updates (the time limit may stop the run first)")
    time_limit_min: float = knob(30.0, "stop (and save) after this much time (see --clock)")
    clock: Clock = knob(
        "wall", "wall | cpu: the limit counts this process's CPU time (fair on a shared machine)"
    )
    sample_size: int = knob(1024, "episodes per update (thesis: 1024)")
    pomo: int = knob(8, "rollouts per instance for the shared baseline")
    augment: bool = knob(True, "roll the pomo copies out on the instance's symmetric images")
    pomo_starts: bool = knob(False, "force the pomo copies' first decisions apart (POMO)")
    batch_size: int = knob(256, "minibatch (in episodes) for a2c/ppo gradient steps")
    lr: float = knob(1e-3, "Adam's learning rate (thesis: 1e-3)")
    gamma: float = knob(0.99, "discount of the per-step rewards (a2c, ppo)")
    gae_lambda: float = knob(0.97, "GAE's lambda (a2c, ppo)")
    norm_adv: bool = knob(True, "normalise the advantages of each update")
    clip: float = knob(0.2, "PPO's ratio clip")
    target_kl: float = knob(0.01, "PPO stops an update's epochs past this approximate KL")
    ppo_steps: int = knob(80, "PPO's gradient epochs per update (at most)")
    ent_coef: float = knob(0.0, "entropy bonus")
    schedule: Schedule = knob(
        "constant", "constant | linear: lr and entropy bonus decay to the finals"
    )
    lr_final: float = knob(1e-4, "learning rate at the end of a linear schedule")
    ent_final: float = knob(0.0, "entropy bonus at the end of a linear schedule")
    vf_coef: float = knob(0.5, "weight of the critic's loss")
    max_grad_norm: float = knob(1.0, "gradient norm clip")
    val_size: int = knob(100, "instances in the held-out validation set")
    val_seed: int = knob(999_999, "seed of the validation set (the README's test sets use 0)")
    val_every: int = knob(10, "validate (and checkpoint) every this many updates")
    seed: int = knob(0, "seed of the instance draws, the sampling and the initial weights")
    device: str = knob("cpu", "torch device (cpu, cuda, cuda:1, ...)")
    threads: int = knob(0, "torch intra-op threads (0: leave torch's default)")
    out: str = knob("logs/train/run", "the run folder (last.pt, best.pt, metrics.csv, ...)")
    resume: str = knob("", "a run folder to continue from its last.pt")
    init: str = knob("", "start from this policy file's weights (fine-tuning; same architecture)")

    def __post_init__(self) -> None:
        check_choices(self, HarvestError, flag=True)
        _check_numbers(self)
        if self.decoder == "gru" and self.formulation != "single":
            raise HarvestError("--decoder gru: the thesis's network is a single policy (add "
                               "--formulation single)")  # fmt: skip
        if self.decoder == "gru" and self.encoder != "nazari":
            raise HarvestError("--decoder gru: embeds with the thesis's 1-d convolution (add "
                               "--encoder nazari)")  # fmt: skip
        if self.decoder == "gru" and self.hidden_dim != self.embed_dim:
            raise HarvestError("--decoder gru: the GRU starts from the embeddings, so "
                               "--hidden-dim must equal --embed-dim")  # fmt: skip
        _check_device(self.device)
        if self.algo == "improve" and self.improve_steps > self.sample_size:
            raise HarvestError(f"--improve-steps: at most --sample-size ({self.sample_size}) "
                               "steps, each on a share of the update's episodes")  # fmt: skip
        if self.algo == "improve" and self.baseline != "shared":
            raise HarvestError("--algo improve imitates plans: its optional POMO term "
                               "(--improve-pomo) uses --baseline shared, no critic")  # fmt: skip
        if self.baseline != "critic" and self.pomo < 2:
            raise HarvestError(
                f"--baseline {self.baseline} needs --pomo >= 2 (a group mean of one is 0)"
            )
        if self.sample_size % self.pomo:
            raise HarvestError("--sample-size must be a multiple of --pomo")
        if self.arm_context == "relative" and not formulation_of(self).one_decoder(self):
            raise HarvestError("--arm-context relative: one decoder for every arm; it needs "
                               "--share-decoders")  # fmt: skip
        arms = _range("--mix-arms", self.mix_arms, 1, MAX_ARMS)
        _range("--mix-targets", self.mix_targets, 1, MAX_TARGETS)
        if noise_levels(self.noise) and self.algo == "improve":
            raise HarvestError("--noise: plans are not kept under outcomes; not with --algo "
                               "improve")  # fmt: skip
        if margin_range(self.mix_margins) and self.instances:
            raise HarvestError("--mix-margins draws fresh instances: not with --instances")
        if (self.mix_arms or self.mix_targets) and self.instances:
            raise HarvestError(
                "--mix-arms/--mix-targets draw fresh instances: not with --instances"
            )
        per_arm = not formulation_of(self).one_decoder(self)
        if arms and arms[0] != arms[1] and per_arm:
            raise HarvestError(
                "--mix-arms: per-arm decoders serve one arm count (add --share-decoders, and "
                "--arm-context relative for any count)"
            )


def _range(flag: str, text: str, low: int, high: int) -> tuple[int, int] | None:
    """'LO-HI' (or 'N') as (LO, HI) within [low, high]; '' is None."""
    if not text:
        return None
    parts = text.split("-")
    try:
        lo, hi = (int(parts[0]), int(parts[-1])) if len(parts) <= 2 else (0, -1)
    except ValueError:
        lo, hi = 0, -1
    if not (low <= lo <= hi <= high):
        raise HarvestError(f"{flag}: expected LO-HI with {low} <= LO <= HI <= {high}, got {text!r}")
    return lo, hi


#: The largest margin ``--mix-margins`` may draw (the issue's physical range is 0 to 0.15 m).
MAX_MIX_MARGIN = 1.0


def margin_range(text: str) -> tuple[float, float] | None:
    """``--mix-margins`` 'LO-HI' as floats in [0, MAX_MIX_MARGIN]; '' is None."""
    if not text:
        return None
    parts = text.split("-")
    try:
        lo, hi = (float(parts[0]), float(parts[-1])) if len(parts) <= 2 else (0.0, -1.0)
    except ValueError:
        lo, hi = 0.0, -1.0
    if not (0.0 <= lo <= hi <= MAX_MIX_MARGIN):  # NaN fails too
        raise HarvestError(
            f"--mix-margins: expected LO-HI with 0 <= LO <= HI <= {MAX_MIX_MARGIN:g}, got {text!r}"
        )
    return lo, hi


def noise_levels(text: str) -> Uncertainty | None:
    """``--noise`` 'P,S' as the outcome model at its top levels; '' is None."""
    if not text:
        return None
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        return Uncertainty(float(parts[0]), float(parts[1]))
    except HarvestError as e:
        why = str(e).removeprefix("key 'uncertainty.").replace("':", ":", 1)
        raise HarvestError(f"--noise {text!r}: {why}") from None
    except ValueError:
        raise HarvestError(
            f"--noise {text!r}: expected P,S: two numbers, the grasp-failure "
            "probability in [0, 1) and the duration noise >= 0"
        ) from None


def draw_noise(cfg: TrainConfig, instances: list, rng: np.random.Generator) -> list | None:
    """Each instance's outcomes under ``--noise`` (levels drawn uniformly up to its top)."""
    top = noise_levels(cfg.noise)
    if top is None:
        return None
    p = rng.uniform(0, top.grasp_failure, len(instances))
    s = rng.uniform(0, top.duration_noise, len(instances))
    return [draw_outcomes(Uncertainty(float(a), float(b)), inst.n_targets, rng)
            for inst, a, b in zip(instances, p, s, strict=True)]  # fmt: skip


def validation_noise(cfg: TrainConfig, instances: list) -> list | None:
    """The validation set's outcomes at the top levels of ``--noise``, instance i from
    ``outcome_rng(val_seed, i)``: the same every validation."""
    top = noise_levels(cfg.noise)
    if top is None:
        return None
    return [draw_outcomes(top, inst.n_targets, outcome_rng(cfg.val_seed, i))
            for i, inst in enumerate(instances)]  # fmt: skip


def with_margins(instances: list, margins: Any) -> list:
    """The instances with these margins (one each); an instance whose homes are too close for
    its margin raises HarvestError naming it (the rules refuse it)."""
    try:
        return [dataclasses.replace(inst, margin=float(g))
                for inst, g in zip(instances, margins, strict=True)]  # fmt: skip
    except HarvestError as e:
        raise HarvestError(f"--mix-margins: {str(e).removeprefix('instance: ')}") from None


def spread_margins(cfg: TrainConfig, instances: list) -> list:
    """A validation set under ``--mix-margins``: margins evenly from LO to HI over the set."""
    span = margin_range(cfg.mix_margins)
    if span is None:
        return instances
    return with_margins(instances, np.linspace(span[0], span[1], len(instances)))


def mix_sizes(cfg: TrainConfig, scenario: Scenario) -> tuple[tuple[int, int], tuple[int, int]]:
    """The (arms, targets) ranges a run draws from: its mix, else the scenario's own sizes."""
    arms = _range("--mix-arms", cfg.mix_arms, 1, MAX_ARMS) or (scenario.arms,) * 2
    targets = _range("--mix-targets", cfg.mix_targets, 1, MAX_TARGETS) or (scenario.targets,) * 2
    return arms, targets


def validation_grid(cfg: TrainConfig, scenario: Scenario) -> list[Scenario]:
    """A mixed run's validation (and model card) scenarios: every arm count of the mix at its
    smallest, middle and largest target counts."""
    (alo, ahi), (nlo, nhi) = mix_sizes(cfg, scenario)
    ns = sorted({nlo, (nlo + nhi) // 2, nhi})
    return [scenario.sized(m, n) for m in range(alo, ahi + 1) for n in ns]


#: Config fields that fix the network's shape: a resumed run must keep them.
ARCHITECTURE = tuple(f.name for f in fields(Architecture))


#: Lower bounds of TrainConfig's numbers (inclusive unless the key is in _POSITIVE).
#: (The network's sizes are bounded by ``policies.model.size_problem``.)
_AT_LEAST = {"updates": 1, "sample_size": 1, "pomo": 1, "batch_size": 1, "ppo_steps": 1,
             "val_size": 1, "val_every": 1, "val_seed": 0, "seed": 0, "threads": 0,
             "gamma": 0.0, "gae_lambda": 0.0, "ent_coef": 0.0, "vf_coef": 0.0, "lr": 0.0,
             "value_clip": 0.0, "lr_final": 0.0, "ent_final": 0.0, "improve_pool": 1,
             "improve_evals": 0, "improve_pomo": 0.0, "improve_steps": 1}  # fmt: skip
_POSITIVE = ("time_limit_min", "clip", "target_kl", "max_grad_norm")


def _check_numbers(cfg: TrainConfig) -> None:
    """Every count and rate of a config in range (so a bad flag fails before any work)."""
    for key in (*_AT_LEAST, *_POSITIVE):
        v = getattr(cfg, key)
        flag = "--" + key.replace("_", "-")
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise HarvestError(f"{flag}: expected a finite number, got {v!r}")
        if key in _POSITIVE and v <= 0:
            raise HarvestError(f"{flag}: must be > 0, got {v}")
        if key in _AT_LEAST and v < _AT_LEAST[key]:
            raise HarvestError(f"{flag}: must be >= {_AT_LEAST[key]}, got {v}")
    for key in ("seed", "val_seed"):  # the one seed bound (OR-Tools' 32 bits, torch's 64)
        check_seed(getattr(cfg, key), "--" + key.replace("_", "-"))
    for key, most in (("improve_pool", MAX_BUFFER), ("improve_evals", MAX_BUDGET_EVALS),
                      ("improve_pomo", 1000.0), ("improve_steps", 1000)):  # fmt: skip
        if getattr(cfg, key) > most:
            raise HarvestError(f"--{key.replace('_', '-')}: must be <= {most:g}, got "
                               f"{getattr(cfg, key)}")  # fmt: skip
    if cfg.threads > MAX_THREADS:
        raise HarvestError(f"--threads: must be <= {MAX_THREADS}, got {cfg.threads}")
    for key in ("gamma", "gae_lambda"):
        if getattr(cfg, key) > 1:
            raise HarvestError(
                f"--{key.replace('_', '-')}: must be in [0, 1], got {getattr(cfg, key)}"
            )
    for key in ("embed_dim", "hidden_dim", "n_layers"):  # the policy's documented sizes
        problem = size_problem(key, getattr(cfg, key))
        if problem:
            raise HarvestError(f"--{key.replace('_', '-')}: {problem}")
    if cfg.embed_dim % PolicyConfig.n_heads:
        raise HarvestError(
            f"--embed-dim: must be a multiple of {PolicyConfig.n_heads} (the attention heads), "
            f"got {cfg.embed_dim}"
        )


def _check_device(name: str) -> None:
    """A device torch has here: 'cpu', or 'cuda[:i]' / 'mps' where one is available."""
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise HarvestError(f"--device: {name!r} is not a device (use cpu, cuda, cuda:N)") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise HarvestError(f"--device {name}: no CUDA device on this machine (use cpu)")
        if dev.index is not None and dev.index >= count:
            raise HarvestError(f"--device {name}: this machine has {count} CUDA device(s)")
    elif dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise HarvestError(f"--device {name}: MPS is not available here (use cpu)")
    elif dev.type != "cpu":
        raise HarvestError(f"--device: {name!r} is not supported (use cpu, cuda, cuda:N, mps)")


# ----------------------------------------------------------------------------- helpers


def gae(
    traj: Trajectory, values: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (T, B) by generalised advantage estimation; V = 0 after the end."""
    T = traj.reward.shape[0]
    v = values * traj.valid
    adv = torch.zeros_like(v)
    last = torch.zeros_like(v[0])
    for t in reversed(range(T)):
        nxt = v[t + 1] if t + 1 < T else torch.zeros_like(v[0])
        delta = traj.reward[t] + gamma * nxt - v[t]
        last = delta + gamma * lam * last * traj.valid[t + 1] if t + 1 < T else delta
        adv[t] = last * traj.valid[t]
    return adv, adv + v


def normalised(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``x`` with zero mean and unit spread over its valid entries (zero elsewhere)."""
    sel = x[valid]
    return (x - sel.mean()) / (sel.std() + 1e-8) * valid


def explained_variance(values: torch.Tensor, returns: torch.Tensor, valid: torch.Tensor) -> float:
    """1 - Var(returns - values) / Var(returns) over the valid entries (1: a perfect critic)."""
    v, r = values[valid].double(), returns[valid].double()
    var = r.var()
    return float(1 - (r - v).var() / var) if var > 0 else float("nan")


def scheduled(cfg: TrainConfig, progress: float) -> tuple[float, float]:
    """(learning rate, entropy bonus) at ``progress`` in [0, 1] of the run (the larger of the
    updates' and the time limit's fractions): constant, or linear to their finals."""
    if cfg.schedule == "constant":
        return cfg.lr, cfg.ent_coef
    return (cfg.lr + (cfg.lr_final - cfg.lr) * progress,
            cfg.ent_coef + (cfg.ent_final - cfg.ent_coef) * progress)  # fmt: skip


class PolicyLoss(nn.Module):
    """Re-evaluates stored transitions; ``forward`` so DistributedDataParallel can wrap it."""

    def __init__(self, policy: HarvestPolicy) -> None:
        super().__init__()
        self.policy = policy
        self.formulation = formulation_of(policy.cfg)

    def forward(self, xyz, row, inputs, state, mask, action, n: int, m: int, critic: bool,
                hidden=None, prev=None, enc: Encoded | None = None):  # fmt: skip
        """``enc``: the encoding of every instance of ``xyz`` with its graph, when the caller
        kept the rollout's (one minibatch of the whole batch); else each instance this
        minibatch holds is encoded here, once."""
        dev = next(self.policy.parameters()).device  # rollouts live on the CPU
        xyz, row, inputs, state, mask, action = (
            x.to(dev) for x in (xyz, row, inputs, state, mask, action)
        )
        if enc is None:
            used, row = torch.unique(row, return_inverse=True)
            xyz = xyz[used]
            enc = self.policy.encode(xyz)
        # A recurrent decoder: one GRU step from each decision's recorded hidden state (policies/
        # thesis.py: truncated BPTT of one step).
        carry = None if hidden is None else Carry(hidden.to(dev), prev.to(dev))
        logits = self.formulation.logits(self.policy, enc, inputs, mask, row, carry=carry)
        logp_all = logits.log_softmax(1)
        logp = logp_all.gather(1, action[:, None]).squeeze(1)
        p = logp_all.exp()
        entropy = -(p * logp_all.masked_fill(~mask, 0.0)).sum(1)
        value = None
        if critic:  # the raw (normalised) output, embeddings once per instance
            emb = self.policy.critic_embeddings(xyz, enc)
            value = self.policy.critic_output(state, n, m, emb, row)
        return logp, entropy, value


def _epoch_draw(size: int, seed: int, rank: int, start: int, count: int) -> list[int]:
    """Pool indices ``start .. start + count - 1`` of a stream of shuffled epochs (each a
    fresh permutation of the pool, from the seed, the rank and the epoch: resumes exactly)."""
    out = []
    for pos in range(start, start + count):
        epoch, i = divmod(pos, size)
        if i == 0 or not out:
            perm = np.random.default_rng([seed, rank, epoch]).permutation(size)
        out.append(int(perm[i]))
    return out


def _carry_rows(flat: dict, sel: torch.Tensor) -> dict:
    """The recorded carry of the selected transitions, as PolicyLoss's keyword arguments."""
    return {k: flat[k][sel] for k in ("hidden", "prev") if k in flat}


# ----------------------------------------------------------------------------- training


#: The most processes of a data-parallel run (``WORLD_SIZE``).
MAX_WORLD_SIZE = 1024


def dist_env() -> tuple[int, int, int]:
    """(WORLD_SIZE, RANK, LOCAL_RANK) as torchrun sets them (unset or empty: 1, 0, 0); each a
    plain decimal integer, 1 <= WORLD_SIZE <= MAX_WORLD_SIZE and both ranks below it, else a
    one-line HarvestError naming the variable."""

    def read(name: str, default: int, lo: int, hi: int) -> int:
        text = os.environ.get(name, "").strip()
        if not text:
            return default
        if not re.fullmatch(r"[0-9]{1,7}", text) or not lo <= int(text) <= hi:
            raise HarvestError(f"environment variable {name}: expected an integer in {lo}..{hi}, "
                               f"got {text[:40]!r}")  # fmt: skip
        return int(text)

    world = read("WORLD_SIZE", 1, 1, MAX_WORLD_SIZE)
    return world, read("RANK", 0, 0, world - 1), read("LOCAL_RANK", 0, 0, world - 1)


class StopRequest:
    """SIGTERM or SIGINT during training (also a SIGINT that the shell set to be ignored, as it
    does for a background job ``train ... &``): the first asks the run to stop after the update
    in progress, which then validates, checkpoints and writes its summary as at the time limit
    (so it can be resumed with ``--resume`` and published); a second stops it at once
    (:class:`~marl_harvest.atomic.Terminated`: temp files removed, the last checkpoint kept).
    The handlers are installed in the main thread only, and restored afterwards."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self) -> None:
        self.signum: int | None = None  # the signal that asked, once one did
        self._old: dict[int, object] = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            raise Terminated(128 + signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""


def exit_code(summary: dict) -> int:
    """The process's exit status for a run's summary: 0, or 128 + the signal that stopped it
    (143 for SIGTERM, 130 for SIGINT), the status a signal's default action would give."""
    name = summary.get("stopped_by")
    return 128 + int(signal.Signals[name]) if name else 0


def train(cfg: TrainConfig) -> dict:
    """Run the training; returns a summary (also written to ``summary.json``). A SIGTERM or
    SIGINT stops it after the update in progress, checkpointed, its summary written (see
    :class:`StopRequest`); the summary's ``stopped_by`` then names the signal."""
    with StopRequest() as stop:
        return _train(cfg, stop)


@dataclass
class _Run:
    """One run's process, network, optimiser, random streams and folder: what its steps share."""

    cfg: TrainConfig
    world: int
    rank: int
    device: torch.device
    policy: HarvestPolicy
    optimizer: torch.optim.Optimizer
    data_rng: np.random.Generator  # instance draws, per rank
    sample_gen: torch.Generator  # sampling and minibatch order, per rank
    out: Path = Path()
    buffer: PlanBuffer | None = None  # --algo improve: the best plan per pool instance


def _join(cfg: TrainConfig) -> tuple[int, int, torch.device]:
    """(WORLD_SIZE, RANK, device) of this process; a data-parallel one joins its process group."""
    world, rank, local_rank = dist_env()
    device = torch.device(cfg.device)
    if world > 1:
        if device.type == "cuda":  # one GPU per rank
            device = torch.device("cuda", local_rank)
            torch.cuda.set_device(device)
        try:
            torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        except (ValueError, RuntimeError) as e:  # e.g. no MASTER_ADDR: not started by torchrun
            raise HarvestError(
                f"WORLD_SIZE={world}: cannot join the process group ({_first_line(e)}); start a "
                "data-parallel run with torchrun"
            ) from None
    return world, rank, device


def warm_start(cfg: TrainConfig, policy: HarvestPolicy) -> None:
    """``--init``: ``policy`` takes the file's weights, once its architecture matches the run's
    (a shared decoder: any arm count; an arm-id shared decoder widens to a relative one; a
    different critic starts fresh)."""
    pcfg = policy.cfg
    src = load_policy(cfg.init, upgrade=True)  # a layout-1 file: its margin weights start at 0
    # A shared decoder serves any arm count up to its arm-id table: n_arms may differ.
    # The critic may differ: the actors are what is fine-tuned, a new critic starts fresh.
    ignore = ({"n_arms"} if pcfg.share_decoders else set()) | {"critic"}
    # A shared arm-id decoder warm-starts a relative-context one (see widen_to_relative).
    to_relative = src.cfg.arm_context == "id" and pcfg.arm_context == "relative"
    shared_src = formulation_of(src.cfg).one_decoder(src.cfg)
    ignore |= {"arm_context", "max_arms"} if to_relative and shared_src else set()
    theirs, ours = asdict(src.cfg), asdict(pcfg)
    diff = {k: (v, ours[k]) for k, v in theirs.items() if v != ours[k] and k not in ignore}
    if diff:
        raise HarvestError(f"--init {cfg.init}: its architecture differs (file, run): {diff}")
    weights = src.state_dict()
    if to_relative:
        print(f"train: --init {cfg.init}: its shared decoder uses arm ids; the run's is "
              "relative: its roles start as the arm ids that had them, the rail features at 0",
              file=sys.stderr)  # fmt: skip
        weights = widen_to_relative(weights, src.cfg.n_arms)
    if src.cfg.critic != pcfg.critic:
        print(f"train: --init {cfg.init}: its critic is {src.cfg.critic!r}, this run's "
              f"{pcfg.critic!r}: the actors are loaded, the critic starts fresh",
              file=sys.stderr)  # fmt: skip
        fresh = {k: v for k, v in policy.state_dict().items() if k.startswith("critic.")}
        weights = {k: v for k, v in weights.items() if not k.startswith("critic.")} | fresh
    try:  # (load_policy checked the file's weights against its own config)
        policy.load_state_dict(weights)
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        raise HarvestError(f"--init {cfg.init}: its weights do not fit this run "
                           f"({_first_line(e)})") from None  # fmt: skip


def resume(run: _Run) -> tuple[int, float, list, float]:
    """``--resume``: the run's network, optimiser and random streams from its ``last.pt``
    (checked first); returns (update, best validation makespan, metrics rows, wall seconds)."""
    cfg, rank = run.cfg, run.rank
    ck = load_checkpoint(Path(cfg.resume) / "last.pt", cfg, run.world, run.policy, run.optimizer)
    try:
        run.policy.load_state_dict(ck["model"])
        run.optimizer.load_state_dict(ck["optimizer"])
        run.data_rng.bit_generator.state = ck["data_rng"][rank]
        run.sample_gen.set_state(ck["sample_gen"][rank])
        if cfg.algo == "improve":
            run.buffer = ck["improve_buffer"][rank]
    except (RuntimeError, ValueError, KeyError, TypeError) as e:
        raise HarvestError(
            f"--resume {cfg.resume}: last.pt does not fit this run ({_first_line(e)})"
        ) from None
    metrics = ck["metrics"]
    return ck["update"], ck["best_val"], metrics, metrics[-1]["wall_s"] if metrics else 0.0


def _nothing_left(run: _Run, update: int, best_val: float, metrics: list, wall: float,
                  commit: str) -> dict:  # fmt: skip
    """The summary of a resumed run that is already at its ``--updates``."""
    print(
        f"train: nothing left to do: --resume {run.cfg.resume} is at update {update} of "
        f"--updates {run.cfg.updates} (raise --updates to continue)",
        file=sys.stderr,
    )
    return {
        "config": asdict(run.cfg),
        "updates": update,
        "wall_s": wall,
        "best_val_makespan": best_val,
        "git_commit": commit,
        "episodes": metrics[-1]["episodes"] if metrics else 0,
        "world_size": run.world,
        "nothing_left": True,
    }


def _pool_shape(cfg: TrainConfig, pool: list) -> tuple[int, int]:
    """(targets, arms) of an ``--instances`` pool, which must all have one shape (checked
    before any folder is made)."""
    n, m = pool[0].n_targets, pool[0].n_arms
    for i, inst in enumerate(pool):
        if (inst.n_targets, inst.n_arms) != (n, m):
            raise HarvestError(
                f"--instances {cfg.instances}: instance {i} has {inst.n_arms} arms and "
                f"{inst.n_targets} targets; training needs the shape of instance 0 "
                f"({m} arms, {n} targets)"
            )
    return n, m


def _draw(run: _Run, scenario: Scenario, pool: list | None, update: int, n_inst: int,
          n: int, m: int) -> tuple[list, list[Key], int, int]:  # fmt: skip
    """One update's ``n_inst`` instances, their keys (``--algo improve``'s buffer: (arms,
    targets, index in the pool); [] for the other algorithms' fresh draws) and their (targets,
    arms): fresh draws (a mixed run draws this update's sizes first), from ``--instances`` (at
    random, or in shuffled epochs), or from the improve pool of this update's size."""
    cfg, rng = run.cfg, run.data_rng
    if pool is not None and cfg.pool_epochs:
        at = update * n_inst
        idx = _epoch_draw(len(pool), cfg.seed, run.rank, at, n_inst)
        return [pool[i] for i in idx], [(m, n, i) for i in idx], n, m
    if pool is not None:
        idx = [int(i) for i in rng.integers(0, len(pool), size=n_inst)]
        return [pool[i] for i in idx], [(m, n, i) for i in idx], n, m
    drawn = scenario
    if cfg.mix_arms or cfg.mix_targets:  # drawn only in mixed runs: others stay as they were
        (arms_lo, arms_hi), (targets_lo, targets_hi) = mix_sizes(cfg, scenario)
        m = int(rng.integers(arms_lo, arms_hi + 1))
        n = int(rng.integers(targets_lo, targets_hi + 1))
        drawn = scenario.sized(m, n)
    span = margin_range(cfg.mix_margins)
    if cfg.algo == "improve":  # a finite pool per size: instances come back to their plans
        keys = [(m, n, int(i)) for i in rng.integers(0, cfg.improve_pool, size=n_inst)]
        return [pool_instance(scenario, cfg.seed, k, span) for k in keys], keys, n, m
    seeds = rng.integers(0, 2**63 - 1, size=n_inst)
    out = [drawn.draw(1, int(s))[0] for s in seeds]
    if span:  # drawn only then: other runs stay as they were
        out = with_margins(out, rng.uniform(span[0], span[1], size=n_inst))
    return out, [], n, m


def _instances(run: _Run, scenario: Scenario, pool: list | None, update: int, n_inst: int,
               n: int, m: int) -> tuple[list, list[Key], list, HarvestSim, int, int]:  # fmt: skip
    """One update's instances (:func:`_draw`), their ``pomo`` copies (on the symmetric images
    with ``--augment``), copy-major, and the simulator of the copies."""
    base, keys, n, m = _draw(run, scenario, pool, update, n_inst, n, m)
    views = range(run.cfg.pomo)
    copies = [transform(inst, v if run.cfg.augment else 0) for v in views for inst in base]
    luck = draw_noise(run.cfg, base, run.data_rng)  # a copy shares its instance's luck
    outcomes = None if luck is None else [o for _ in views for o in luck]
    sim = HarvestSim.from_instances(copies, dtype=torch.float32, outcomes=outcomes)
    return base, keys, copies, sim, n, m


def _sample(run: _Run, sim: HarvestSim, n_inst: int) -> tuple[Encoded | None, Trajectory | None]:
    """The update's sampled rollouts of ``sim``, recorded unless ``--algo improve`` has no POMO
    term, and (reinforce, improve; one process) the encoding the loss differentiates: the
    rollout's own, kept with its graph (one encoder pass per update, not two)."""
    cfg, policy = run.cfg, run.policy
    first = torch.arange(sim.B) // n_inst if cfg.pomo_starts else None
    enc = None
    one_step = cfg.algo == "reinforce" or cfg.algo == "improve" and cfg.improve_steps == 1
    if one_step and run.world == 1:
        enc = policy.encode(sim.targets.to(run.device, next(policy.parameters()).dtype))
    record = cfg.algo != "improve" or cfg.improve_pomo > 0
    traj = rollout(policy, sim, greedy=False, generator=run.sample_gen, first=first,
                   record=record, enc=None if enc is None else enc.detached(),
                   keep_state=cfg.baseline != "shared")  # fmt: skip
    return enc, traj if isinstance(traj, Trajectory) else None


def critic_values(run: _Run, tr: Trajectory, n: int, m: int) -> torch.Tensor:
    """V (T, B) of every recorded state, in makespan units; embeddings once per instance.
    One batched call per step: all T * B states at once would hold T * B * n * d floats."""
    policy, device = run.policy, run.device
    with torch.no_grad():
        emb = policy.critic_embeddings(tr.xyz.to(device))
        return torch.stack([policy.value(tr.state[t].to(device), n, m, emb).cpu()
                            for t in range(tr.state.shape[0])])  # fmt: skip


def advantages(
    cfg: TrainConfig,
    traj: Trajectory,
    groups: int,
    values: torch.Tensor | None = None,
    value_norm: ValueNorm | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(advantages, critic targets, old values), each (T, B), of one update's rollouts (``B =
    pomo * groups`` episodes, copy-major), by ``cfg.baseline``: ``shared``, each episode's
    makespan against its instance's pomo group mean; ``critic``, GAE on the critic's
    ``values``; ``shared+critic``, the normalised sum of both; then (``norm_adv``) normalised.
    The targets are GAE's (or Monte-Carlo) returns, normalised by ``value_norm`` after it
    takes them in (zeros without a critic)."""
    T, B = traj.valid.shape
    with torch.no_grad():
        ret = old_v = torch.zeros(T, B)  # no critic to fit under the shared baseline
        if cfg.baseline != "critic":
            ms = traj.makespan.view(cfg.pomo, groups)
            adv_ep = -(ms - ms.mean(0, keepdim=True)).reshape(-1)  # (B,)
            adv = adv_ep[None, :].expand(T, B) * traj.valid
            if cfg.baseline == "shared+critic":
                adv = normalised(adv, traj.valid)
        if values is not None:
            gae_adv, ret = gae(traj, values, cfg.gamma, cfg.gae_lambda)
            if cfg.critic_target == "mc":
                ret = gae(traj, values, cfg.gamma, 1.0)[1]
            if cfg.baseline == "critic":
                adv = gae_adv
            else:
                adv = adv + normalised(gae_adv, traj.valid)
            if value_norm is not None:
                value_norm.update(ret[traj.valid])
                ret, old_v = value_norm.normalize(ret), value_norm.normalize(values)
            else:
                old_v = values
        if cfg.norm_adv:
            adv = normalised(adv, traj.valid)
    return adv, ret, old_v


def _reinforce_loss(cfg: TrainConfig, logp, old, a, episodes: int):
    """Sum of log-probs per episode times its advantage, averaged over episodes (no KL)."""
    return -(a * logp).sum() / max(episodes, 1), None


def _a2c_loss(cfg: TrainConfig, logp, old, a, episodes: int):
    """Mean of log-prob times advantage; the approximate KL to the rollout's policy."""
    ratio = (logp - old).exp()
    return -(a * logp).mean(), float(((ratio - 1) - (logp - old)).mean().detach())


def _ppo_loss(cfg: TrainConfig, logp, old, a, episodes: int):
    """PPO's clipped surrogate; the approximate KL to the rollout's policy."""
    ratio = (logp - old).exp()
    pg = -torch.min(ratio * a, ratio.clamp(1 - cfg.clip, 1 + cfg.clip) * a).mean()
    return pg, float(((ratio - 1) - (logp - old)).mean().detach())


#: ``--algo``'s policy losses: (cfg, log-probs, the rollout's log-probs, advantages, episodes
#: in the minibatch) -> (loss, approximate KL or None).
LOSSES = {"reinforce": _reinforce_loss, "a2c": _a2c_loss, "ppo": _ppo_loss}


def value_loss(cfg: TrainConfig, value, ret, old):
    """The critic's squared error, clipped around the old values (PPO/MAPPO) when
    ``value_clip`` > 0."""
    vloss = (value - ret).pow(2)
    if cfg.value_clip > 0:
        v_clip = old + (value - old).clamp(-cfg.value_clip, cfg.value_clip)
        vloss = torch.max(vloss, (v_clip - ret).pow(2))
    return vloss.mean()


def _gradient_steps(run: _Run, model: nn.Module, traj: Trajectory, targets: tuple, n: int,
                    m: int, ent_coef: float, enc: Encoded | None) -> tuple[float, ...]:  # fmt: skip
    """The update's gradient steps on its valid transitions: one (reinforce, a2c) or up to
    ``ppo_steps`` epochs of minibatches (PPO stops past ``target_kl``). Returns the last
    step's (loss, entropy, gradient norm), the last epoch's KL and the last value loss."""
    cfg, sample_gen = run.cfg, run.sample_gen
    adv, ret, old_v = targets
    uses_critic = cfg.baseline != "shared"
    T, B = traj.valid.shape
    # Forced first actions (pomo_starts) stay in the loss although they were not sampled:
    # the shared baseline then ranks the starts, which teaches the greedy first decision
    # (POMO instead tries every start at inference). Left out, the overfit test stalls.
    idx = traj.valid.nonzero()  # (N, 2): t, b
    tt, bb = idx[:, 0], idx[:, 1]
    flat = {"row": bb, "inputs": traj.inputs[tt, bb], "state": traj.state[tt, bb],
            "mask": traj.mask[tt, bb], "action": traj.action[tt, bb],
            "logp": traj.logp[tt, bb], "adv": adv[tt, bb], "ret": ret[tt, bb],
            "old_v": old_v[tt, bb]}  # fmt: skip
    if traj.hidden is not None:  # a recurrent decoder's carry (see PolicyLoss)
        flat |= {"hidden": traj.hidden[tt, bb], "prev": traj.prev[tt, bb]}
    steps = cfg.ppo_steps if cfg.algo == "ppo" else 1
    ep_per_mb = B if cfg.algo == "reinforce" else min(cfg.batch_size, B)
    loss_v = ent_v = gn_v = kl_v = vloss_v = 0.0
    for _ in range(steps):
        order = torch.randperm(B, generator=sample_gen)
        kl_sum = 0.0
        for lo in range(0, B, ep_per_mb):
            eps = torch.zeros(B, dtype=torch.bool)
            eps[order[lo : lo + ep_per_mb]] = True
            sel = eps[flat["row"]]
            logp, ent, value = model(traj.xyz, flat["row"][sel], flat["inputs"][sel],
                                     flat["state"][sel], flat["mask"][sel],
                                     flat["action"][sel], n, m,
                                     uses_critic, enc=enc,
                                     **_carry_rows(flat, sel))  # fmt: skip
            a, old = (flat[k][sel].to(logp.device) for k in ("adv", "logp"))
            pg, kl = LOSSES[cfg.algo](cfg, logp, old, a, int(eps.sum()))
            if kl is not None:
                kl_sum += kl
            loss = pg - ent_coef * ent.mean()
            if uses_critic:
                ret_t, old_t = (flat[k][sel].to(value.device) for k in ("ret", "old_v"))
                vloss = value_loss(cfg, value, ret_t, old_t)
                loss = loss + cfg.vf_coef * vloss
                vloss_v = float(vloss.detach())
            gn_v = _step(run, loss)
            loss_v, ent_v = float(loss.detach()), float(ent.detach().mean())
        kl_v = kl_sum / max(1, math.ceil(B / ep_per_mb))
        if cfg.algo == "ppo":
            kl_t = torch.tensor(kl_v, device=run.device)
            if run.world > 1:
                torch.distributed.all_reduce(kl_t)
                kl_t /= run.world
            if float(kl_t) > cfg.target_kl:
                break
    return loss_v, ent_v, gn_v, kl_v, vloss_v


def _imitation_data(
    run: _Run, keys: list[Key], base: list, copies: list, sim: HarvestSim, update: int,
    enc: Encoded | None,
) -> tuple[Trajectory, torch.Tensor, float]:  # fmt: skip
    """``--algo improve``: the buffer takes this update's proposals (the best sampled rollout of
    each instance, polished with ``--improve-evals``), then the simulator follows the kept
    plans on the update's copies, recording what the policy sees. Returns that trajectory, the
    rows that may be imitated (:func:`~marl_harvest.improve.imitable`) and the mean makespan of
    the kept plans."""
    cfg, buffer = run.cfg, cast(PlanBuffer, run.buffer)
    rng = np.random.default_rng([cfg.seed, run.rank, update])
    propose(buffer, keys, base, best_rollouts(sim, base), cfg.improve_evals, rng)
    plans = teacher_plans(buffer, keys, len(copies) // len(base))
    follow = HarvestSim.from_instances(copies)  # float64, as the plans (their start times)
    teacher = PlanTeacher(follow, plans)
    demo = cast(Trajectory, rollout(run.policy, follow, record=True, teacher=teacher,
                                    enc=None if enc is None else enc.detached(),
                                    keep_state=False))  # fmt: skip
    ok = imitable(follow, plans, torch.as_tensor(teacher.off), base)
    for i in (~ok[: len(base)]).nonzero().flatten().tolist():  # a kept plan that fails goes
        buffer.plans.pop(keys[i], None)  # (e.g. from a crafted checkpoint): the key is free
    kept = [p.makespan for p in plans[: len(base)] if math.isfinite(p.makespan)]
    return demo, ok, float(np.mean(kept)) if kept else math.inf


def _imitation_step(run: _Run, model: nn.Module, demo: Trajectory, ok: torch.Tensor,
                    traj: Trajectory | None, adv: torch.Tensor | None, n: int, m: int,
                    ent_coef: float, enc: Encoded | None) -> tuple[float, ...]:  # fmt: skip
    """The gradient steps of ``--algo improve`` (``--improve-steps``, each on a shuffled share of
    the update's episodes): the mean cross-entropy of the followed plans' decisions on the
    imitable rows, plus ``--improve-pomo`` times the POMO loss of the sampled rollouts
    (``traj``, ``adv``), in one pass (the two share the update's copies). Returns the last
    step's (cross-entropy, entropy, gradient norm) and (0, 0), like :func:`_gradient_steps`."""
    cfg = run.cfg
    parts = []
    for tr, w in ((demo, None), (traj, adv)):
        if tr is None:
            continue
        # Every recorded decision takes part (a row left out has weight 0), so every share of
        # episodes has rows and every rank of a data-parallel run takes the same steps.
        tt, bb = tr.valid.nonzero(as_tuple=True)
        part = {"row": bb, "inputs": tr.inputs[tt, bb], "state": tr.state[tt, bb],
                "mask": tr.mask[tt, bb], "action": tr.action[tt, bb],
                "imitate": ok[bb] if w is None else torch.zeros(len(bb), dtype=torch.bool),
                "adv": cfg.improve_pomo * w[tt, bb] if w is not None
                else torch.zeros(len(bb))}  # fmt: skip
        if tr.hidden is not None:  # a recurrent decoder's carry (see PolicyLoss)
            part |= {"hidden": tr.hidden[tt, bb], "prev": cast(torch.Tensor, tr.prev)[tt, bb]}
        parts.append(part)
    flat = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    B, steps = demo.valid.shape[1], cfg.improve_steps
    order = torch.randperm(B, generator=run.sample_gen) if steps > 1 else torch.arange(B)
    out: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    for i in range(steps):  # (steps <= episodes, checked with the config: no share is empty)
        eps = torch.zeros(B, dtype=torch.bool)
        eps[order[i * B // steps : (i + 1) * B // steps]] = True
        sel = eps[flat["row"]]
        d = flat["imitate"][sel]
        logp, ent, _ = model(demo.xyz, flat["row"][sel], flat["inputs"][sel], flat["state"][sel],
                             flat["mask"][sel], flat["action"][sel], n, m, False,
                             enc=enc if steps == 1 else None, **_carry_rows(flat, sel))  # fmt: skip
        w = torch.where(d, 1.0 / max(int(d.sum()), 1), flat["adv"][sel] / int(eps.sum()))
        loss = -(w.to(logp.device) * logp).sum() - ent_coef * ent.mean()
        gn = _step(run, loss)
        dd = d.to(logp.device)
        ce = float(-logp[dd].detach().mean()) if bool(d.any()) else 0.0
        out = (ce, float(ent[dd].detach().mean()) if bool(d.any()) else 0.0, gn, 0.0, 0.0)
    return out


def _step(run: _Run, loss: torch.Tensor) -> float:
    """One optimiser step on ``loss`` (gradients clipped to ``--max-grad-norm``); returns the
    gradient norm before clipping."""
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gn = nn.utils.clip_grad_norm_(run.policy.parameters(), run.cfg.max_grad_norm)
    run.optimizer.step()
    return float(gn)


def _validation_grid(cfg: TrainConfig, scenario: Scenario) -> list[tuple[list, float]]:
    """A mixed run's validation sets, each with nearest neighbour's mean makespan on it."""
    from marl_harvest.solvers import get_solver

    grid = []
    for sc in validation_grid(cfg, scenario):
        vs = spread_margins(cfg, sc.generate(cfg.val_size, cfg.val_seed))
        nn_ms = [p.makespan for p in get_solver("nearest_neighbour").solve(vs)]
        grid.append((vs, float(np.mean(nn_ms))))
    return grid


def _validate(
    run: _Run, val_set: list, val_grid: list, n: int, m: int
) -> tuple[float, float | str]:
    """Greedy mean makespan of the validation set, and (with a critic) the critic's explained
    variance on the held-out states of those rollouts ('' without one). A mix of sizes: the
    mean over the grid's sets of the greedy mean makespan over nearest neighbour's (scales
    differ by 20x across the grid; the critic's EV is left out: its states differ in shape)."""
    cfg, policy = run.cfg, run.policy
    policy.eval()
    if val_grid:
        ratios = [float(rollout(policy, HarvestSim.from_instances(vs, dtype=torch.float32))
                        .mean()) / nn_mean for vs, nn_mean in val_grid]  # fmt: skip
        policy.train()
        return float(np.mean(ratios)), ""
    sim = HarvestSim.from_instances(
        val_set, dtype=torch.float32, outcomes=validation_noise(cfg, val_set)
    )
    if cfg.baseline == "shared":
        ms = rollout(policy, sim)
        policy.train()
        return float(ms.mean()), ""
    vt = rollout(policy, sim, record=True)
    with torch.no_grad():
        values = critic_values(run, vt, n, m)
    returns = gae(vt, torch.zeros_like(values), cfg.gamma, 1.0)[1]  # Monte-Carlo
    policy.train()
    return float(vt.makespan.mean()), round(explained_variance(values, returns, vt.valid), 6)


def _checkpoint(run: _Run, update: int, best_val: float, metrics: list) -> None:
    """``last.pt`` (every rank's random streams: each takes part) and ``metrics.csv``."""
    rngs = _gather(run.data_rng.bit_generator.state, run.world)
    gens = _gather(run.sample_gen.get_state(), run.world)
    bufs = _gather(run.buffer.state(), run.world) if run.buffer is not None else None
    if run.rank:
        return
    state = {"model": run.policy.state_dict(), "optimizer": run.optimizer.state_dict(),
             "data_rng": rngs, "sample_gen": gens, "update": update,
             "best_val": best_val, "metrics": metrics, "config": asdict(run.cfg)}  # fmt: skip
    if bufs is not None:
        state["improve_buffer"] = bufs
    atomic_torch_save(run.out / "last.pt", state)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRICS)
    w.writeheader()
    w.writerows(metrics)
    atomic_text(run.out / "metrics.csv", buf.getvalue())


def _tensorboard(out: Path):
    """A TensorBoard writer in ``out/tensorboard`` when it is installed (the CSV always)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))


def _finish(run: _Run, stop: StopRequest, update: int, best_val: float, metrics: list,
            commit: str) -> dict:  # fmt: skip
    """The run's summary (``summary.json``; a data-parallel run checks its replicas agree)."""
    cfg, world, out = run.cfg, run.world, run.out
    summary = {"config": asdict(cfg), "updates": update, "wall_s": metrics[-1]["wall_s"],
               "best_val_makespan": best_val, "git_commit": commit,
               "episodes": metrics[-1]["episodes"], "world_size": world}  # fmt: skip
    if stop.signum is not None:
        summary["stopped_by"] = stop.name
    if world > 1:  # the replicas must hold the same parameters after every update
        flat = torch.cat([p.detach().reshape(-1) for p in run.policy.parameters()])
        every = [torch.zeros_like(flat) for _ in range(world)]
        torch.distributed.all_gather(every, flat)
        summary["replicas_identical"] = all(torch.equal(every[0], x) for x in every[1:])
    if run.rank == 0:
        atomic_text(out / "summary.json", json.dumps(summary, indent=1) + "\n")
        if stop.signum is not None:
            print(f"train: stopped by {stop.name} after update {update}: {out}/last.pt and "
                  f"{out}/summary.json written (continue with --resume {out})",
                  file=sys.stderr)  # fmt: skip
    if world > 1:
        torch.distributed.destroy_process_group()
    return summary


def _train(cfg: TrainConfig, stop: StopRequest) -> dict:
    commit = git_commit()  # the code this run trains with, recorded before anything changes
    world, rank, device = _join(cfg)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    scenario = load_scenario(cfg.scenario) if cfg.scenario else Scenario()
    n, m = scenario.targets, scenario.arms
    pool = read_instances(cfg.instances) if cfg.instances else None
    if pool is not None:
        n, m = _pool_shape(cfg, pool)

    # 1. The network, its optimiser and the random streams: fresh, warm-started or resumed.
    torch.manual_seed(cfg.seed)
    pcfg = PolicyConfig(n_arms=m, **{k: getattr(cfg, k) for k in ARCHITECTURE})
    policy = HarvestPolicy(pcfg).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    run = _Run(cfg, world, rank, device, policy, optimizer, np.random.default_rng([cfg.seed, rank]),
               torch.Generator().manual_seed(cfg.seed * 1000 + rank))  # fmt: skip
    start_update, best_val, metrics, wall_before = 0, math.inf, [], 0.0
    run.buffer = PlanBuffer() if cfg.algo == "improve" else None
    if cfg.init and not cfg.resume:
        warm_start(cfg, policy)
    if cfg.resume:
        start_update, best_val, metrics, wall_before = resume(run)
        if start_update >= cfg.updates:
            return _nothing_left(run, start_update, best_val, metrics, wall_before, commit)

    # 2. The run's folder (checked against its inputs, before the work, and once --init's and
    # --resume's files are checked, so a bad one leaves no folder behind), the validation sets.
    run.out = out = run_folder(cfg)
    model = loss_mod = PolicyLoss(policy)
    if world > 1:
        model = nn.parallel.DistributedDataParallel(loss_mod, find_unused_parameters=True)
    on_pool = pool is not None and cfg.val_on_pool
    val_set = pool[: cfg.val_size] if on_pool else scenario.generate(cfg.val_size, cfg.val_seed)
    val_set = spread_margins(cfg, val_set)
    mixed = bool(cfg.mix_arms or cfg.mix_targets)
    val_grid = _validation_grid(cfg, scenario) if mixed else []
    n_inst = cfg.sample_size // cfg.pomo
    uses_critic = cfg.baseline != "shared"
    tb = _tensorboard(out) if rank == 0 else None
    t0 = time.perf_counter() - wall_before
    # This process's CPU time: on a shared machine the fair clock for comparing runs.
    c0 = time.process_time() - (float(metrics[-1].get("cpu_s") or 0.0) if metrics else 0.0)

    def elapsed() -> float:
        """Seconds of the run so far on the time limit's clock."""
        return time.process_time() - c0 if cfg.clock == "cpu" else time.perf_counter() - t0

    quiet = rank != 0 or not sys.stderr.isatty()
    bar = tqdm(range(start_update, cfg.updates), initial=start_update, total=cfg.updates,
               desc="train", file=sys.stderr, disable=quiet)  # fmt: skip
    update = start_update
    for update in bar:
        # 3. Instances: n_inst draws, each rolled out pomo times (on its images).
        base, keys, copies, sim, n, m = _instances(run, scenario, pool, update, n_inst, n, m)
        enc, traj = _sample(run, sim, n_inst)
        train_ms = float(sim.makespan.mean())

        # 4. Advantages (and the critic's targets, normalised by the updated statistics).
        progress = max((update + 1) / cfg.updates, elapsed() / (60 * cfg.time_limit_min))
        lr, ent_coef = scheduled(cfg, min(progress, 1.0))
        for group in optimizer.param_groups:
            group["lr"] = lr
        values = critic_values(run, traj, n, m) if uses_critic and traj is not None else None
        targets = advantages(cfg, traj, n_inst, values, policy.value_norm) if traj else None

        # 5. Gradient steps on the valid transitions (improve: on the kept plans' decisions).
        if cfg.algo == "improve":
            demo, ok, kept = _imitation_data(run, keys, base, copies, sim, update, enc)
            imitated, teacher_ms = round(float(ok.float().mean()), 6), round(kept, 6)
            adv = targets[0] if targets else None
            steps = _imitation_step(run, model, demo, ok, traj, adv, n, m, ent_coef, enc)
        else:
            imitated = teacher_ms = ""
            steps = _gradient_steps(run, model, cast(Trajectory, traj), cast(tuple, targets), n,
                                    m, ent_coef, enc)  # fmt: skip
        loss_v, ent_v, gn_v, kl_v, vloss_v = steps

        # 6. Metrics, validation, checkpoints.
        row = {"update": update + 1, "episodes": (update + 1) * cfg.sample_size * world,
               "wall_s": round(time.perf_counter() - t0, 3),
               "cpu_s": round(time.process_time() - c0, 3),
               "train_makespan": round(train_ms, 6), "val_makespan": "",
               "loss": round(loss_v, 6), "entropy": round(ent_v, 6), "grad_norm": round(gn_v, 6),
               "kl": round(kl_v, 6), "lr": lr, "value_loss": round(vloss_v, 6) if uses_critic
               else "", "critic_ev": "", "teacher_makespan": teacher_ms,
               "imitated": imitated}  # fmt: skip
        last = update + 1 == cfg.updates or elapsed() > 60 * cfg.time_limit_min
        last = last or stop.signum is not None  # a SIGTERM/SIGINT: stop as at the time limit
        if world > 1:  # every rank stops at the same update (clocks differ, signals too)
            flag = torch.tensor(float(last), device=device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            last = bool(flag)
        if (update + 1) % cfg.val_every == 0 or last:
            v, row["critic_ev"] = _validate(run, val_set, val_grid, n, m)
            row["val_makespan"] = round(v, 6)
            if v < best_val and rank == 0:
                best_val = v
                save_policy(out / "best.pt", policy, {"update": update + 1, "val_makespan": v})
        metrics.append(row)
        if tb is not None:
            for k, v in row.items():
                if k not in ("update", "episodes") and v != "":
                    tb.add_scalar(k, v, row["episodes"])
        if row["val_makespan"] != "":
            _checkpoint(run, update + 1, best_val, metrics)
            bar.set_postfix(train=f"{row['train_makespan']:.3f}", val=f"{row['val_makespan']:.3f}")
        if last:
            break

    # 7. The last checkpoint and the summary.
    bar.close()
    if tb is not None:
        tb.close()
    _checkpoint(run, update + 1, best_val, metrics)
    return _finish(run, stop, update + 1, best_val, metrics, commit)


#: The files a run writes in its folder (and ``tensorboard/``).
RUN_FILES = ("last.pt", "best.pt", "metrics.csv", "summary.json")


def run_folder(cfg: TrainConfig) -> Path:
    """``cfg.out``, made, once its files may be written: none a link or another kind of file,
    none the scenario, instances or ``--init`` file; ``--resume``'s own files only when the
    run continues in its own folder."""
    out = Path(cfg.out)
    gate = OutputGate(cfg.scenario, cfg.instances, "" if cfg.resume else cfg.init)
    resume = Path(cfg.resume) if cfg.resume else None
    in_place = resume is not None and resume.is_dir() and out.is_dir() and resume.samefile(out)
    if resume is not None and not in_place:
        gate.add_inputs(*(resume / f for f in RUN_FILES))
    gate.folder(out, "--out")
    gate.folder(out / "tensorboard", "--out", derived=True)
    for name in RUN_FILES:
        gate.check(out / name, "--out")
    out.mkdir(parents=True, exist_ok=True)
    return out


CHECKPOINT_KEYS = {
    "model": dict,
    "optimizer": dict,
    "data_rng": list,
    "sample_gen": list,
    "update": int,
    "best_val": float,
    "metrics": list,
    "config": dict,
}


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]


def load_checkpoint(
    path: Path,
    cfg: TrainConfig,
    world: int,
    policy: HarvestPolicy | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> dict:
    """A run's ``last.pt``, loaded with ``weights_only=True`` (no code runs from the file) and
    checked against the run, by content: every key with its type, the architecture, the world
    size; the counters (``update`` >= 0, one metrics row per update, numbered, with finite
    times; ``best_val`` >= 0 and not NaN); every random generator's state (of this run's
    kinds, in range); with ``policy`` its weights (:func:`~marl_harvest.policies.model.
    check_weights`: the policy's names, shapes and dtypes, dense CPU tensors, finite) and with
    ``optimizer`` its state (the policy's parameters, finite moments, step counts >= 0).
    Each failure is one HarvestError line naming the file and the key."""
    if not path.is_file():
        raise HarvestError(f"--resume: {path} not found (a run folder holds last.pt)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 (any unpickling failure is a bad file)
        raise HarvestError(
            f"--resume: {path} is not a training checkpoint ({_first_line(e)})"
        ) from None
    if not isinstance(ck, dict):
        raise HarvestError(f"--resume: {path} is not a training checkpoint (not a dict)")
    for key, kind in CHECKPOINT_KEYS.items():
        ok = isinstance(ck.get(key), kind) or (kind is float and isinstance(ck.get(key), int))
        if not ok or isinstance(ck.get(key), bool):
            raise HarvestError(f"--resume: {path}: key {key!r} missing or not a {kind.__name__}")
    if len(ck["data_rng"]) != world or len(ck["sample_gen"]) != world:
        raise HarvestError(
            f"--resume: {path} was written by {len(ck['data_rng'])} rank(s), this run has {world}"
        )
    theirs, ours = ck["config"], asdict(cfg)
    # A key missing from an older checkpoint has its default (e.g. decoder: pointer).
    default = asdict(Architecture())
    for k in ARCHITECTURE:
        if type(theirs.get(k, default[k])) is not type(default[k]):
            raise HarvestError(f"--resume: {path}: key 'config': {k!r} is not a "
                               f"{type(default[k]).__name__}")  # fmt: skip
    diff = {k: (theirs.get(k, default[k]), ours[k]) for k in ARCHITECTURE
            if theirs.get(k, default[k]) != ours[k]}  # fmt: skip
    if diff:
        raise HarvestError(f"--resume: {path}: its architecture differs (file, run): {diff}")
    where = f"--resume: {path}: key"
    _check_counters(where, ck)
    for i, st in enumerate(ck["data_rng"]):
        _check_numpy_rng(f"{where} 'data_rng': rank {i}", st)
    for i, st in enumerate(ck["sample_gen"]):
        _check_torch_rng(f"{where} 'sample_gen': rank {i}", st)
    if cfg.algo == "improve":  # the buffers of best plans, one per rank, keyed by the pool
        bufs = ck.get("improve_buffer")
        if not isinstance(bufs, list) or len(bufs) != world:
            raise HarvestError(f"{where} 'improve_buffer': missing or not one per rank (was "
                               "this an --algo improve run?)")  # fmt: skip
        pool_keys = ("seed", "scenario", "instances", "mix_arms", "mix_targets", "mix_margins",
                     "improve_pool")  # fmt: skip
        moved = {k: (theirs.get(k), ours[k]) for k in pool_keys if theirs.get(k) != ours[k]}
        if moved:
            raise HarvestError(
                f"{where} 'improve_buffer': its plans belong to the run's pool of instances, "
                f"which these flags change (file, run): {moved}"
            )
        ck["improve_buffer"] = [PlanBuffer.from_state(f"{where} 'improve_buffer': rank {i}", b)
                                for i, b in enumerate(bufs)]  # fmt: skip
    if policy is not None:
        ck["model"] = check_weights(f"{where} 'model'", ck["model"], policy.state_dict())
        if optimizer is not None:
            _check_optimizer(f"{where} 'optimizer'", ck["optimizer"], optimizer, policy)
    return ck


#: The most updates a checkpoint may count.
MAX_UPDATES = 10**9


def _number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_counters(where: str, ck: dict) -> None:
    """``update``, ``best_val`` and ``metrics``: in range and consistent with each other."""
    update = ck["update"]
    if not 0 <= update <= MAX_UPDATES:
        raise HarvestError(f"{where} 'update': must be in 0..{MAX_UPDATES}, got {update}")
    best = ck["best_val"]
    if math.isnan(best) or best < 0:
        raise HarvestError(f"{where} 'best_val': must be a makespan >= 0 (or inf), got {best}")
    rows = ck["metrics"]
    if len(rows) != update:
        raise HarvestError(f"{where} 'metrics': {len(rows)} rows for update {update} (one per "
                           "update)")  # fmt: skip
    for i, row in enumerate(rows):
        at = f"{where} 'metrics': row {i}"
        if not isinstance(row, dict) or not all(k in METRICS for k in row):
            raise HarvestError(f"{at}: expected a mapping of the columns {METRICS}")
        if not all(_number(v) or isinstance(v, str) for v in row.values()):
            raise HarvestError(f"{at}: values must be numbers or ''")
        if row.get("update") != i + 1 or not _number(row.get("update")):
            raise HarvestError(f"{at}: 'update' must be {i + 1}, got {row.get('update')!r:.40}")
        for k in ("episodes", "wall_s", "cpu_s"):
            v = row.get(k, 0)
            if k == "cpu_s" and v == "":  # not measured (older runs)
                continue
            if not (_number(v) and math.isfinite(v) and v >= 0):
                raise HarvestError(f"{at}: {k!r} must be a finite number >= 0, got {v!r:.40}")


def _check_numpy_rng(where: str, state: object) -> None:
    """A numpy bit generator's state, of the kind this run draws with, in range."""
    kind = type(np.random.default_rng(0).bit_generator)
    if not (isinstance(state, dict) and set(state) == {"bit_generator", "state", "has_uint32",
                                                        "uinteger"}):  # fmt: skip
        raise HarvestError(f"{where}: not a numpy generator state")
    inner = state["state"]
    ints = [state["has_uint32"], state["uinteger"]]
    if isinstance(inner, dict) and set(inner) == {"state", "inc"}:
        ints += [inner["state"], inner["inc"]]
    if state["bit_generator"] != kind.__name__ or len(ints) != 4:
        raise HarvestError(f"{where}: not a {kind.__name__} generator state")
    highs = (2, 2**32, 2**128, 2**128)
    if not all(type(v) is int and 0 <= v < hi for v, hi in zip(ints, highs, strict=True)):
        raise HarvestError(f"{where}: its numbers must be integers in range")
    try:
        kind().state = state
    except (ValueError, TypeError, OverflowError) as e:
        raise HarvestError(f"{where}: {_first_line(e)}") from None


def _check_torch_rng(where: str, state: object) -> None:
    """A torch CPU generator's state: a dense uint8 CPU tensor torch accepts."""
    want = torch.Generator().get_state()
    ok = isinstance(state, torch.Tensor) and state.layout == torch.strided
    ok = ok and state.device.type == "cpu" and state.dtype == want.dtype
    if not ok or tuple(state.shape) != tuple(want.shape):
        raise HarvestError(f"{where}: expected a torch generator state (uint8, "
                           f"{want.numel()} bytes)")  # fmt: skip
    try:
        torch.Generator().set_state(state)
    except RuntimeError as e:
        raise HarvestError(f"{where}: {_first_line(e)}") from None


def _check_optimizer(
    where: str, state: dict, optimizer: torch.optim.Optimizer, policy: HarvestPolicy
) -> None:
    """An Adam state dict for ``policy``'s parameters: the groups' parameter indices and
    hyperparameters (finite numbers >= 0, flags), and per parameter its moments (dense
    finite float tensors of the parameter's shape, ``exp_avg_sq`` >= 0) and its step count
    (a whole number >= 0)."""
    fresh = optimizer.state_dict()["param_groups"]
    groups, per_param = state.get("param_groups"), state.get("state")
    if not isinstance(groups, list) or len(groups) != len(fresh) or not isinstance(per_param, dict):
        raise HarvestError(f"{where}: expected 'state' and {len(fresh)} 'param_groups'")
    for g, (got, want) in enumerate(zip(groups, fresh, strict=True)):
        if not isinstance(got, dict) or got.get("params") != want["params"]:
            raise HarvestError(f"{where}: param group {g}: not this policy's parameters")
        for k, v in got.items():
            ref = want.get(k)
            if k == "params" or k not in want:
                continue
            if isinstance(ref, bool) or ref is None:
                ok = v is None or isinstance(v, bool)
            elif _number(ref):
                ok = _number(v) and math.isfinite(v) and v >= 0
            else:  # betas
                ok = isinstance(v, tuple | list) and len(v) == len(ref)
                ok = ok and all(_number(b) and 0 <= b < 1 for b in v)
            if not ok:
                raise HarvestError(f"{where}: param group {g}: {k!r} is {v!r:.40}")
    params = dict(enumerate(p for _, p in policy.named_parameters()))
    names = dict(enumerate(n for n, _ in policy.named_parameters()))
    for i, st in per_param.items():
        if type(i) is not int or i not in params or not isinstance(st, dict):
            raise HarvestError(f"{where}: state {str(i)[:20]!r}: not a parameter's state")
        at = f"{where}: state of {names[i]!r}"
        for k, v in st.items():
            if not isinstance(v, torch.Tensor):
                if k == "step" and _number(v) and v >= 0 and float(v).is_integer():
                    continue
                raise HarvestError(f"{at}: {str(k)[:20]!r} is not a tensor")
            ok = v.layout == torch.strided and v.device.type == "cpu"
            ok = ok and not v.is_quantized and v.is_floating_point()
            if not ok:
                raise HarvestError(f"{at}: {str(k)[:20]!r}: expected a dense float CPU tensor")
            shape = () if k == "step" else tuple(params[i].shape)
            if tuple(v.shape) != shape:
                raise HarvestError(f"{at}: {k!r} has shape {list(v.shape)}, expected "
                                   f"{list(shape)}")  # fmt: skip
            if not bool(torch.isfinite(v).all()):
                raise HarvestError(f"{at}: {k!r} holds NaN or infinity")
            if k == "step" and not (float(v) >= 0 and float(v).is_integer()):
                raise HarvestError(f"{at}: 'step' must be a whole number >= 0, got {float(v)}")
            if k in ("exp_avg_sq", "max_exp_avg_sq") and bool((v < 0).any()):
                raise HarvestError(f"{at}: {k!r} holds negative values")


def _gather(obj, world: int) -> list:
    """Every rank's generator state, so a resumed data-parallel run continues exactly."""
    if world == 1:
        return [obj]
    out = [None] * world
    torch.distributed.all_gather_object(out, obj)
    return out


# ----------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(p, TrainConfig)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return from_args(TrainConfig, args)


def main(argv: list[str] | None = None) -> int:
    from marl_harvest.argtypes import ArgumentParser  # errors: the usage on one line, then one

    p = ArgumentParser(prog="marl_harvest.train", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        summary = train(config_from_args(args))
    except HarvestError as e:
        print(f"train: error: {e}", file=sys.stderr)
        return 2
    if dist_env()[1] == 0:
        print(json.dumps({k: v for k, v in summary.items() if k != "config"}))
    return exit_code(summary)


if __name__ == "__main__":
    sys.exit(main())
