"""Traces (docs/rules.md §8): every attempt an episode made, and their independent checker.

Under the outcome model a grasp can fail and take another time than its nominal one, so a plan
(routes with start times) no longer says what happened. A trace does: each attempt's arm,
apple, start, realised end, success, and the heights it moved between. :func:`validate_trace`
re-derives the rules from the trace alone, with plain Python (the simulator is not used):

* each arm's attempts follow each other (a start no earlier than the previous end) and begin
  where the last one ended (``z_from``), at home first; ``z_to`` is the apple's height;
* each apple is picked exactly once: exactly one successful attempt, and none after it; no
  two attempts on one apple overlap in time;
* the collision rule (§4) holds for the *realised* motion: an attempt occupies
  ``[min(z_from, z_to), max(z_from, z_to)]`` from its start to its end, an arm between
  attempts the point of its height (the validator's sweep, on these pieces);
* the makespan is the last end, within the validator's tolerance.

File: ``{"format": "marl-harvest-trace/1", "margin": M, "makespan": T, "attempts": [...]}``,
``"yields"`` (the §5 slides, ``{"arm", "start", "end", "z_from", "z_to"}``) where there were
any, and ``"arms"``, ``"targets"`` (the instance's counts, optional).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import Any

from marl_harvest.inputs import MAX_DATA_BYTES, MAX_PICKS, load_json
from marl_harvest.problem import (
    MAKESPAN_RTOL,
    FormatError,
    Instance,
    Violation,
    _atomic_write_json,
    _collisions,
    _tol,
)

TRACE_FORMAT = "marl-harvest-trace/1"
#: Heights in a trace must match the instance's to this (m): traces are written in float64.
Z_TOL = 1e-9


@dataclass(frozen=True)
class Attempt:
    """One grasp attempt: arm ``arm`` moved from height ``z_from`` to apple ``target`` (at
    ``z_to``) during ``[start, end)``; ``success``: the apple came off."""

    arm: int
    target: int
    start: float
    end: float
    success: bool
    z_from: float
    z_to: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Slide:
    """A yield (docs/rules.md §5): arm ``arm`` slid from ``z_from`` to ``z_to``."""

    arm: int
    start: float
    end: float
    z_from: float
    z_to: float

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Trace:
    """What one episode did, attempt by attempt (the module doc)."""

    margin: float
    makespan: float
    attempts: list[Attempt]
    yields: list[Slide] = field(default_factory=list)
    #: Free-form facts for people (method, seeds); not checked.
    meta: dict[str, Any] = field(default_factory=dict)
    #: The instance's arm and target counts (optional keys ``arms`` and ``targets``), which
    #: tell a trace of another instance apart.
    shape: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": TRACE_FORMAT, "margin": self.margin,
                             "makespan": self.makespan,
                             "attempts": [a.to_json() for a in self.attempts]}  # fmt: skip
        d.update(self.shape)
        if self.yields:
            d["yields"] = [y.to_json() for y in self.yields]
        if self.meta:
            d["meta"] = self.meta
        return d


def write_trace(path: str | os.PathLike, trace: Trace) -> None:
    """The trace as JSON, atomically (a temp file, then a rename)."""
    _atomic_write_json(path, trace.to_json())


# --------------------------------------------------------------------------- reading


def _where(path: Any, key: str, i: int | None = None) -> str:
    return f"{path}: key '{key}'" + ("" if i is None else f": item {i}")


def _num(where: str, key: str, v: Any) -> float:
    ok = not isinstance(v, bool) and isinstance(v, int | float) and -math.inf < v < math.inf
    if ok and isinstance(v, int) and abs(v) > 1e300:  # an integer beyond float range
        ok = False
    if not ok:
        raise FormatError(f"{where}: '{key}' must be a finite number, got {repr(v)[:40]}")
    return float(v)


def _int(where: str, key: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise FormatError(f"{where}: '{key}' must be an integer >= 0, got {repr(v)[:40]}")
    return v


def _items(path: Any, d: dict[str, Any], key: str, required: bool) -> list[dict[str, Any]]:
    items = d.get(key, None if required else [])
    if not isinstance(items, list):
        raise FormatError(f"{_where(path, key)}: expected a list")
    if len(items) > MAX_PICKS:
        raise FormatError(
            f"{_where(path, key)}: {len(items)} entries, more than the limit of {MAX_PICKS}"
        )
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise FormatError(f"{_where(path, key, i)}: expected an object")
    return items


def trace_from_json(d: Any, path: Any = "trace") -> Trace:
    """A trace from its JSON object; every malformed key is a one-line :class:`FormatError`."""
    if not isinstance(d, dict):
        raise FormatError(f"{path}: top level must be a JSON object")
    if d.get("format") != TRACE_FORMAT:
        raise FormatError(
            f"{path}: key 'format': expected {TRACE_FORMAT!r}, got {d.get('format')!r:.60}"
        )
    for key in ("margin", "makespan", "attempts"):
        if key not in d:
            raise FormatError(f"{path}: missing key '{key}'")
    margin = _num(str(path), "margin", d["margin"])
    makespan = _num(str(path), "makespan", d["makespan"])
    attempts = []
    for i, a in enumerate(_items(path, d, "attempts", True)):
        w = _where(path, "attempts", i)
        for key in ("arm", "target", "start", "end", "success", "z_from", "z_to"):
            if key not in a:
                raise FormatError(f"{w}: missing key '{key}'")
        if not isinstance(a["success"], bool):
            raise FormatError(
                f"{w}: 'success' must be true or false, got {repr(a['success'])[:40]}"
            )
        attempts.append(
            Attempt(
                _int(w, "arm", a["arm"]),
                _int(w, "target", a["target"]),
                _num(w, "start", a["start"]),
                _num(w, "end", a["end"]),
                a["success"],
                _num(w, "z_from", a["z_from"]),
                _num(w, "z_to", a["z_to"]),
            )  # fmt: skip
        )
    slides = []
    for i, y in enumerate(_items(path, d, "yields", False)):
        w = _where(path, "yields", i)
        for key in ("arm", "start", "end", "z_from", "z_to"):
            if key not in y:
                raise FormatError(f"{w}: missing key '{key}'")
        slides.append(
            Slide(
                _int(w, "arm", y["arm"]),
                _num(w, "start", y["start"]),
                _num(w, "end", y["end"]),
                _num(w, "z_from", y["z_from"]),
                _num(w, "z_to", y["z_to"]),
            )  # fmt: skip
        )
    meta = d.get("meta", {})
    shape = {k: _int(str(path), k, d[k]) for k in ("arms", "targets") if k in d}
    return Trace(margin, makespan, attempts, slides, meta if isinstance(meta, dict) else {}, shape)


def read_trace(path: str | os.PathLike) -> Trace:
    """Read a trace file through the input gate (size limit, parse errors: one line each)."""
    data = load_json(path, "a trace file", limit=MAX_DATA_BYTES, error=FormatError)
    return trace_from_json(data, path)


# --------------------------------------------------------------------------- the checker


def _moves(trace: Trace, m: int) -> list[list[tuple[float, float, float, float, str]]]:
    """Per arm, its attempts and slides in time order: (start, end, z_from, z_to, what)."""
    out: list[list[tuple[float, float, float, float, str]]] = [[] for _ in range(m)]
    for i, a in enumerate(trace.attempts):
        out[a.arm].append((a.start, a.end, a.z_from, a.z_to, f"attempt {i} (target {a.target})"))
    for i, y in enumerate(trace.yields):
        out[y.arm].append((y.start, y.end, y.z_from, y.z_to, f"yield {i}"))
    for line in out:
        line.sort(key=lambda mv: (mv[0], mv[1]))
    return out


def check_trace_instance(inst: Instance, trace: Trace) -> None:
    """Raise :class:`FormatError` (one line) when the trace cannot be of ``inst``: another
    margin, arm or target count, an arm or target out of range, or a ``z_to`` that is not its
    target's height."""
    m, n = inst.n_arms, inst.n_targets
    head = "the trace is not of this instance:"
    if abs(trace.margin - inst.margin) > Z_TOL:
        raise FormatError(f"{head} its margin is {trace.margin:g}, the instance's {inst.margin:g}")
    for i, a in enumerate(trace.attempts):
        if a.arm >= m or a.target >= n:
            raise FormatError(f"{head} attempt {i} names arm {a.arm} and target {a.target}; the "
                              f"instance has {m} arms and {n} targets")  # fmt: skip
        if abs(a.z_to - inst.targets[a.target, 2]) > Z_TOL:
            raise FormatError(f"{head} attempt {i}'s z_to {a.z_to:.9g} is not target "
                              f"{a.target}'s height {inst.targets[a.target, 2]:.9g}")  # fmt: skip
    for i, y in enumerate(trace.yields):
        if y.arm >= m:
            raise FormatError(f"{head} yield {i} names arm {y.arm}; the instance has {m} arms")
    for key, have in (("arms", m), ("targets", n)):
        said = trace.shape.get(key)
        if said is not None and said != have:
            raise FormatError(f"{head} it has {said} {key}, the instance {have}")


