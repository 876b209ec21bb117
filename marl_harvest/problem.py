"""The problem model of docs/rules.md §2 and §6: instances, plans, their files, and the validator.

The validator here is deliberately independent of the batched simulator
(``marl_harvest.sim``): it re-derives every rule from the timeline of a plan with
plain numpy, so parity tests between the two catch a bug in either.
"""

from __future__ import annotations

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
    lines = [arm_timeline(inst, k, r) for k, r in enumerate(plan.routes)]
    for a in range(m):
        for b in range(a + 1, m):
            for s0, e0, lo0, hi0 in lines[a]:
                for s1, e1, lo1, hi1 in lines[b]:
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
    if not isinstance(data, dict):
        raise FormatError(f"{path}: top level must be a JSON object")
    if data.get("format") != fmt:
        raise FormatError(f"{path}: key 'format': expected {fmt!r}, got {data.get('format')!r}")
    return data


def _points(where: str, key: str, value: Any, allow_empty: bool = False) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FormatError(f"{where}: key '{key}': expected a list of [x, y, z] numbers") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or (arr.shape[0] == 0 and not allow_empty):
        raise FormatError(f"{where}: key '{key}': expected a non-empty list of [x, y, z] points")
    return arr


def _number(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise FormatError(f"{where}: key '{key}': expected a finite number, got {value!r}")
    return float(value)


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
            skeleton=None if skeleton is None else np.asarray(skeleton, dtype=np.float64),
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
                raise FormatError(f"{w}: key 'target': expected an integer, got {t!r}")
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
    method = data.get("method", "")
    if not isinstance(method, str):
        raise FormatError(f"{path}: key 'method': expected a string")
    return method, [plan_from_json(d, f"{path}: plan {i}") for i, d in enumerate(items)]


def write_plans(path: str | os.PathLike, method: str, plans: Sequence[Plan]) -> None:
    _atomic_write_json(
        path, {"format": PLANS_FORMAT, "method": method, "plans": [p.to_json() for p in plans]}
    )
