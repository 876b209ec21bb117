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
is sized from the measured cost of the previous one, so the limit holds to a few milliseconds.

Every plan is made by the simulator: the policy's decisions are replayed on the original
instance (the images have the same distances and heights), the local search's routes are
executed with :func:`~marl_harvest.solvers.routes.execute_routes`. The best plan is returned.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from marl_harvest.policies import load_policy
from marl_harvest.policies.decoding import GreedyOne, greedy_episode, rollout, transform
from marl_harvest.policies.model import HarvestPolicy
from marl_harvest.problem import HarvestError, Instance, Plan
from marl_harvest.sim import HarvestSim
from marl_harvest.solvers.local_search import neighbours, plan_routes
from marl_harvest.solvers.policy_solver import check_arm_count
from marl_harvest.solvers.routes import Routes, execute_routes

Tensor = torch.Tensor
Decisions = list[tuple[int, int, float]]


class Budget:
    """The budget of one instance: a deadline, or a number of evaluations (deterministic)."""

    def __init__(self, time_limit: float | None, evals: int | None) -> None:
        if evals is not None and evals < 1:
            raise HarvestError(f"budget_evals must be at least 1, got {evals}")
        if evals is None and (time_limit is None or not time_limit > 0):
            raise HarvestError(f"time_limit must be > 0 seconds, got {time_limit}")
        self.t0 = time.perf_counter()
        self.time_limit = time_limit
        self.evals = evals
        self.used = 0  # evaluations so far

    def spent(self) -> float:
        """The fraction of the budget used so far."""
        if self.evals is not None:
            return self.used / self.evals
        return (time.perf_counter() - self.t0) / self.time_limit

    def left(self, until: float = 1.0) -> float:
        """What is left before fraction ``until``: evaluations, or seconds."""
        if self.evals is not None:
            return until * self.evals - self.used
        return self.t0 + until * self.time_limit - time.perf_counter()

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
        """Offer every finished row of ``sim`` (makespans ``ms``); keep the best distinct."""
        k = min(self.size, len(ms))
        best = torch.topk(ms, k, largest=False, sorted=True)
        for v, b in zip(best.values.tolist(), best.indices.tolist(), strict=True):
            if v >= self.worst():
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
    enc = policy.encode(sim.targets.to(dev, dt))
    if policy.cfg.formulation == "single":
        mask = sim.pair_mask()
        return policy.single_logits(enc, sim.state().to(dev, dt), mask.to(dev)).cpu()
    mask = sim.action_mask()
    obs = sim.observations()[torch.arange(sim.B), sim.actor].to(dev, dt)
    return policy.actor_logits(enc, obs, mask.to(dev)).cpu()


def _apply(policy: HarvestPolicy, sim: HarvestSim, action: Tensor) -> None:
    if policy.cfg.formulation == "single":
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
    """``policy:PATH+search``: greedy, sampling, SGBS and local search within a budget."""

    valid_plans = True

    def __init__(
        self,
        path: str,
        time_limit: float | None = 1.0,
        budget_evals: int | None = None,
        config: SearchConfig | None = None,
    ) -> None:
        self.path = path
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

    def _solve_one(self, inst: Instance, seed: int, index: int) -> Plan:
        check_arm_count(self.policy, self.path, inst.n_arms, f"instance {index}")
        budget = Budget(self.time_limit, self.budget_evals)
        cfg = self.cfg
        sample_frac, search_frac = cfg.fractions(inst.n_targets, inst.n_arms)
        gen = torch.Generator().manual_seed(seed * 1_000_003 + index)
        rng = np.random.default_rng([seed, index])
        pool = _Pool(max(cfg.polish, 1))
        # 1. greedy on the instance itself (the batch-of-one path: the same plan, faster)
        t = time.perf_counter()
        sim = greedy_episode(self._greedy, inst)
        ms = torch.as_tensor(np.asarray(sim.makespan, dtype=np.float64))
        pool.add(sim, ms)
        budget.charge(1)
        # the batched rollout of the other seven costs up to six fast rows at n = 10 to 20:
        # budget for six, so the batch does not overrun
        sec_row = 6 * (time.perf_counter() - t) / 7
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
            t = time.perf_counter()
            sim = HarvestSim.from_instances(batch)
            ms = rollout(self.policy, sim, greedy=greedy, generator=gen).to(torch.float64)
            budget.charge(len(batch))
            sec_row = (time.perf_counter() - t) / len(batch)
            pool.add(sim, ms)
            if greedy:
                image_best[1:] = torch.minimum(image_best[1:], ms)
            else:
                image_best = torch.minimum(image_best, ms.view(-1, 8).amin(0))
            greedy = False
        # 3. SGBS on the best images
        if budget.spent() < search_frac and cfg.beam > 0 and cfg.images > 0:
            order = torch.argsort(image_best, stable=True)[: cfg.images].tolist()
            self._sgbs([images[k] for k in order], budget, pool, sec_row, search_frac)
        # 4. local search from the best plans
        starts = _replay(inst, pool.best(max(cfg.polish, 1)))
        best = _polish(inst, starts, budget, rng, cfg) if cfg.polish > 0 else starts[0]
        best.solve_time_s = time.perf_counter() - budget.t0
        self.stats["evals"] += budget.used
        return best

    def _sgbs(
        self,
        images: Sequence[Instance],
        budget: Budget,
        pool: _Pool,
        sec_row: float,
        search_frac: float,
    ) -> None:
        """Simulation-guided beam search, one beam per image, all in one batch."""
        cfg = self.cfg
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
            t = time.perf_counter()
            ms = rollout(self.policy, fin).to(torch.float64)
            budget.charge(child.B)
            sec_row = (time.perf_counter() - t) / child.B
            pool.add(fin, ms)
            # the next beam: per image, the children whose rollouts end earliest (not done)
            key = torch.where(child.done, torch.inf, ms)
            order = torch.argsort(key + grp.to(torch.float64) * 1e9, stable=True)
            g_sorted = grp[order]
            first = torch.searchsorted(g_sorted, g_sorted, right=False)
            rank = torch.arange(len(order)) - first
            keep = order[(rank < cfg.beam) & torch.isfinite(key[order])]
            beam, group = child.take(keep), grp[keep]


