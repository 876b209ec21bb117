"""The problem model of docs/rules.md §2 and §6: instances, plans, their files, and the validator.

The validator here is deliberately independent of the batched simulator
(``marl_harvest.sim``): it re-derives every rule from the timeline of a plan with
plain numpy, so parity tests between the two catch a bug in either.
"""

from __future__ import annotations

import bisect
import heapq
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from marl_harvest.atomic import atomic_write
from marl_harvest.errors import HarvestError
from marl_harvest.inputs import (
    MAX_ARMS,
    MAX_DATA_BYTES,
    MAX_INSTANCES,
    MAX_PICKS,
    MAX_SEGMENTS,
    MAX_TARGETS,
    load_json,
    number,
)

INSTANCES_FORMAT = "marl-harvest/instances@1"
PLANS_FORMAT = "marl-harvest/plans@1"

#: Time tolerance (seconds, relative to max(1, |t|)) when comparing start and end times.
TIME_TOL = 1e-9
#: Relative tolerance of the makespan check (docs/rules.md §6).
MAKESPAN_RTOL = 1e-6


class FormatError(HarvestError):
    """A malformed instances or plans file (names the file, instance index and key)."""


def travel_time(distance: Any, velocity: Any) -> Any:
    """The travel part of the duration model (``docs/rules.md`` §3): straight, at ``velocity``.

    Written once for numpy arrays, torch tensors and floats alike; everything that times a
    move (the simulator, the solvers, the recorder) calls this or :func:`action_time`.
    """
    return distance / velocity


def action_time(distance: Any, velocity: Any, grasp_time: Any) -> Any:
    """The duration of an action: travel, then the grasp (``docs/rules.md`` §3)."""
    return travel_time(distance, velocity) + grasp_time


def yield_time(dz: Any, velocity: Any) -> Any:
    """The duration of a yield (``docs/rules.md`` §5): a slide of ``|dz|`` along the rail, at
    ``velocity``, without a grasp."""
    return travel_time(abs(dz), velocity)


#: How much further than ``margin`` a yielding arm moves from the height it clears
#: (``docs/rules.md`` §5), relative and absolute (m): a yield to exactly ``margin`` would
#: leave the cleared target on the rule's boundary, where float rounding decides (float32
#: rounds heights near 1 m to 6e-8 m).
YIELD_SLACK = 1e-3
YIELD_SLACK_M = 1e-6


def yield_step(margin: Any) -> Any:
    """The spacing a yield keeps between neighbouring arms:
    ``margin * (1 + YIELD_SLACK) + YIELD_SLACK_M``."""
    return margin * (1 + YIELD_SLACK) + YIELD_SLACK_M


def action_end(start: Any, distance: Any, velocity: Any, grasp_time: Any) -> Any:
    """When an action that starts at ``start`` ends: ``start + travel + grasp``, added in that
    order (the simulator's times, bit for bit)."""
    return start + travel_time(distance, velocity) + grasp_time


#: The outcome model's version (docs/rules.md §8): the ``uncertainty`` table of scenarios and
#: instances, and the trace files.
UNCERTAINTY_FORMAT = 1
#: An apple's attempts whose outcomes are drawn; attempt ``MAX_ATTEMPTS`` and later succeed at
#: the nominal duration, so every episode ends (docs/rules.md §8).
MAX_ATTEMPTS = 256
#: The chance that some apple of an instance needs more than its drawn attempts, at most.
ATTEMPTS_TAIL = 1e-12


@dataclass(frozen=True)
class Uncertainty:
    """The outcome model (docs/rules.md §8): each grasp fails with probability
    ``grasp_failure``, and each action's duration is its nominal one times a lognormal factor
    of mean 1 and coefficient of variation ``duration_noise``."""

    grasp_failure: float = 0.0
    duration_noise: float = 0.0

    def __post_init__(self) -> None:
        p, s = self.grasp_failure, self.duration_noise
        if not (isinstance(p, int | float) and not isinstance(p, bool) and 0 <= p < 1):
            raise HarvestError(
                f"key 'uncertainty.grasp_failure': must be in [0, 1), got {_short(p)}"
            )
        if not (isinstance(s, int | float) and not isinstance(s, bool) and s >= 0 and s < math.inf):
            raise HarvestError(
                f"key 'uncertainty.duration_noise': must be a finite number >= 0, got {_short(s)}"
            )
        if s > MAX_DURATION_NOISE:
            raise HarvestError(
                f"key 'uncertainty.duration_noise': at most {MAX_DURATION_NOISE:g}, got {_short(s)}"
            )
        object.__setattr__(self, "grasp_failure", float(p))
        object.__setattr__(self, "duration_noise", float(s))

    @property
    def deterministic(self) -> bool:
        return self.grasp_failure == 0 and self.duration_noise == 0

    def attempts(self) -> int:
        """How many attempts per apple get drawn outcomes: enough that some apple of the
        largest instance needs more with chance below ``ATTEMPTS_TAIL`` (capped)."""
        p = self.grasp_failure
        if p == 0:
            return 1
        k = math.ceil(math.log(ATTEMPTS_TAIL / MAX_TARGETS) / math.log(p))
        return int(min(MAX_ATTEMPTS, max(1, k)))

    def to_json(self) -> dict[str, float]:
        return {"grasp_failure": self.grasp_failure, "duration_noise": self.duration_noise}