def validate_trace(inst: Instance, trace: Trace) -> list[Violation]:
    """Every rule the trace breaks for ``inst`` (empty when it keeps them all; module doc).
    A trace of another instance raises :class:`FormatError` (:func:`check_trace_instance`)."""
    m, n = inst.n_arms, inst.n_targets
    check_trace_instance(inst, trace)
    out: list[Violation] = []
    lines = []
    for k, moves in enumerate(_moves(trace, m)):
        z, t, pieces = float(inst.homes[k, 2]), 0.0, []
        for start, end, z0, z1, what in moves:
            if not 0 <= start <= end:
                out.append(Violation("early_start", f"arm {k}: {what} runs from {start:.9g} "
                                                    f"to {end:.9g}"))  # fmt: skip
            if start < t - _tol(t):
                out.append(
                    Violation(
                        "early_start",
                        f"arm {k}: {what} starts at {start:.9g}, "
                        f"before its previous move ends at {t:.9g}",
                    )
                )
            if abs(z0 - z) > Z_TOL:
                out.append(Violation("teleport", f"arm {k}: {what} starts at height {z0:.9g}, "
                                                 f"the arm stands at {z:.9g}"))  # fmt: skip
            if start > t:
                pieces.append((t, start, z, z))
            pieces.append((start, end, min(z0, z1), max(z0, z1)))
            z, t = z1, max(t, end)
        pieces.append((t, math.inf, z, z))
        lines.append(pieces)
    lo, hi = inst.rail
    for i, y in enumerate(trace.yields):
        if not lo <= y.z_to <= hi:
            out.append(Violation("yield", f"yield {i} of arm {y.arm} slides to {y.z_to:.9g}, off "
                                          f"the rail [{lo:g}, {hi:g}]"))  # fmt: skip
    out += _picked_once(trace, n)
    for a, i, b, j in _collisions(inst, lines)[:10]:
        s0, e0, lo0, hi0 = lines[a][i]
        s1, e1, lo1, hi1 = lines[b][j]
        out.append(Violation("collision", f"arms {a} and {b} during [{max(s0, s1):.6g}, "
                                          f"{min(e0, e1):.6g}]: zones [{lo0:.6g}, {hi0:.6g}] and "
                                          f"[{lo1:.6g}, {hi1:.6g}] are within margin "
                                          f"{inst.margin:g}"))  # fmt: skip
    last = max((a.end for a in trace.attempts), default=0.0)
    last = max([last] + [y.end for y in trace.yields])
    if abs(trace.makespan - last) > MAKESPAN_RTOL * max(abs(last), 1e-12):
        out.append(Violation("makespan", f"trace says makespan {trace.makespan:.9g}, its last "
                                         f"move ends at {last:.9g}"))  # fmt: skip
    return out


def _picked_once(trace: Trace, n: int) -> list[Violation]:
    """Each apple: exactly one success, nothing after it, no two attempts at once."""
    out = []
    by_target: list[list[Attempt]] = [[] for _ in range(n)]
    for a in trace.attempts:
        by_target[a.target].append(a)
    missing = []
    for j, tries in enumerate(by_target):
        tries.sort(key=lambda a: (a.start, a.end))
        wins = [a for a in tries if a.success]
        if not wins:
            missing.append(j)
        elif len(wins) > 1:
            out.append(Violation("duplicate", f"target {j} is picked {len(wins)} times"))
        elif tries[-1] is not wins[0]:
            out.append(Violation("duplicate", f"target {j} is attempted again after its pick"))
        for a, b in zip(tries, tries[1:], strict=False):
            if b.start < a.end - _tol(a.end):
                out.append(Violation("duplicate", f"target {j}: arms {a.arm} and {b.arm} "
                                                  f"attempt it at the same time"))  # fmt: skip
    if missing:
        out.append(Violation("missing", f"targets never picked: {missing}"))
    return out
