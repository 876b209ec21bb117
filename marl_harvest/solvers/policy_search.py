"""``policy:PATH+search``: an anytime planner, the learned policy guiding search in the simulator.

One instance at a time, within a budget per instance (``time_limit`` seconds, or
``budget_evals`` simulator evaluations for reproducible runs):

1. **Greedy** decoding of the instance (the batch-of-one decoder of ``policy:PATH``, the same
   plan), so a plan exists from the first milliseconds.
2. **Sampling** on the eight symmetric images (:func:`~marl_harvest.policies.decoding.transform`):
   the greedy rollout of every image, then sampled rollouts of all eight in batches, until
   ``sample_frac`` of the budget is spent.
3. **Simulation-guided beam search** (SGBS, Choo et al. 2022) on the images whose rollouts were
   best: each beam node is expanded by the policy's ``expand`` most likely actions, every child
   is finished by a greedy rollout, and the ``beam`` children per image whose rollouts end
   earliest form the next beam; until the beam is spent or ``search_frac`` of the budget is.
4. **Local search** (the neighbourhoods of :mod:`marl_harvest.solvers.local_search`) polishing the
   ``polish`` best distinct plans found so far: a descent from each, then iterated local search
   (kick the best with random moves, descend again) for the rest of the budget.

The phases split the budget at fractions (of the time, or of the evaluations) that depend on
the instance's size (:meth:`SearchConfig.fractions`), and a phase that ends early leaves its
share to the next. An evaluation is one rollout of one row
through the simulator: a policy rollout (steps 1 to 3) or one executed route set (step 4).
With ``budget_evals`` the time is not looked at, batches are sized by evaluations only, and
the plan depends only on the instance, the policy and the seed. With a time limit each batch
is sized from the measured cost of the previous one, and the local search's batches from a
fixed cost per batch plus one per row (:class:`~marl_harvest.solvers.local_search.Batches`);
the deadline is also looked at while neighbours are generated and between kicks. A limit so
short that the greedy plan uses it up returns that plan without replaying it.

Warm-up: the limit counts everything done for an instance from step 1 on. What a fresh
process pays once (torch's first calls, the first batched rollout and SGBS level, the first
full garbage collection after the imports) is paid in the constructor, which runs the whole
search once on a tiny instance (60 evaluations on three targets) before any clock
starts.

Every plan is made by the simulator: the policy's decisions are replayed on the original
instance (the images have the same distances and heights), the local search's routes are
executed with :func:`~marl_harvest.solvers.routes.execute_routes`. The best plan is returned.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
import torch

from marl_harvest.errors import HarvestError
from marl_harvest.policies import load_policy
from marl_harvest.policies.decoding import (
    GreedyOne,
    check_picks,
    greedy_episode,
    rollout,
    transform,
)
from marl_harvest.policies.model import HarvestPolicy
from marl_harvest.problem import Instance, Plan
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.base import Clock, check_time_limit, settle, tiny_instance
from marl_harvest.solvers.local_search import Batches, OutOfTime, neighbours, plan_routes
from marl_harvest.solvers.policy_solver import check_arm_count, check_target_count
from marl_harvest.solvers.routes import Routes, execute_routes

Tensor = torch.Tensor
Decisions = list[tuple[int, int, float]]


class Budget:
    """The budget of one instance: a deadline, or a number of evaluations (deterministic).

    ``clock`` reads the time (``time.perf_counter``; tests inject their own)."""

    def __init__(
        self, time_limit: float | None, evals: int | None, clock: Clock | None = None
    ) -> None:
        if evals is not None and evals < 1:
            raise HarvestError(f"budget_evals must be at least 1, got {evals}")
        if evals is None and time_limit is None:
            raise HarvestError("+search: give a time limit or an evaluation budget")
        if evals is None:
            check_time_limit("+search", time_limit)
        self.clock = clock or time.perf_counter
        self.t0 = self.clock()
        self.time_limit = time_limit
        self.evals = evals
        self.used = 0  # evaluations so far

    def spent(self) -> float:
        """The fraction of the budget used so far."""
        if self.evals is not None:
            return self.used / self.evals
        return (self.clock() - self.t0) / cast(float, self.time_limit)  # set when evals isn't

    def left(self, until: float = 1.0) -> float:
        """What is left before fraction ``until``: evaluations, or seconds."""
        if self.evals is not None:
            return until * self.evals - self.used
        return self.t0 + until * cast(float, self.time_limit) - self.clock()

    def expired(self) -> bool:
        """Whether the time is up (never, for an evaluation budget: evaluations are counted
        where they are spent)."""
        return self.evals is None and self.left() <= 0

    def rows(self, until: float, sec_per_row: float) -> int:
        """How many evaluations fit before fraction ``until`` (time: at ``sec_per_row``)."""
        left = self.left(until)
        return int(left if self.evals is not None else left / max(sec_per_row, 1e-9))

    def charge(self, evals: int) -> None:
        self.used += evals


class _Pool:
    """The best few distinct decision sequences found, with the image they were made on."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.items: dict[tuple, tuple[float, Decisions]] = {}

    def worst(self) -> float:
        if len(self.items) < self.size:
            return float("inf")
        return max(ms for ms, _ in self.items.values())

    def add(self, sim: HarvestSim, ms: Tensor) -> None:
        """Offer every finished row of ``sim`` (makespans ``ms``); keep the best distinct. A row
        that stranded a target (truncated) is no plan, however short."""
        ms = torch.where(torch.as_tensor(sim.truncated), float("inf"), ms)
        k = min(self.size, len(ms))
        best = torch.topk(ms, k, largest=False, sorted=True)
        for v, b in zip(best.values.tolist(), best.indices.tolist(), strict=True):
            if v >= self.worst() or v == float("inf"):
                break
            dec = sim.decisions(b)
            key = tuple((a, t) for a, t, _ in dec)
            if key in self.items:
                continue
            self.items[key] = (v, dec)
            if len(self.items) > self.size:
                del self.items[max(self.items, key=lambda q: self.items[q][0])]

    def best(self, count: int) -> list[Decisions]:
        ranked = sorted(self.items.values(), key=lambda x: x[0])
        return [d for _, d in ranked[:count]]