#: The largest coefficient of variation of the duration noise (a factor's spread beyond this
#: says more about a broken robot than about an orchard).
MAX_DURATION_NOISE = 3.0


def noise_factor(normal: Any, cv: Any) -> Any:
    """The duration model's noise (docs/rules.md §8): ``exp(sigma z - sigma^2 / 2)`` of a
    standard normal ``z``, with ``sigma^2 = log(1 + cv^2)``: lognormal, mean 1, coefficient of
    variation ``cv``; 1 exactly where ``cv = 0``."""
    sigma2 = np.log1p(np.square(cv))
    return np.exp(np.sqrt(sigma2) * normal - 0.5 * sigma2)


@dataclass(frozen=True)
class Outcomes:
    """The drawn outcomes of one instance's grasps (docs/rules.md §8): ``failed[j, a]`` and
    ``factor[j, a]`` of attempt ``a`` on apple ``j`` (``(n, A)`` each); attempts from ``A`` on
    succeed with factor 1."""

    failed: np.ndarray  # (n, A) bool
    factor: np.ndarray  # (n, A) float64 > 0


def draw_outcomes(model: Uncertainty, n: int, rng: np.random.Generator) -> Outcomes:
    """The outcomes of ``n`` apples' attempts, from ``rng`` alone (common random numbers: the
    same generator state gives the same luck to every method)."""
    a = model.attempts()
    u = rng.random((n, a))
    z = rng.standard_normal((n, a))
    return Outcomes(failed=u < model.grasp_failure, factor=noise_factor(z, model.duration_noise))


def outcome_rng(outcome_seed: int, instance: int) -> np.random.Generator:
    """The generator of instance ``instance``'s outcomes under ``outcome_seed``: its own stream,
    so instance i has the same luck whatever else is drawn, and under every method."""
    return np.random.default_rng([int(outcome_seed), int(instance), 0x0C0E])


@dataclass(frozen=True)
class Instance:
    """One harvesting problem: ``m`` arm homes (strictly increasing z) and ``n`` targets."""

    homes: np.ndarray  # (m, 3) float64
    targets: np.ndarray  # (n, 3) float64
    velocity: float = 1.0
    grasp_time: float = 1.0
    margin: float = 0.0
    #: The heights each rail spans, (low, high); unbounded by default (docs/rules.md §2).
    rail: tuple[float, float] = (-math.inf, math.inf)
    #: Optional tree skeleton (segments (S, 2, 3)) for drawing; not part of the rules.
    skeleton: np.ndarray | None = field(default=None, compare=False)
    #: The outcome model (docs/rules.md §8); None: every grasp succeeds at its nominal time.
    uncertainty: Uncertainty | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "homes", np.asarray(self.homes, dtype=np.float64).reshape(-1, 3))
        object.__setattr__(
            self, "targets", np.asarray(self.targets, dtype=np.float64).reshape(-1, 3)
        )
        object.__setattr__(self, "rail", tuple(float(x) for x in self.rail))
        check_instance(self)

    @property
    def n_arms(self) -> int:
        return int(self.homes.shape[0])

    @property
    def n_targets(self) -> int:
        return int(self.targets.shape[0])

    def duration(self, p: np.ndarray, q: np.ndarray) -> float:
        """The time of an action from point ``p`` to target ``q`` (``docs/rules.md`` §3)."""
        dist = np.linalg.norm(np.asarray(q) - np.asarray(p))
        return float(action_time(dist, self.velocity, self.grasp_time))

    def points(self) -> np.ndarray:
        """(m + n, 3): the homes, then the targets: every point an action can start from."""
        return np.concatenate([self.homes, self.targets])

    def travel_times(self) -> np.ndarray:
        """(m + n, n): the time of an action from each point of :meth:`points` to each target,
        the duration model as a matrix (every solver reads it from here)."""
        dist = np.linalg.norm(self.points()[:, None, :] - self.targets[None, :, :], axis=-1)
        return action_time(dist, self.velocity, self.grasp_time)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "homes": self.homes.tolist(),
            "targets": self.targets.tolist(),
            "velocity": self.velocity,
            "grasp_time": self.grasp_time,
            "margin": self.margin,
        }
        if self.rail != (-math.inf, math.inf):
            d["rail"] = list(self.rail)
        if self.skeleton is not None:
            d["skeleton"] = np.asarray(self.skeleton).tolist()
        if self.uncertainty is not None:
            d["uncertainty"] = self.uncertainty.to_json()
        return d


