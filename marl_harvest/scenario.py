"""Scenarios: TOML files that say how to generate instances (arms, targets, distribution, timing).

Example (``scenarios/cube10_2arm.toml``)::

    name = "cube10_2arm"
    arms = 2
    targets = 10
    velocity = 1.0
    grasp_time = 1.0
    margin = 0.0
    # homes = [[0.5, 0.0, 0.25], [0.5, 0.0, 0.75]]   # default: z = (k + 0.5) / arms

    [distribution]
    kind = "uniform"          # or "apple_tree"
    low = [0.0, 0.0, 0.0]
    high = [1.0, 1.0, 1.0]

    # [uncertainty]           # optional (docs/rules.md §8); absent: deterministic rules
    # grasp_failure = 0.1     # each grasp fails with this probability, in [0, 1)
    # duration_noise = 0.1    # coefficient of variation of each action's duration factor

Instance ``i`` of ``generate(count, seed)`` depends only on ``(seed, i)``, so the first
10 of 100 instances equal the 10 of a shorter run.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from marl_harvest.atomic import PLAIN_NAME_RULE, is_plain_name
from marl_harvest.errors import HarvestError
from marl_harvest.generators import AppleTreeGenerator, TargetGenerator, UniformBoxGenerator
from marl_harvest.inputs import (
    MAX_ARMS,
    MAX_INSTANCES,
    MAX_POINTS,
    MAX_TARGETS,
    MAX_TEXT_BYTES,
    check_seed,
    load_toml,
)
from marl_harvest.problem import Instance, Uncertainty, default_homes


class ScenarioError(HarvestError):
    """A scenario file with an unknown key, a wrong type or an impossible value."""


#: The limits (arms, targets, instances and target points of one ``generate`` call) are the
#: documented ones of :mod:`marl_harvest.inputs`, for every path in; named here as before.
MAX_COUNT = MAX_INSTANCES

_TOP_KEYS = {"name", "arms", "targets", "velocity", "grasp_time", "margin", "homes", "distribution",
             "physics_dwell", "uncertainty"}  # fmt: skip
_DIST_KEYS = {
    "uniform": {"kind", "low", "high"},
    "apple_tree": {"kind", "offset", "apple_radius"},
}


@dataclass(frozen=True)
class Scenario:
    """How to draw instances; the defaults: the default scenario (rules §2), 10 targets, 2 arms."""

    name: str = "cube10_2arm"
    arms: int = 2
    targets: int = 10
    velocity: float = 1.0
    grasp_time: float = 1.0
    margin: float = 0.0
    homes: np.ndarray | None = None
    generator: TargetGenerator = field(default_factory=UniformBoxGenerator)
    #: PyBullet's grasp hold (s), where it is not ``grasp_time``: a calibrated scenario's
    #: ``grasp_time`` is the model's fit, the robot's own hold stays the source scenario's.
    physics_dwell: float | None = None
    #: The outcome model (docs/rules.md §8) its instances carry; None: deterministic.
    uncertainty: Uncertainty | None = None

    def __post_init__(self) -> None:
        for what, value, high in (
            ("arms", self.arms, MAX_ARMS),
            ("targets", self.targets, MAX_TARGETS),
        ):
            if (
                isinstance(value, bool)
                or not isinstance(value, numbers.Integral)
                or not 1 <= value <= high
            ):
                raise ScenarioError(
                    f"scenario {self.name}: {what} must be an integer in 1..{high}, got {value!r}"
                )
        homes = default_homes(self.arms) if self.homes is None else np.asarray(self.homes, float)
        object.__setattr__(self, "homes", homes)
        # Reuse the instance checks on a dummy target so the rules are stated once.
        Instance(homes, np.zeros((1, 3)), self.velocity, self.grasp_time, self.margin)

    def sized(self, arms: int, targets: int) -> Scenario:
        """The same scenario with another arm and target count (default homes when the arm
        count changes), named like the shipped ones, e.g. ``cube30_5arm``."""
        from dataclasses import replace

        homes = self.homes if arms == self.arms else None
        prefix = self.name.split("_")[0].rstrip("0123456789") or "cube"
        name = f"{prefix}{targets}_{arms}arm"
        return replace(self, name=name, arms=arms, targets=targets, homes=homes)

    def generate(self, count: int, seed: int) -> list[Instance]:
        """``count`` instances; instance i is drawn from its own stream of ``seed`` (an integer
        in 0..MAX_SEED, as every seed)."""
        try:
            check_seed(seed, f"scenario {self.name}: seed")
        except HarvestError as e:
            raise ScenarioError(str(e)) from None
        return self.draw(count, seed)

    def draw(self, count: int, seed: int) -> list[Instance]:
        """:meth:`generate` for a seed that a generator drew (any integer >= 0, e.g. the 63-bit
        streams of training and of the analytic backend); seeds from users go through
        :meth:`generate`."""
        for what, value, low in (("count", count, 1), ("seed", seed, 0)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
                raise ScenarioError(
                    f"scenario {self.name}: {what} must be an integer >= {low}, got {value!r}"
                )
        if count > MAX_COUNT or count * self.targets > MAX_POINTS:
            raise ScenarioError(
                f"scenario {self.name}: {count} instances of {self.targets} targets is more than "
                f"one call draws (at most {MAX_COUNT} instances and {MAX_POINTS} targets in all)"
            )
        seqs = np.random.SeedSequence(seed).spawn(count)
        out = []
        for i, s in enumerate(seqs):
            sample = self.generator.sample(np.random.default_rng(s), self.targets)
            try:
                inst = Instance(
                    homes=cast(np.ndarray, self.homes),  # set by __post_init__
                    targets=sample.targets,
                    velocity=self.velocity,
                    grasp_time=self.grasp_time,
                    margin=self.margin,
                    skeleton=sample.skeleton,
                    uncertainty=self.uncertainty,
                )
            except HarvestError as e:  # e.g. targets so far apart that times overflow
                raise ScenarioError(
                    f"scenario {self.name}: instance {i}{str(e).removeprefix('instance')}"
                ) from None
            out.append(inst)
        return out


def _err(path: str, key: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{path}: key '{key}': {msg}")


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _get_int(path: str, d: dict[str, Any], key: str, default: int, low: int, high: int) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(path, key, f"expected an integer >= {low}, got {_short(v)}")
    if v < low:
        raise _err(path, key, f"must be an integer >= {low}, got {v}")
    if v > high:
        raise _err(path, key, f"must be an integer <= {high} (the most a scenario draws), got {v}")
    return v


def _get_float(path: str, d: dict[str, Any], key: str, default: float, strict: bool) -> float:
    v = d.get(key, default)
    allowed = "a number > 0" if strict else "a number >= 0"
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _err(path, key, f"expected {allowed}, got {_short(v)}")
    try:
        v = float(v)
    except OverflowError:  # an integer beyond float range
        v = math.inf
    if not math.isfinite(v) or v < 0 or (strict and v == 0):
        raise _err(path, key, f"must be {allowed}, got {v}")
    return v


def _get_point(path: str, key: str, v: Any) -> tuple[float, float, float]:
    if (
        not isinstance(v, list)
        or len(v) != 3
        or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    ):
        raise _err(path, key, f"expected a list of 3 numbers [x, y, z], got {_short(v)}")
    try:
        point = (float(v[0]), float(v[1]), float(v[2]))
    except OverflowError:  # an integer beyond float range
        point = (math.inf,) * 3
    if not all(math.isfinite(x) for x in point):
        raise _err(path, key, f"coordinates must be finite numbers, got {_short(v)}")
    return point


def _generator(path: str, d: Any) -> TargetGenerator:
    if d is None:
        return UniformBoxGenerator()
    if not isinstance(d, dict):
        raise _err(path, "distribution", "expected a table [distribution] with a 'kind'")
    kind = d.get("kind", "uniform")
    if not isinstance(kind, str) or kind not in _DIST_KEYS:
        raise _err(path, "distribution.kind", f"must be one of {sorted(_DIST_KEYS)}, got {kind!r}")
    unknown = set(d) - _DIST_KEYS[kind]
    if unknown:
        raise _err(
            path,
            f"distribution.{sorted(unknown)[0]}",
            f"unknown key for kind {kind!r}; allowed: {sorted(_DIST_KEYS[kind])}",
        )
    if kind == "uniform":
        low = _get_point(path, "distribution.low", d.get("low", [0.0, 0.0, 0.0]))
        high = _get_point(path, "distribution.high", d.get("high", [1.0, 1.0, 1.0]))
        if any(h < lo for lo, h in zip(low, high, strict=True)):
            raise _err(path, "distribution.high", f"must be >= low in every axis ({low} > {high})")
        if not all(math.isfinite(h - lo) for lo, h in zip(low, high, strict=True)):
            raise _err(path, "distribution.high", "the box is too large (high - low overflows)")
        return UniformBoxGenerator(low=low, high=high)
    offset = _get_point(path, "distribution.offset", d.get("offset", [0.0, 0.0, 0.0]))
    radius = _get_float(path, d, "apple_radius", 0.04, strict=False)
    return AppleTreeGenerator(offset=offset, apple_radius=radius)


def _uncertainty(path: str, d: Any) -> Uncertainty | None:
    """The optional ``[uncertainty]`` table (docs/rules.md §8)."""
    if d is None:
        return None
    if not isinstance(d, dict):
        raise _err(path, "uncertainty", "expected a table with grasp_failure and duration_noise")
    unknown = sorted(set(d) - {"grasp_failure", "duration_noise"})
    if unknown:
        raise _err(path, f"uncertainty.{unknown[0]}",
                   "unknown key; allowed keys: ['duration_noise', 'grasp_failure']")  # fmt: skip
    try:
        return Uncertainty(d.get("grasp_failure", 0.0), d.get("duration_noise", 0.0))
    except HarvestError as e:
        raise ScenarioError(f"{path}: {e}") from None


def scenario_from_dict(d: dict[str, Any], path: str = "<scenario>") -> Scenario:
    unknown = set(d) - _TOP_KEYS
    if unknown:
        raise _err(path, sorted(unknown)[0], f"unknown key; allowed keys: {sorted(_TOP_KEYS)}")
    name = d.get("name", Path(path).stem)
    if not isinstance(name, str) or not name:
        raise _err(path, "name", f"expected a non-empty string, got {_short(name)}")
    if "name" in d and not is_plain_name(name):  # it names files and looks up the policy
        raise _err(path, "name", f"{_short(name)} is not a plain name ({PLAIN_NAME_RULE})")
    arms = _get_int(path, d, "arms", 2, 1, MAX_ARMS)
    n = _get_int(path, d, "targets", 10, 1, MAX_TARGETS)
    velocity = _get_float(path, d, "velocity", 1.0, strict=True)
    grasp = _get_float(path, d, "grasp_time", 1.0, strict=False)
    margin = _get_float(path, d, "margin", 0.0, strict=False)
    dwell = (
        _get_float(path, d, "physics_dwell", 0.0, strict=False) if "physics_dwell" in d else None
    )
    homes = None
    if "homes" in d:
        raw = d["homes"]
        if not isinstance(raw, list) or len(raw) != arms:
            raise _err(path, "homes", f"expected a list of {arms} points [x, y, z] (one per arm)")
        homes = np.array([_get_point(path, f"homes[{k}]", p) for k, p in enumerate(raw)])
        z = homes[:, 2]
        if np.any(np.diff(z) <= 0):
            raise _err(path, "homes", f"z must be strictly increasing by arm, got {z.tolist()}")
        if np.any(np.diff(z) <= margin):
            raise _err(path, "homes", f"neighbouring z must be more than margin={margin} apart")
    try:
        return Scenario(
            name=name,
            arms=arms,
            targets=n,
            velocity=velocity,
            grasp_time=grasp,
            margin=margin,
            homes=homes,
            generator=_generator(path, d.get("distribution")),
            physics_dwell=dwell,
            uncertainty=_uncertainty(path, d.get("uncertainty")),
        )
    except ScenarioError:
        raise
    except (HarvestError, ValueError) as e:
        raise ScenarioError(f"{path}: {str(e).removeprefix('instance: ')}") from None


def load_scenario(path: str | os.PathLike) -> Scenario:
    """Read a scenario TOML file; errors name the file, the key and what is allowed."""
    p = str(path)
    d = load_toml(p, "a scenario", limit=MAX_TEXT_BYTES, error=ScenarioError)
    return scenario_from_dict(d, p)


def resolve_scenario(scenario: Scenario | str | os.PathLike | None) -> Scenario:
    """A scenario given as an object, a TOML path, or ``None`` (the default cube)."""
    if scenario is None:
        return Scenario()
    if isinstance(scenario, Scenario):
        return scenario
    return load_scenario(scenario)