def _replay(inst: Instance, decs: Sequence[Decisions]) -> list[Plan]:
    """The plans of decision sequences (from any image of ``inst``), made on ``inst`` itself."""
    sim = HarvestSim.from_instances([inst] * len(decs))
    n = sim.n
    for t in range(max(len(d) for d in decs)):
        a = torch.tensor([d[t][1] if t < len(d) else n for d in decs])
        k = torch.tensor([d[t][0] if t < len(d) else 0 for d in decs])
        sim.step(a, k)
    return sim.plans()


def _decide_logits(policy: HarvestPolicy, sim: HarvestSim) -> Tensor:
    """The policy's logits at the current decision of every row (rows must not be done)."""
    param = next(policy.parameters())
    dt, dev = param.dtype, param.device
    enc = policy.encode(cast(Tensor, sim.targets).to(dev, dt))  # a torch-backend sim
    if policy.cfg.formulation == "single":
        mask = cast(Tensor, sim.pair_mask())
        state = cast(Tensor, sim.state())
        return policy.single_logits(enc, state.to(dev, dt), mask.to(dev)).cpu()
    mask = cast(Tensor, sim.action_mask())
    obs = cast(Tensor, sim.observations())[torch.arange(sim.B), sim.actor].to(dev, dt)
    return policy.actor_logits(enc, obs, mask.to(dev)).cpu()


def _apply(policy: HarvestPolicy, sim: HarvestSim, action: Tensor) -> None:
    """Step every row of ``sim`` by its ``action``, each pick checked against its mask first."""
    single = policy.cfg.formulation == "single"
    mask = cast(Tensor, sim.pair_mask() if single else sim.action_mask())
    check_picks(mask, action, sim.actor, int(sim.t), sim.n, sim.m if single else None)
    if single:
        sim.step_pair(action)
    else:
        sim.step(action)