def _polish(
    inst: Instance, starts: list[Plan], budget: Budget, rng: np.random.Generator, cfg: SearchConfig
) -> Plan:
    """Descend from each start, then iterated local search from the best, within the budget.

    Never worse than the best start (a policy plan that waits on purpose is kept as it is)."""
    best = min(starts, key=lambda p: p.makespan)
    cost = [1e-3]  # seconds per neighbour evaluated (generated and executed), measured

    def descend(plan: Plan) -> Plan:
        """First improvement over chunks of the shuffled neighbourhood: the best of the first
        chunk that holds an improving neighbour is taken; a local optimum once none does."""
        cur = plan
        while True:
            t = time.perf_counter()
            cands = neighbours(plan_routes(cur))
            order = rng.permutation(len(cands))
            nxt, done = None, 0
            while done < len(cands):
                # at most half of what is left, so a slow batch cannot overrun the budget much
                k = min(len(cands) - done, cfg.chunk, budget.rows(1.0, cost[0]) // 2)
                if k < min(len(cands) - done, 16):
                    return cur
                chunk = [cands[i] for i in order[done : done + k]]
                done += k
                nxt = _best_of(inst, chunk, budget)
                cost[0] = (time.perf_counter() - t) / k
                t = time.perf_counter()
                if nxt is not None and nxt.makespan < cur.makespan - 1e-12:
                    break
            else:
                return cur
            cur = nxt

    def run(routes: Routes) -> Plan | None:
        return _best_of(inst, [routes], budget)

    local: list[Plan] = []  # one local optimum per start: the walks of the iterated search
    for p in starts:
        if budget.left() <= 0:
            break
        q = run(plan_routes(p))
        if q is not None:
            local.append(descend(q))
    local = local or [best]
    walk = 0
    while budget.rows(1.0, cost[0]) >= 32:
        i = walk % len(local) if cfg.walks else int(np.argmin([q.makespan for q in local]))
        walk += 1
        routes = plan_routes(local[i])
        for _ in range(cfg.kicks):
            cands = neighbours(routes)
            routes = cands[int(rng.integers(len(cands)))] if cands else routes
        q = run(routes)
        if q is None:
            continue
        q = descend(q)
        if q.makespan < local[i].makespan - 1e-12:
            local[i] = q
    return min([best, *local], key=lambda q: q.makespan)


def _best_of(inst: Instance, cands: list[Routes], budget: Budget) -> Plan | None:
    """The best complete plan of the route sets (None if none completes)."""
    plans, _, complete = execute_routes([inst] * len(cands), cands)
    budget.charge(len(cands))
    ms = [p.makespan if ok else np.inf for p, ok in zip(plans, complete, strict=True)]
    i = int(np.argmin(ms))
    return plans[i] if complete[i] else None