def check_instance(inst: Instance, where: str = "instance") -> None:
    """Raise HarvestError naming the key when an instance breaks docs/rules.md §2 or a
    documented limit (at most MAX_ARMS arms and MAX_TARGETS targets)."""
    if inst.homes.shape[0] > MAX_ARMS:
        raise HarvestError(
            f"{where}: key 'homes': {inst.homes.shape[0]} arms, more than the limit of {MAX_ARMS}"
        )
    if inst.targets.shape[0] > MAX_TARGETS:
        raise HarvestError(
            f"{where}: key 'targets': {inst.targets.shape[0]} targets, more than the limit of "
            f"{MAX_TARGETS}"
        )
    if inst.homes.shape[0] < 1:
        raise HarvestError(f"{where}: key 'homes': at least one arm is required")
    if inst.targets.shape[0] < 1:
        raise HarvestError(f"{where}: key 'targets': at least one target is required")
    for key, arr in (("homes", inst.homes), ("targets", inst.targets)):
        if not np.all(np.isfinite(arr)):
            raise HarvestError(f"{where}: key '{key}': coordinates must be finite numbers")
    z = inst.homes[:, 2]
    if np.any(np.diff(z) <= 0):
        raise HarvestError(
            f"{where}: key 'homes': homes must be ordered by z, strictly increasing (got z = "
            f"{z.tolist()})"
        )
    if not (math.isfinite(inst.velocity) and inst.velocity > 0):
        raise HarvestError(f"{where}: key 'velocity': must be > 0 (got {inst.velocity})")
    if not (math.isfinite(inst.grasp_time) and inst.grasp_time >= 0):
        raise HarvestError(f"{where}: key 'grasp_time': must be >= 0 (got {inst.grasp_time})")
    if not (math.isfinite(inst.margin) and inst.margin >= 0):
        raise HarvestError(f"{where}: key 'margin': must be >= 0 (got {inst.margin})")
    if inst.homes.shape[0] > 1 and np.any(np.diff(z) <= inst.margin):
        raise HarvestError(
            f"{where}: key 'homes': neighbouring homes must be more than margin={inst.margin} "
            f"apart in z (got z = {z.tolist()})"
        )
    check_rail(inst, where)
    # Every time a plan holds is at most n moves across the whole instance: keep that finite,
    # computed the way the durations are, so no plan can say "makespan": Infinity.
    pts = np.concatenate([inst.homes, inst.targets])
    with np.errstate(over="ignore", invalid="ignore"):
        longest = float(np.linalg.norm(pts.max(0) - pts.min(0))) / inst.velocity + inst.grasp_time
        total = longest * inst.targets.shape[0]
    if not math.isfinite(total):
        raise HarvestError(
            f"{where}: keys 'homes', 'targets', 'velocity', 'grasp_time': the action times "
            f"overflow (one move across the instance takes {longest:g} s); coordinates and "
            "times must stay finite"
        )


def stranded_targets(inst: Instance) -> list[int]:
    """The targets no arm can reach on its rail while its neighbours stand clear: target j
    needs some arm c with room for the c arms below it, each ``yield_step(margin)`` apart
    under ``z_j``, and for the arms above it, over ``z_j``, between the rail's ends
    (docs/rules.md §2)."""
    m, step = inst.n_arms, yield_step(inst.margin)
    lo, hi = inst.rail
    z = inst.targets[:, 2]
    c = np.arange(m)[None, :]
    ok = ((z[:, None] - c * step) >= lo) & ((z[:, None] + (m - 1 - c) * step) <= hi)
    return np.flatnonzero(~ok.any(1)).tolist()


def check_rail(inst: Instance, where: str = "instance") -> None:
    """Raise HarvestError when the rail's span is malformed, a home or target lies off it, or
    the margin strands a target (:func:`stranded_targets`)."""
    lo, hi = inst.rail
    if math.isnan(lo) or math.isnan(hi) or not lo < hi:
        raise HarvestError(f"{where}: key 'rail': expected [low, high] with low < high, got "
                           f"{[lo, hi]}")  # fmt: skip
    for key, pts in (("homes", inst.homes), ("targets", inst.targets)):
        off = np.flatnonzero((pts[:, 2] < lo) | (pts[:, 2] > hi))
        if off.size:
            raise HarvestError(
                f"{where}: key '{key}': items {off[:10].tolist()} lie off the rail "
                f"[{lo:g}, {hi:g}] in z"
            )
    bad = stranded_targets(inst)
    if bad:
        more = f" (and {len(bad) - 10} more)" if len(bad) > 10 else ""
        raise HarvestError(
            f"{where}: key 'margin': margin={inst.margin:g} strands targets {bad[:10]}{more}: "
            f"no arm can reach them on the rail [{lo:g}, {hi:g}] with its neighbours "
            f"{inst.margin:g} clear"
        )


def default_homes(m: int) -> np.ndarray:
    """The default homes (docs/rules.md §2): x = 0.5, y = 0, z = (k + 0.5) / m."""
    return np.array([[0.5, 0.0, (k + 0.5) / m] for k in range(m)], dtype=np.float64)


@dataclass(frozen=True)
class Pick:
    target: int
    start: float


@dataclass(frozen=True)
class Yield:
    """An arm slides along its rail to height ``z`` at ``start``, before its pick number
    ``before`` (``len(route)``: after its last pick), without picking (docs/rules.md §5)."""

    before: int
    start: float
    z: float