@dataclass
class SearchConfig:
    """How ``+search`` splits its budget and shapes its searches (see the module docstring)."""

    # sampling ends at sample_frac of the budget, SGBS at search_frac, the local search has the
    # rest; None: by the instance's size (:meth:`fractions`)
    sample_frac: float | None = None
    search_frac: float | None = None
    beam: int = 4  # SGBS beam width per image
    expand: int = 4  # SGBS children per node (the policy's top-k actions)
    images: int = 2  # SGBS runs on this many images (the best after sampling)
    polish: int = 3  # the local search starts from this many of the best plans (0: none,
    # the best plan of the policy's rollouts is returned as it is: sampling alone)
    max_batch: int = 256  # rows of one sampling batch
    chunk: int = 128  # neighbours evaluated per batch of the descent
    kicks: int = 3  # random moves per kick of the iterated local search
    walks: bool = False  # kick each start's local optimum in turn (default: only the best)

    def fractions(self, n_targets: int, n_arms: int) -> tuple[float, float]:
        """Where sampling and SGBS end, as fractions of the budget.

        Chosen at 1 s per instance (README, "Equal time"): up to 12 targets the local search
        converges and needs the time, so it gets 80 % (sampling 20 %, no SGBS), which held on
        held-out instances; at more targets with two arms sampling 20 %, SGBS 40 %, local
        search 40 %; with three arms or more sampling 60 %, SGBS 10 %, local search 30 % (the
        local search's moves rarely pass the arms' collisions). At n = 20 the splits measured
        within the noise of a timed search of each other on held-out instances."""
        if n_targets <= 12:
            auto = (0.2, 0.2)
        elif n_arms <= 2:
            auto = (0.2, 0.6)
        else:
            auto = (0.6, 0.7)
        sample = auto[0] if self.sample_frac is None else self.sample_frac
        search = auto[1] if self.search_frac is None else self.search_frac
        return sample, max(search, sample)


