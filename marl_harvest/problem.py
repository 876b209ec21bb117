"""The problem model of docs/rules.md §2 and §6: instances, plans, their files, and the validator.

The validator here is deliberately independent of the batched simulator
(``marl_harvest.sim``): it re-derives every rule from the timeline of a plan with
plain numpy, so parity tests between the two catch a bug in either.
"""

from __future__ import annotations

import bisect
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marl_harvest.atomic import atomic_write
from marl_harvest.errors import HarvestError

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


def action_end(start: Any, distance: Any, velocity: Any, grasp_time: Any) -> Any:
    """When an action that starts at ``start`` ends: ``start + travel + grasp``, added in that
    order (the simulator's times, bit for bit)."""
    return start + travel_time(distance, velocity) + grasp_time


@dataclass(frozen=True)
class Instance:
    """One harvesting problem: ``m`` arm homes (strictly increasing z) and ``n`` targets."""

    homes: np.ndarray  # (m, 3) float64
    targets: np.ndarray  # (n, 3) float64
    velocity: float = 1.0
    grasp_time: float = 1.0
    margin: float = 0.0
    #: Optional tree skeleton (segments (S, 2, 3)) for drawing; not part of the rules.
    skeleton: np.ndarray | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "homes", np.asarray(self.homes, dtype=np.float64).reshape(-1, 3))
        object.__setattr__(
            self, "targets", np.asarray(self.targets, dtype=np.float64).reshape(-1, 3)
        )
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
        if self.skeleton is not None:
            d["skeleton"] = np.asarray(self.skeleton).tolist()
        return d


def check_instance(inst: Instance, where: str = "instance") -> None:
    """Raise HarvestError naming the key when an instance breaks docs/rules.md §2."""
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


def default_homes(m: int) -> np.ndarray:
    """The default homes (docs/rules.md §2): x = 0.5, y = 0, z = (k + 0.5) / m."""
    return np.array([[0.5, 0.0, (k + 0.5) / m] for k in range(m)], dtype=np.float64)


@dataclass(frozen=True)
class Pick:
    target: int
    start: float


@dataclass
class Plan:
    """A plan (docs/rules.md §6): ``routes[k]``, arm k's picks in order with their start times."""

    routes: list[list[Pick]]
    makespan: float
    solve_time_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "routes": [[{"target": p.target, "start": p.start} for p in r] for r in self.routes],
            "makespan": self.makespan,
            "solve_time_s": self.solve_time_s,
        }


@dataclass(frozen=True)
class Violation:
    """One broken rule: ``rule`` is a stable name, ``reason`` a readable sentence."""

    rule: str  # arms | target | duplicate | missing | early_start | collision | makespan
    reason: str

    def __str__(self) -> str:
        return f"{self.rule}: {self.reason}"


# --------------------------------------------------------------------------- timeline


def _tol(t: float) -> float:
    return TIME_TOL * max(1.0, abs(t))


def arm_timeline(
    inst: Instance, arm: int, route: Sequence[Pick]
) -> list[tuple[float, float, float, float]]:
    """Arm ``arm``'s zones over time as (t0, t1, z_lo, z_hi), half-open in time [t0, t1).

    An action occupies [start, end) with its closed height interval; between actions
    (and before the first, and forever after the last) the arm is a point at its height.
    """
    pieces = []
    p = inst.homes[arm]
    t = 0.0
    for pick in route:
        q = inst.targets[pick.target]
        if pick.start > t:
            pieces.append((t, pick.start, p[2], p[2]))
        end = pick.start + inst.duration(p, q)
        lo, hi = min(p[2], q[2]), max(p[2], q[2])
        pieces.append((pick.start, end, lo, hi))
        p, t = q, max(end, pick.start)
    pieces.append((t, math.inf, p[2], p[2]))
    return pieces


def plan_makespan(inst: Instance, plan: Plan) -> float:
    """The largest arm time (end of its last action) of a plan, recomputed from the instance."""
    best = 0.0
    for k, route in enumerate(plan.routes[: inst.n_arms]):
        p = inst.homes[k]
        for pick in route:
            if 0 <= pick.target < inst.n_targets:
                q = inst.targets[pick.target]
                best = max(best, pick.start + inst.duration(p, q))
                p = q
    return best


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


class _Timeline(list):
    """An arm's pieces, with their start and end times apart, to find overlaps quickly."""

    def __init__(self, pieces: list[tuple[float, float, float, float]]) -> None:
        super().__init__(pieces)
        self.t0 = [p[0] for p in pieces]
        self.t1 = [p[1] for p in pieces]
        # Starts and ends both in order (always, unless a plan starts actions early): then the
        # pieces that overlap [s, e) are one contiguous run, found by bisection.
        self.sorted = _nondecreasing(self.t0) and _nondecreasing(self.t1)

    def overlapping(self, s: float, e: float) -> list[tuple[float, float, float, float]]:
        """The pieces that may overlap [s, e) in time: every one that does, in order."""
        if not self.sorted:
            return self
        return self[bisect.bisect_right(self.t1, s) : bisect.bisect_left(self.t0, e)]