@dataclass
class Plan:
    """A plan (docs/rules.md §6): ``routes[k]``, arm k's picks in order with their start times;
    ``yields[k]``, arm k's yields in order (empty, or one list per arm)."""

    routes: list[list[Pick]]
    makespan: float
    solve_time_s: float = 0.0
    yields: list[list[Yield]] = field(default_factory=list)

    def yields_of(self, arm: int) -> list[Yield]:
        return self.yields[arm] if arm < len(self.yields) else []

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "routes": [[{"target": p.target, "start": p.start} for p in r] for r in self.routes],
            "makespan": self.makespan,
            "solve_time_s": self.solve_time_s,
        }
        if any(self.yields):
            d["yields"] = [
                [{"before": y.before, "start": y.start, "z": y.z} for y in ys] for ys in self.yields
            ]
        return d


def arm_actions(
    inst: Instance, arm: int, route: Sequence[Pick], yields: Sequence[Yield] = ()
) -> list[tuple[float, float, np.ndarray, np.ndarray, int]]:
    """Arm ``arm``'s actions in order as (start, end, from, to, target), its yields (target
    -1) interleaved with its picks: the one reading of a plan's timeline (the validator's)."""
    ylds = sorted(yields, key=lambda y: y.before)
    out, p, yi = [], inst.homes[arm], 0
    for i in range(len(route) + 1):
        while yi < len(ylds) and ylds[yi].before <= i:
            y = ylds[yi]
            q = np.array([p[0], p[1], y.z])
            out.append((y.start, y.start + float(yield_time(y.z - p[2], inst.velocity)), p, q, -1))
            p, yi = q, yi + 1
        if i < len(route):
            pick = route[i]
            q = inst.targets[pick.target]
            out.append((pick.start, pick.start + inst.duration(p, q), p, q, pick.target))
            p = q
    return out


@dataclass(frozen=True)
class Violation:
    """One broken rule: ``rule`` is a stable name, ``reason`` a readable sentence."""

    rule: str  # arms | target | duplicate | missing | yield | early_start | collision | makespan
    reason: str

    def __str__(self) -> str:
        return f"{self.rule}: {self.reason}"


# --------------------------------------------------------------------------- timeline


def _tol(t: float) -> float:
    return TIME_TOL * max(1.0, abs(t))


def arm_timeline(
    inst: Instance, arm: int, route: Sequence[Pick], yields: Sequence[Yield] = ()
) -> list[tuple[float, float, float, float]]:
    """Arm ``arm``'s zones over time as (t0, t1, z_lo, z_hi), half-open in time [t0, t1).

    An action (a pick or a yield) occupies [start, end) with its closed height interval;
    between actions (and before the first, and forever after the last) the arm is a point at
    its height.
    """
    pieces = []
    z, t = inst.homes[arm][2], 0.0
    for start, end, p, q, _ in arm_actions(inst, arm, route, yields):
        if start > t:
            pieces.append((t, start, z, z))
        pieces.append((start, end, min(p[2], q[2]), max(p[2], q[2])))
        z, t = q[2], max(end, start)
    pieces.append((t, math.inf, z, z))
    return pieces


def plan_makespan(inst: Instance, plan: Plan) -> float:
    """The largest arm time (end of its last action) of a plan, recomputed from the instance."""
    best = 0.0
    for k, route in enumerate(plan.routes[: inst.n_arms]):
        if all(0 <= p.target < inst.n_targets for p in route) and _yields_ok(plan, k):
            for _, end, _, _, _ in arm_actions(inst, k, route, plan.yields_of(k)):
                best = max(best, end)
    return best


def _yields_ok(plan: Plan, k: int) -> bool:
    n_picks = len(plan.routes[k])
    return all(0 <= y.before <= n_picks and math.isfinite(y.z) for y in plan.yields_of(k))


def back_to_back(inst: Instance, routes: Sequence[Sequence[int]]) -> Plan:
    """The schedule that ignores the collision rule: each arm's picks back to back from t = 0.

    For the references that cannot express the rule (relaxed bound, OR-Tools' own routes).
    """
    out, makespan = [], 0.0
    for k, route in enumerate(routes):
        p, t, picks = inst.homes[k], 0.0, []
        for j in route:
            picks.append(Pick(target=int(j), start=t))
            t += inst.duration(p, inst.targets[j])
            p = inst.targets[j]
        out.append(picks)
        makespan = max(makespan, t)
    return Plan(routes=out, makespan=makespan)


#: Collisions :func:`validate` lists at most: a plan whose actions all overlap in time would
#: otherwise list every pair of them, quadratic in its picks.
MAX_COLLISIONS_LISTED = 1000
#: Active pieces of one arm above which the sweep looks them up by height (module doc of
#: :func:`_collisions`); at or below it, it compares them one by one.
_INDEX_FROM = 16