class PolicySearchSolver:
    """``policy:PATH+search``: greedy, sampling, SGBS and local search within a budget.

    ``time_limit`` (seconds per instance, from the greedy plan on; module doc) or
    ``budget_evals``; ``clock`` reads the time (tests inject one). The constructor warms the
    search up on a tiny instance (module doc, "Warm-up")."""

    valid_plans = True

    def __init__(
        self,
        path: str,
        time_limit: float | None = 1.0,
        budget_evals: int | None = None,
        config: SearchConfig | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.path = path
        self.clock = clock
        self.policy = load_policy(path)
        if self.policy.cfg.decoder != "pointer":  # SGBS branches mid-episode: no carry there
            raise HarvestError(
                f"policy {path}: +search needs a pointer-decoder policy; this one has the "
                f"{self.policy.cfg.decoder} decoder (recurrent): use policy:{path} (greedy or +sN)"
            )
        self._greedy = GreedyOne(self.policy)  # the batch-of-one fast path for step 1
        self.time_limit = 1.0 if time_limit is None else time_limit
        self.budget_evals = budget_evals
        self.cfg = config or SearchConfig()
        Budget(self.time_limit, budget_evals)  # fail early on a bad budget
        self.name = f"policy:{path}+search"
        self.stats: dict[str, int] = {}
        self._warm_up()

    def _warm_up(self) -> None:
        """Every phase once on a tiny instance (greedy, a batched rollout, sampling, an SGBS
        level, the replay, the local search), then :func:`~marl_harvest.solvers.base.settle`:
        what a fresh process pays once is paid here, before any instance's clock starts."""
        inst = tiny_instance(int(self.policy.cfg.n_arms))
        every = SearchConfig(0.4, 0.45, beam=1, expand=2, images=1, polish=1)  # every phase
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        self.stats = {"evals": 0}
        try:
            with torch.inference_mode():
                self._solve_one(inst, 0, 0, Budget(None, 60), every)
        except HarvestError:  # it cannot plan the tiny instance: no warm-up
            pass
        finally:
            torch.set_num_threads(threads)
            self.stats = {}
        settle()

    def solve(self, instances: Sequence[Instance], seed: int = 0) -> list[Plan]:
        """One plan per instance, each searched with its own budget (one at a time)."""
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        self.stats = {"evals": 0}  # evaluations spent on this call's instances
        try:
            with torch.inference_mode():
                return [self._solve_one(inst, seed, i) for i, inst in enumerate(instances)]
        finally:
            torch.set_num_threads(threads)

    def _solve_one(
        self,
        inst: Instance,
        seed: int,
        index: int,
        budget: Budget | None = None,
        cfg: SearchConfig | None = None,
    ) -> Plan:
        check_arm_count(self.policy, self.path, inst.n_arms, f"instance {index}")
        check_target_count(self.path, inst.n_targets, f"instance {index}")
        budget = budget or Budget(self.time_limit, self.budget_evals, self.clock)
        clock = budget.clock
        cfg = cfg or self.cfg
        sample_frac, search_frac = cfg.fractions(inst.n_targets, inst.n_arms)
        gen = torch.Generator().manual_seed(seed * 1_000_003 + index)
        rng = np.random.default_rng([seed, index])
        pool = _Pool(max(cfg.polish, 1))
        # 1. greedy on the instance itself (the batch-of-one path: the same plan, faster)
        t = clock()
        sim = greedy_episode(self._greedy, inst)
        first, first_dec = sim.plans()[0], sim.decisions(0)  # kept for a budget it uses up
        ms = torch.as_tensor(np.asarray(sim.makespan, dtype=np.float64))
        pool.add(sim, ms)
        budget.charge(1)
        # the batched rollout of the other seven costs up to six fast rows at n = 10 to 20:
        # budget for six, so the batch does not overrun
        sec_row = 6 * (clock() - t) / 7
        # 2. greedy on the other images, then samples of all eight
        images = [transform(inst, k) for k in range(8)]
        image_best = torch.cat([ms, torch.full((7,), float("inf"), dtype=torch.float64)])
        greedy = True  # the first batch: the other seven images, greedy
        while budget.spent() < sample_frac:
            if greedy:
                if budget.rows(1.0, sec_row) < 7:
                    break
                batch = images[1:]
            else:
                fit = min(budget.rows(sample_frac, sec_row), budget.rows(1.0, sec_row) // 2)
                reps = min(cfg.max_batch, fit) // 8
                if reps < 1:
                    break
                batch = images * reps
            t = clock()
            sim = HarvestSim.from_instances(batch)
            ms = cast(Tensor, rollout(self.policy, sim, greedy=greedy, generator=gen))
            ms = ms.to(torch.float64)
            budget.charge(len(batch))
            sec_row = (clock() - t) / len(batch)
            pool.add(sim, ms)
            if greedy:
                image_best[1:] = torch.minimum(image_best[1:], ms)
            else:
                image_best = torch.minimum(image_best, ms.view(-1, 8).amin(0))
            greedy = False
        # 3. SGBS on the best images
        if budget.spent() < search_frac and cfg.beam > 0 and cfg.images > 0:
            order = torch.argsort(image_best, stable=True)[: cfg.images].tolist()
            self._sgbs([images[k] for k in order], budget, pool, sec_row, search_frac, cfg)
        # 4. local search from the best plans (none when the budget is used up: the best plan
        # alone, and the greedy plan as it is when nothing beat it)
        if budget.left() <= 0 and pool.best(1)[0] == first_dec:
            best = first
        else:
            starts = _replay(inst, pool.best(max(cfg.polish, 1) if budget.left() > 0 else 1))
            best = polish(inst, starts, budget, rng, cfg) if cfg.polish > 0 else starts[0]
        best.solve_time_s = clock() - budget.t0
        self.stats["evals"] += budget.used
        return best

    def _sgbs(
        self,
        images: Sequence[Instance],
        budget: Budget,
        pool: _Pool,
        sec_row: float,
        search_frac: float,
        cfg: SearchConfig,
    ) -> None:
        """Simulation-guided beam search, one beam per image, all in one batch."""
        beam = HarvestSim.from_instances(images)
        group = torch.arange(len(images))
        while beam.B > 0:
            logits = _decide_logits(self.policy, beam)
            vals, acts = logits.topk(min(cfg.expand, logits.shape[1]), dim=1)
            rows, j = torch.isfinite(vals).nonzero(as_tuple=True)
            # A level costs about one rollout of its children from here (sec_row from the last).
            if budget.rows(search_frac, sec_row) < len(rows) or budget.rows(1.0, sec_row) < 2 * len(
                rows
            ):
                break
            child = beam.take(rows)
            _apply(self.policy, child, acts[rows, j])
            grp = group[rows]
            fin = child.take(torch.arange(child.B))
            t = budget.clock()
            ms = cast(Tensor, rollout(self.policy, fin)).to(torch.float64)  # makespans
            budget.charge(child.B)
            sec_row = (budget.clock() - t) / child.B
            pool.add(fin, ms)
            # the next beam: per image, the children whose rollouts end earliest (not done)
            key = torch.where(child.done, torch.inf, ms)
            order = torch.argsort(key + grp.to(torch.float64) * 1e9, stable=True)
            g_sorted = grp[order]
            first = torch.searchsorted(g_sorted, g_sorted, right=False)
            rank = torch.arange(len(order)) - first
            keep = order[(rank < cfg.beam) & torch.isfinite(key[order])]
            beam, group = child.take(keep), grp[keep]


def polish(
    inst: Instance, starts: list[Plan], budget: Budget, rng: np.random.Generator, cfg: SearchConfig
) -> Plan:
    """Descend from each start, then iterated local search from the best, within the budget.

    Never worse than the best start (a policy plan that waits on purpose is kept as it is).
    With a time limit, batches are sized by :class:`Batches` (a cost per batch and per row,
    measured) and the deadline is looked at while neighbours are generated."""
    best = min(starts, key=lambda p: p.makespan)
    timer = Batches(inst, budget) if budget.evals is None else None
    stop = budget.expired if timer is not None else None

    def fit(want: int, cap: int) -> int:
        """Rows of the next batch: at most half of what is left, so a slow batch cannot
        overrun the budget much."""
        if timer is not None:
            return timer.fit(want, cap)
        return min(want, cap, budget.rows(1.0, 0.0) // 2)

    def descend(plan: Plan) -> Plan:
        """First improvement over chunks of the shuffled neighbourhood: the best of the first
        chunk that holds an improving neighbour is taken; a local optimum once none does."""
        cur = plan
        while True:
            try:
                cands = neighbours(plan_routes(cur), stop)
            except OutOfTime:
                return cur
            order = rng.permutation(len(cands))
            nxt, done = None, 0
            while done < len(cands):
                k = fit(len(cands) - done, cfg.chunk)
                if k < min(len(cands) - done, 16):
                    return cur
                chunk = [cands[i] for i in order[done : done + k]]
                done += k
                nxt = _best_of(inst, chunk, budget, timer)
                if nxt is not None and nxt.makespan < cur.makespan - 1e-12:
                    break
            else:
                return cur
            cur = nxt

    def run(routes: Routes) -> Plan | None:
        return _best_of(inst, [routes], budget, timer)

    local: list[Plan] = []  # one local optimum per start: the walks of the iterated search
    for p in starts:
        if budget.left() <= 0 or fit(1, 1) < 1:
            break
        q = run(plan_routes(p))
        if q is not None:
            local.append(descend(q))
    local = local or [best]
    walk = 0
    while fit(32, 32) >= 32:
        i = walk % len(local) if cfg.walks else int(np.argmin([q.makespan for q in local]))
        walk += 1
        routes = plan_routes(local[i])
        try:
            for _ in range(cfg.kicks):
                cands = neighbours(routes, stop)
                routes = cands[int(rng.integers(len(cands)))] if cands else routes
        except OutOfTime:
            break
        q = run(routes)
        if q is None:
            continue
        q = descend(q)
        if q.makespan < local[i].makespan - 1e-12:
            local[i] = q
    return min([best, *local], key=lambda q: q.makespan)


def _best_of(
    inst: Instance, cands: list[Routes], budget: Budget, timer: Batches | None = None
) -> Plan | None:
    """The best complete plan of the route sets (None if none completes), executed as one
    batch (timed by ``timer`` where there is one)."""
    if timer is not None:
        plans, complete = timer.run(cands)
    else:
        plans, _, complete = execute_routes([inst] * len(cands), cands)
    budget.charge(len(cands))
    ms = [p.makespan if ok else np.inf for p, ok in zip(plans, complete, strict=True)]
    i = int(np.argmin(ms))
    return plans[i] if complete[i] else None