def _nondecreasing(xs: list[float]) -> bool:
    return all(xs[i] <= xs[i + 1] for i in range(len(xs) - 1))


def validate(inst: Instance, plan: Plan) -> list[Violation]:
    """Every rule of docs/rules.md §6 the plan breaks (empty when valid)."""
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

    # Each start no earlier than the end of the same arm's previous action.
    for k, route in enumerate(plan.routes):
        p, t = inst.homes[k], 0.0
        for i, pick in enumerate(route):
            if pick.start < t - _tol(t):
                out.append(
                    Violation(
                        "early_start",
                        f"arm {k} pick {i} (target {pick.target}) starts at {pick.start:.9g}, "
                        f"before its previous action ends at {t:.9g}",
                    )
                )
            q = inst.targets[pick.target]
            t = pick.start + inst.duration(p, q)
            p = q

    # Collision rule: zones of any two arms more than margin apart at every moment.
    lines = [_Timeline(arm_timeline(inst, k, r)) for k, r in enumerate(plan.routes)]
    for a in range(m):
        for b in range(a + 1, m):
            for s0, e0, lo0, hi0 in lines[a]:
                for s1, e1, lo1, hi1 in lines[b].overlapping(s0, e0):
                    overlap = min(e0, e1) - max(s0, s1)
                    if overlap <= _tol(max(s0, s1)):
                        continue
                    sep = max(lo0 - hi1, lo1 - hi0)
                    if sep <= inst.margin:
                        out.append(
                            Violation(
                                "collision",
                                f"arms {a} and {b} during [{max(s0, s1):.6g}, {min(e0, e1):.6g}]: "
                                f"zones [{lo0:.6g}, {hi0:.6g}] and [{lo1:.6g}, {hi1:.6g}] are "
                                f"{sep:.6g} apart, need > {inst.margin:g}",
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
    atomic_write(path, lambda f: (json.dump(obj, f), f.write("\n")))


def _load_json(path: str | os.PathLike, fmt: str) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise FormatError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(f"{path}: not valid UTF-8 JSON ({e})") from None
    except RecursionError:
        raise FormatError(
            f"{path}: JSON nested too deeply to be an instances or plans file"
        ) from None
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


def _points(where: str, key: str, value: Any, allow_empty: bool = False) -> np.ndarray:
    """A list of [x, y, z] numbers; strings, booleans and nulls are refused, not converted."""
    if not isinstance(value, list) or (not value and not allow_empty):
        raise FormatError(f"{where}: key '{key}': expected a non-empty list of [x, y, z] points")
    for i, p in enumerate(value):
        _check_point(where, key, i, p)
    return _float_array(where, key, value).reshape(-1, 3)


def _segments(where: str, key: str, value: Any) -> np.ndarray:
    """A list of segments [[x, y, z], [x, y, z]] (S, 2, 3); may be empty."""
    if not isinstance(value, list):
        raise FormatError(
            f"{where}: key '{key}': expected a list of segments [[x, y, z], [x, y, z]]"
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
    if _is_number(value):
        try:
            out = float(value)
        except OverflowError:  # an integer beyond float range
            out = math.inf
        if math.isfinite(out):
            return out
    raise FormatError(f"{where}: key '{key}': expected a finite number, got {_short(value)}")


def instance_from_json(d: Any, where: str = "instance") -> Instance:
    if not isinstance(d, dict):
        raise FormatError(f"{where}: expected a JSON object")
    for key in ("homes", "targets", "velocity", "grasp_time"):
        if key not in d:
            raise FormatError(f"{where}: missing key '{key}'")
    skeleton = d.get("skeleton")
    try:
        return Instance(
            homes=_points(where, "homes", d["homes"]),
            targets=_points(where, "targets", d["targets"]),
            velocity=_number(where, "velocity", d["velocity"]),
            grasp_time=_number(where, "grasp_time", d["grasp_time"]),
            margin=_number(where, "margin", d.get("margin", 0.0)),
            skeleton=None if skeleton is None else _segments(where, "skeleton", skeleton),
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
    )


def read_plans(path: str | os.PathLike) -> tuple[str, list[Plan]]:
    """Return (method, plans)."""
    data = _load_json(path, PLANS_FORMAT)
    items = data.get("plans")
    if not isinstance(items, list):
        raise FormatError(f"{path}: key 'plans': expected a list")
    if not items:
        raise FormatError(f"{path}: key 'plans': the list is empty (at least one plan)")
    method = data.get("method", "")
    if not isinstance(method, str):
        raise FormatError(f"{path}: key 'method': expected a string")
    return method, [plan_from_json(d, f"{path}: plan {i}") for i, d in enumerate(items)]


def write_plans(path: str | os.PathLike, method: str, plans: Sequence[Plan]) -> None:
    _atomic_write_json(
        path, {"format": PLANS_FORMAT, "method": method, "plans": [p.to_json() for p in plans]}
    )