class _HeightIndex:
    """One arm's pieces by their lower height, with the top of each active one (a max segment
    tree over the pieces ranked by ``lo``): the active pieces whose zone reaches a height
    interval are found in O((1 + found) log K)."""

    def __init__(self, pieces: list[tuple[float, float, float, float]]) -> None:
        order = sorted(range(len(pieces)), key=lambda i: pieces[i][2])
        self.ids = order
        self.lows = [pieces[i][2] for i in order]
        self.rank = [0] * len(pieces)
        for r, i in enumerate(order):
            self.rank[i] = r
        self.tops = [p[3] for p in pieces]
        self.size = 1 << max(0, (len(pieces) - 1).bit_length())
        self.tree = [-math.inf] * (2 * self.size)

    def set(self, i: int, active: bool) -> None:
        tree = self.tree
        j = self.rank[i] + self.size
        tree[j] = self.tops[i] if active else -math.inf
        j >>= 1
        while j:
            v = max(tree[2 * j], tree[2 * j + 1])
            if tree[j] == v:
                break  # the ancestors' maxima are unchanged
            tree[j] = v
            j >>= 1

    def reaching(self, lo_at_most: float, hi_at_least: float) -> list[int]:
        """The active pieces with ``lo <= lo_at_most`` and ``hi >= hi_at_least``."""
        r = bisect.bisect_right(self.lows, lo_at_most)  # leaves [0, r)
        tree, size, out = self.tree, self.size, []
        stack = [(1, 0, size)]
        while stack:
            node, a, b = stack.pop()
            if a >= r or tree[node] < hi_at_least:
                continue
            if node >= size:
                out.append(self.ids[node - size])
                continue
            mid = (a + b) // 2
            stack.append((2 * node + 1, mid, b))
            stack.append((2 * node, a, mid))
        return out


def _pair_order(pair: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    a, i, b, j = pair
    return a, b, i, j  # arms, then the pieces of the first, then of the second


def _collisions(inst: Instance, lines: list[list[tuple[float, float, float, float]]]) -> list:
    """Every pair of pieces of two different arms that overlap in time (by more than the
    tolerance) with zones at most ``margin`` apart, as (a, i, b, j) with a < b, in the order
    of (a, b, i, j); at
    most MAX_COLLISIONS_LISTED + 1 of them.

    A sweep over the pieces of all arms in order of their start, not a comparison of
    neighbouring arms only: each piece is compared, as it starts, with the pieces of every
    other arm still active then (which overlap it in time), looked up by height where an arm
    has many at once (a plan that starts actions early). O(P m + P log P) for P pieces and m
    arms, plus the pairs found.
    """
    margin = inst.margin
    pieces = [(s, e, lo, hi, a, i) for a, line in enumerate(lines)
              for i, (s, e, lo, hi) in enumerate(line) if math.isfinite(s)]  # fmt: skip
    pieces.sort(key=lambda p: (p[0], p[4], p[5]))
    active: list[dict[int, tuple]] = [{} for _ in lines]
    index: list[_HeightIndex | None] = [None] * len(lines)
    ends: list[tuple[float, int, int]] = []  # (end, arm, piece) of the active pieces
    found: list[tuple[int, int, int, int]] = []
    for piece in pieces:
        s, e, lo, hi, a, i = piece
        # A piece that ends within the tolerance of this start overlaps nothing from here on.
        while ends and (ends[0][0] - s <= _tol(s) if s >= 0 else ends[0][0] <= s):
            _, b, j = heapq.heappop(ends)
            del active[b][j]
            if (ib := index[b]) is not None:
                ib.set(j, False)
        if e - s > _tol(s):
            slack = 1e-9 * (1.0 + abs(lo) + abs(hi) + margin)  # a superset; exact test below
            for b, others in enumerate(active):
                if b == a or not others:
                    continue
                near: Iterable[tuple]
                if (ib := index[b]) is None:
                    near = others.values()
                else:
                    near = [others[j] for j in ib.reaching(hi + margin + slack,
                                                                 lo - margin - slack)]  # fmt: skip
                for s1, e1, lo1, hi1, _, j in near:
                    overlap = min(e, e1) - max(s, s1)
                    if overlap <= _tol(max(s, s1)):
                        continue
                    if max(lo - hi1, lo1 - hi) <= margin:
                        found.append((a, i, b, j) if a < b else (b, j, a, i))
                        if len(found) > MAX_COLLISIONS_LISTED:
                            return sorted(found, key=_pair_order)
        if s < 0 or e - s > _tol(s):
            active[a][i] = piece
            heapq.heappush(ends, (e, a, i))
            ia = index[a]
            if ia is None and len(active[a]) > _INDEX_FROM:
                index[a] = ia = _HeightIndex(lines[a])
                for j in active[a]:
                    ia.set(j, True)
            elif ia is not None:
                ia.set(i, True)
    return sorted(found, key=_pair_order)


def _yield_violations(inst: Instance, plan: Plan) -> list[Violation]:
    """The yields' own checks: one list per arm, each before a pick of that arm (or after its
    last), at a finite start >= 0, to a height on the rail."""
    out: list[Violation] = []
    if plan.yields and len(plan.yields) != inst.n_arms:
        return [Violation("yield", f"{len(plan.yields)} yield lists, {inst.n_arms} arms")]
    lo, hi = inst.rail
    for k, ys in enumerate(plan.yields):
        for i, y in enumerate(ys):
            where = f"arm {k} yield {i}"
            if not 0 <= y.before <= len(plan.routes[k]):
                out.append(Violation("yield", f"{where}: before={y.before} is not in "
                                              f"0..{len(plan.routes[k])}"))  # fmt: skip
            if not (math.isfinite(y.start) and y.start >= 0):
                out.append(Violation("yield", f"{where}: start {y.start} < 0"))
            if not (math.isfinite(y.z) and lo <= y.z <= hi):
                out.append(Violation("yield", f"{where}: height {y.z} is off the rail "
                                              f"[{lo:g}, {hi:g}]"))  # fmt: skip
    return out


def validate(inst: Instance, plan: Plan) -> list[Violation]:
    """Every rule of docs/rules.md §6 the plan breaks (empty when valid).

    The collision rule is checked for every pair of arms, not only neighbours, by a sweep
    over the actions of all arms (:func:`_collisions`): O(P (m + log P)) for P picks; at most
    :data:`MAX_COLLISIONS_LISTED` collisions are listed. A plan with more picks than targets
    (or a target out of range) gets only the per-pick verdicts: its timeline is not built.
    """
    out: list[Violation] = []
    m, n = inst.n_arms, inst.n_targets
    if len(plan.routes) != m:
        out.append(Violation("arms", f"plan has {len(plan.routes)} routes, instance has {m} arms"))
        return out
    seen: dict[int, int] = {}
    for k, route in enumerate(plan.routes):
        for i, pick in enumerate(route):
            if not (0 <= pick.target < n):
                out.append(
                    Violation(
                        "target", f"arm {k} pick {i}: target {pick.target} is not in 0..{n - 1}"
                    )
                )
            elif pick.target in seen:
                out.append(
                    Violation(
                        "duplicate",
                        f"target {pick.target} is picked twice "
                        f"(arm {seen[pick.target]} and arm {k})",
                    )
                )
            else:
                seen[pick.target] = k
            if not math.isfinite(pick.start) or pick.start < 0:
                out.append(Violation("early_start", f"arm {k} pick {i}: start {pick.start} < 0"))
    if any(v.rule == "target" for v in out):
        return out
    missing = sorted(set(range(n)) - set(seen))
    if missing:
        out.append(Violation("missing", f"targets never picked: {missing}"))
    if sum(len(r) for r in plan.routes) > n:
        return out  # more picks than targets: the duplicates above; no timeline to check

    out += _yield_violations(inst, plan)
    if any(v.rule == "yield" for v in out):
        return out
    # Each start no earlier than the end of the same arm's previous action.
    for k, route in enumerate(plan.routes):
        t = 0.0
        for start, end, _, _, j in arm_actions(inst, k, route, plan.yields_of(k)):
            what = f"target {j}" if j >= 0 else "a yield"
            if start < t - _tol(t):
                out.append(
                    Violation(
                        "early_start",
                        f"arm {k}: {what} starts at {start:.9g}, before its previous action "
                        f"ends at {t:.9g}",
                    )
                )
            t = end

    # Collision rule: zones of any two arms more than margin apart at every moment.
    lines = [arm_timeline(inst, k, r, plan.yields_of(k)) for k, r in enumerate(plan.routes)]
    found = _collisions(inst, lines)
    for a, i, b, j in found[:MAX_COLLISIONS_LISTED]:
        s0, e0, lo0, hi0 = lines[a][i]
        s1, e1, lo1, hi1 = lines[b][j]
        sep = max(lo0 - hi1, lo1 - hi0)
        out.append(
            Violation(
                "collision",
                f"arms {a} and {b} during [{max(s0, s1):.6g}, {min(e0, e1):.6g}]: "
                f"zones [{lo0:.6g}, {hi0:.6g}] and [{lo1:.6g}, {hi1:.6g}] are "
                f"{sep:.6g} apart, need > {inst.margin:g}",
            )
        )
    if len(found) > MAX_COLLISIONS_LISTED:
        out.append(
            Violation(
                "collision",
                f"more collisions than the {MAX_COLLISIONS_LISTED} listed (the list stops there)",
            )
        )
    true_ms = plan_makespan(inst, plan)
    off = abs(plan.makespan - true_ms) > MAKESPAN_RTOL * max(abs(true_ms), 1e-12)
    if off or not math.isfinite(plan.makespan):
        out.append(
            Violation(
                "makespan", f"plan says makespan {plan.makespan:.9g}, recomputed {true_ms:.9g}"
            )
        )
    return out


# --------------------------------------------------------------------------- files


def _atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """JSON to a temp file, then rename: never half-written."""

    def write(f: IO[Any]) -> None:
        json.dump(obj, f)
        f.write("\n")

    atomic_write(path, write)


def _load_json(path: str | os.PathLike, fmt: str) -> dict[str, Any]:
    """An instances or plans file, read through the input gate (size limit, parse errors)."""
    what = "an instances or plans file"
    data = load_json(path, what, limit=MAX_DATA_BYTES, error=FormatError)
    if not isinstance(data, dict):
        raise FormatError(f"{path}: top level must be a JSON object")
    if data.get("format") != fmt:
        raise FormatError(f"{path}: key 'format': expected {fmt!r}, got {data.get('format')!r}")
    return data


def _short(value: Any, limit: int = 60) -> str:
    """``repr`` cut to one short line, for error messages about arbitrary JSON values."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _float_array(where: str, key: str, value: list) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float range
        raise FormatError(f"{where}: key '{key}': a coordinate is too large") from None
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"{where}: key '{key}': coordinates must be finite numbers")
    return arr


def _check_point(where: str, key: str, i: int, p: Any) -> None:
    if not isinstance(p, list) or len(p) != 3:
        raise FormatError(f"{where}: key '{key}': item {i}: expected [x, y, z], got {_short(p)}")
    for x in p:
        if not _is_number(x):
            raise FormatError(
                f"{where}: key '{key}': item {i}: coordinates must be numbers, got {_short(x)}"
            )


def _points(where: str, key: str, value: Any, most: int, what: str) -> np.ndarray:
    """A list of at most ``most`` [x, y, z] numbers (``what``: arms or targets); strings,
    booleans and nulls are refused, not converted."""
    if not isinstance(value, list) or not value:
        raise FormatError(f"{where}: key '{key}': expected a non-empty list of [x, y, z] points")
    if len(value) > most:  # before anything is converted or allocated
        raise FormatError(
            f"{where}: key '{key}': {len(value)} {what}, more than the limit of {most}"
        )
    for i, p in enumerate(value):
        _check_point(where, key, i, p)
    return _float_array(where, key, value).reshape(-1, 3)


def _segments(where: str, key: str, value: Any) -> np.ndarray:
    """A list of segments [[x, y, z], [x, y, z]] (S, 2, 3); may be empty."""
    if not isinstance(value, list):
        raise FormatError(
            f"{where}: key '{key}': expected a list of segments [[x, y, z], [x, y, z]]"
        )
    if len(value) > MAX_SEGMENTS:
        raise FormatError(
            f"{where}: key '{key}': {len(value)} segments, more than the limit of {MAX_SEGMENTS}"
        )
    for i, seg in enumerate(value):
        if not isinstance(seg, list) or len(seg) != 2:
            raise FormatError(
                f"{where}: key '{key}': item {i}: expected a segment [[x, y, z], [x, y, z]], "
                f"got {_short(seg)}"
            )
        for p in seg:
            _check_point(where, key, i, p)
    return _float_array(where, key, value).reshape(-1, 2, 3)


def _number(where: str, key: str, value: Any) -> float:
    try:
        return number(value, f"{where}: key '{key}'")
    except HarvestError as e:
        raise FormatError(str(e)) from None


def _rail(where: str, value: Any) -> tuple[float, float]:
    if value is None:
        return (-math.inf, math.inf)
    if not isinstance(value, list) or len(value) != 2:
        raise FormatError(f"{where}: key 'rail': expected [low, high], got {_short(value)}")
    return (_number(where, "rail", value[0]), _number(where, "rail", value[1]))


def uncertainty_from_json(value: Any, where: str = "instance") -> Uncertainty | None:
    """The optional ``uncertainty`` object of an instance (docs/rules.md §8); None if absent."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise FormatError(
            f"{where}: key 'uncertainty': expected an object "
            f'{{"grasp_failure": p, "duration_noise": s}}, got {_short(value)}'
        )
    unknown = sorted(set(value) - {"grasp_failure", "duration_noise"})
    if unknown:
        raise FormatError(
            f"{where}: key 'uncertainty.{unknown[0]}': unknown key (allowed: grasp_failure, "
            "duration_noise)"
        )
    try:
        return Uncertainty(value.get("grasp_failure", 0.0), value.get("duration_noise", 0.0))
    except HarvestError as e:
        raise FormatError(f"{where}: {e}") from None


def instance_from_json(d: Any, where: str = "instance") -> Instance:
    if not isinstance(d, dict):
        raise FormatError(f"{where}: expected a JSON object")
    for key in ("homes", "targets", "velocity", "grasp_time"):
        if key not in d:
            raise FormatError(f"{where}: missing key '{key}'")
    skeleton = d.get("skeleton")
    try:
        return Instance(
            homes=_points(where, "homes", d["homes"], MAX_ARMS, "arms"),
            targets=_points(where, "targets", d["targets"], MAX_TARGETS, "targets"),
            velocity=_number(where, "velocity", d["velocity"]),
            grasp_time=_number(where, "grasp_time", d["grasp_time"]),
            margin=_number(where, "margin", d.get("margin", 0.0)),
            rail=_rail(where, d.get("rail")),
            skeleton=None if skeleton is None else _segments(where, "skeleton", skeleton),
            uncertainty=uncertainty_from_json(d.get("uncertainty"), where),
        )
    except FormatError:
        raise
    except HarvestError as e:  # check_instance names the key after "instance: "
        raise FormatError(f"{where}{str(e).removeprefix('instance')}") from None


def read_instances(path: str | os.PathLike) -> list[Instance]:
    data = _load_json(path, INSTANCES_FORMAT)
    items = data.get("instances")
    if not isinstance(items, list):
        raise FormatError(f"{path}: key 'instances': expected a list")
    if not items:
        raise FormatError(f"{path}: key 'instances': the list is empty (at least one instance)")
    if len(items) > MAX_INSTANCES:
        raise FormatError(
            f"{path}: key 'instances': {len(items)} instances, more than the limit of "
            f"{MAX_INSTANCES}"
        )
    return [instance_from_json(d, f"{path}: instance {i}") for i, d in enumerate(items)]


def write_instances(path: str | os.PathLike, instances: Sequence[Instance]) -> None:
    _atomic_write_json(
        path, {"format": INSTANCES_FORMAT, "instances": [i.to_json() for i in instances]}
    )


def plan_from_json(d: Any, where: str = "plan") -> Plan:
    if not isinstance(d, dict):
        raise FormatError(f"{where}: expected a JSON object")
    if "routes" not in d:
        raise FormatError(f"{where}: missing key 'routes'")
    if "makespan" not in d:
        raise FormatError(f"{where}: missing key 'makespan'")
    routes = d["routes"]
    if not isinstance(routes, list) or not all(isinstance(r, list) for r in routes):
        raise FormatError(f"{where}: key 'routes': expected a list of lists (one per arm)")
    if len(routes) > MAX_ARMS:
        raise FormatError(
            f"{where}: key 'routes': {len(routes)} routes, more than the limit of {MAX_ARMS} arms"
        )
    n_picks = sum(len(r) for r in routes)
    if n_picks > MAX_PICKS:
        raise FormatError(
            f"{where}: key 'routes': {n_picks} picks, more than the limit of {MAX_PICKS}"
        )
    out: list[list[Pick]] = []
    for k, r in enumerate(routes):
        picks = []
        for i, p in enumerate(r):
            w = f"{where}: routes[{k}][{i}]"
            if not isinstance(p, dict) or "target" not in p or "start" not in p:
                raise FormatError(f"{w}: expected an object with keys 'target' and 'start'")
            t = p["target"]
            if isinstance(t, bool) or not isinstance(t, int):
                raise FormatError(f"{w}: key 'target': expected an integer, got {_short(t)}")
            picks.append(Pick(target=t, start=_number(w, "start", p["start"])))
        out.append(picks)
    return Plan(
        routes=out,
        makespan=_number(where, "makespan", d["makespan"]),
        solve_time_s=_number(where, "solve_time_s", d.get("solve_time_s", 0.0)),
        yields=_yields(where, d.get("yields"), len(routes)),
    )


def _yields(where: str, value: Any, arms: int) -> list[list[Yield]]:
    """The optional key ``yields``: one list per arm of {before, start, z}."""
    if value is None:
        return []
    if (
        not isinstance(value, list)
        or len(value) != arms
        or not all(isinstance(ys, list) for ys in value)
    ):
        raise FormatError(f"{where}: key 'yields': expected a list of lists (one per arm)")
    if sum(len(ys) for ys in value) > MAX_PICKS:
        raise FormatError(f"{where}: key 'yields': more than the limit of {MAX_PICKS} yields")
    out = []
    for k, ys in enumerate(value):
        row = []
        for i, y in enumerate(ys):
            w = f"{where}: yields[{k}][{i}]"
            if not isinstance(y, dict) or not {"before", "start", "z"} <= set(y):
                raise FormatError(f"{w}: expected an object with keys 'before', 'start' and 'z'")
            b = y["before"]
            if isinstance(b, bool) or not isinstance(b, int):
                raise FormatError(f"{w}: key 'before': expected an integer, got {_short(b)}")
            row.append(Yield(before=b, start=_number(w, "start", y["start"]),
                             z=_number(w, "z", y["z"])))  # fmt: skip
        out.append(row)
    return out


def read_plans(path: str | os.PathLike) -> tuple[str, list[Plan]]:
    """Return (method, plans)."""
    data = _load_json(path, PLANS_FORMAT)
    items = data.get("plans")
    if not isinstance(items, list):
        raise FormatError(f"{path}: key 'plans': expected a list")
    if not items:
        raise FormatError(f"{path}: key 'plans': the list is empty (at least one plan)")
    if len(items) > MAX_INSTANCES:
        raise FormatError(
            f"{path}: key 'plans': {len(items)} plans, more than the limit of {MAX_INSTANCES}"
        )
    method = data.get("method", "")
    if not isinstance(method, str):
        raise FormatError(f"{path}: key 'method': expected a string")
    return method, [plan_from_json(d, f"{path}: plan {i}") for i, d in enumerate(items)]


def plans_to_json(method: str, plans: Sequence[Plan]) -> dict[str, Any]:
    """A plans file's document (docs/rules.md §6)."""
    return {"format": PLANS_FORMAT, "method": method, "plans": [p.to_json() for p in plans]}


def write_plans(path: str | os.PathLike, method: str, plans: Sequence[Plan]) -> None:
    _atomic_write_json(path, plans_to_json(method, plans))
