"""Fit the analytic model ``duration = d / v + g`` to moves the physics world really makes.

The planners and the rules simulator only know ``v`` and ``g``; this says which ``v`` and ``g``
make them describe the physical arms, and how well (R^2, mean absolute and relative error).

One arm moves at a time: for each sample a random arm is chosen, the other arms are parked
(teleported, :meth:`PhysicsWorld.place_arm`) at the ends of their rails, below and above it in
arm order, so they are out of its way; the moving arm is teleported to a random start point
(uniform in the apples' bounding box, within its reach and clear of the parked arms) and sent
to a random unpicked apple it can reach. ``d`` is the Euclidean distance from the gripper's
start to the apple, the duration is what :meth:`PhysicsWorld.advance` reports. Moves that fail
(they should not) are left out of the fit and counted. A world whose apples usable by the
sampling run out is replaced by a fresh one from the factory.

:func:`fit_margin` measures the other figure the rules need, the margin: the least vertical
clearance (docs/rules.md §4) at which the physical arms never touch, whatever their horizontal
poses. The rule keeps two neighbouring arms' heights more than ``margin`` apart and nothing
else, so any two poses whose heights differ by more than the margin may meet. Each
*encounter* is one such pair: a random pair of neighbouring arms, each gripper teleported to a
random point (uniform in the box of the apples and homes, within reach), the lower arm at
mid-rail; the height difference at which they stop touching is found on a grid, then by
bisection. The margin is the largest of these over all encounters times a safety factor (for
what static poses do not show: the rail lagging or overshooting its target), rounded up to
0.1 mm.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from marl_harvest.physics.world import MoveResult, PhysicsConfig, PhysicsWorld
from marl_harvest.problem import Instance

WorldFactory = Callable[[], PhysicsWorld]


@dataclass(frozen=True)
class Calibration:
    """The least-squares fit of ``duration = distance / velocity + grasp_time``."""

    velocity: float
    grasp_time: float
    r2: float
    #: Mean absolute error of the fitted model (s).
    mae: float
    #: Mean of |predicted - measured| / measured.
    mre: float
    distances: np.ndarray  # (k,) m
    durations: np.ndarray  # (k,) s
    samples: tuple[MoveResult, ...]
    #: Moves that failed (collision or timeout), not in the fit.
    failed: int = 0

    def predict(self, distance: np.ndarray | float) -> np.ndarray:
        """The fitted duration (s) of moves of the given distance(s) (m)."""
        return np.asarray(distance, dtype=np.float64) / self.velocity + self.grasp_time


def fit_duration(distances: np.ndarray, durations: np.ndarray) -> tuple[float, float, float]:
    """(velocity, grasp_time, R^2) of the least-squares line duration = d / v + g."""
    d = np.asarray(distances, dtype=np.float64)
    y = np.asarray(durations, dtype=np.float64)
    if d.size < 2 or np.ptp(d) == 0:
        raise ValueError("need at least two samples with different distances to fit")
    a = np.column_stack([d, np.ones_like(d)])
    (slope, g), *_ = np.linalg.lstsq(a, y, rcond=None)
    pred = slope * d + g
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum((y - pred) ** 2)) / ss_tot if ss_tot > 0 else 1.0
    v = 1.0 / slope if slope > 0 else float("inf")
    return float(v), float(g), r2


def _parking(world: PhysicsWorld, arm: int) -> tuple[list[tuple[int, float]], float, float]:
    """Heights to park the other arms at, and the height band left to ``arm``."""
    lo, hi = world.robot.rail_range
    gap = world.clearance + 0.01  # clear of the pair pre-filter: they cannot touch
    park, m = [], world.n_arms
    for j in range(arm):  # below the moving arm, stacked from the bottom of the rail
        park.append((j, lo + j * gap))
    for j in range(arm + 1, m):  # above, stacked from the top
        park.append((j, hi - (m - 1 - j) * gap))
    band_lo = lo + arm * gap if arm > 0 else lo
    band_hi = hi - (m - 1 - arm) * gap if arm < m - 1 else hi
    return park, band_lo, band_hi


def calibrate(
    instance_or_world_factory: Instance | WorldFactory,
    moves: int,
    seed: int,
    config: PhysicsConfig | None = None,
) -> Calibration:
    """Drive ``moves`` single-arm moves (see module doc) and fit ``d / v + g`` to them.

    ``instance_or_world_factory`` is an instance (worlds are built with ``config``) or a
    callable returning a fresh :class:`PhysicsWorld`.
    """
    if moves < 2:
        raise ValueError(f"moves must be >= 2, got {moves}")
    if isinstance(instance_or_world_factory, Instance):
        inst = instance_or_world_factory

        def factory() -> PhysicsWorld:
            return PhysicsWorld(inst, config)
    else:
        factory = instance_or_world_factory
    rng = np.random.default_rng(seed)
    dist: list[float] = []
    dur: list[float] = []
    samples: list[MoveResult] = []
    failed, attempts = 0, 0
    world = factory()
    try:
        targets = world.instance.targets
        box_lo, box_hi = targets.min(0), targets.max(0)
        while len(samples) + failed < moves:
            attempts += 1
            if attempts > 100 * moves:
                raise RuntimeError(f"found only {len(samples)} usable moves in {attempts} tries")
            arm = int(rng.integers(world.n_arms))
            park, band_lo, band_hi = _parking(world, arm)
            free = np.flatnonzero(
                ~world.picked
                & world.reachable[arm]
                & (targets[:, 2] >= band_lo)
                & (targets[:, 2] <= band_hi)
            )
            if free.size == 0:
                if not world.picked.any():
                    continue  # this arm has no usable apple at all: try another arm
                world.close()
                world = factory()
                continue
            start = rng.uniform(box_lo, box_hi)
            start[2] = np.clip(start[2], band_lo, band_hi)
            target = int(rng.choice(free))
            try:
                for j, z in park:
                    world.place_arm(j, (*world.instance.homes[j, :2], z))
                world.place_arm(arm, start)
            except ValueError:
                continue  # start (or a parking spot) out of reach: draw again
            p0 = world.gripper_position(arm)
            world.begin(arm, target)
            result: MoveResult | None = None
            while result is None:
                for r in world.advance():
                    if r.arm == arm:
                        result = r
            if result.failed:
                failed += 1
                continue
            samples.append(result)
            dist.append(float(np.linalg.norm(targets[target] - p0)))
            dur.append(result.duration)
    finally:
        world.close()
    return fit_moves(dist, dur, samples, failed)


def fit_moves(distances: Any, durations: Any, samples: Any = (), failed: int = 0) -> Calibration:
    """The :class:`Calibration` of timed moves: ``distances`` (m) from each move's start to its
    apple, ``durations`` (s) as the physics measured them."""
    d, y = np.asarray(distances, dtype=np.float64), np.asarray(durations, dtype=np.float64)
    v, g, r2 = fit_duration(d, y)
    err = np.abs(d / v + g - y)
    return Calibration(
        velocity=v,
        grasp_time=g,
        r2=r2,
        mae=float(err.mean()),
        mre=float(np.mean(err / y)),
        distances=d,
        durations=y,
        samples=tuple(samples),
        failed=failed,
    )


#: What :func:`fit_margin` multiplies the largest touching height difference by.
MARGIN_SAFETY = 1.2
#: Grid step (m) of :func:`fit_margin`'s scan before the bisection.
_MARGIN_STEP = 0.005


@dataclass(frozen=True)
class MarginFit:
    """The least margin at which the physical arms never touch (see :func:`fit_margin`)."""

    #: ``safety * touch``, rounded up to 0.1 mm (m).
    margin: float
    #: The largest height difference (m) at which the arms of some encounter still touched.
    touch: float
    safety: float
    encounters: int
    #: Encounters whose arms touch at equal heights (the others never meet whatever the margin).
    touching: int


def _touch_height(world: PhysicsWorld, low: int, xy_low: tuple, xy_high: tuple, z0: float) -> float:
    """The largest height difference (>= 0) at which ``low`` (at ``z0``) and the arm above it
    touch, 0 where they never do; within 1e-6 m. Raises ValueError for an unreachable pose."""
    high, top = low + 1, world.clearance  # the pair pre-filter's bound: beyond it, no contact

    def touches(h: float) -> bool:
        world.place_arm(high, (*xy_high, z0 + h))
        return world.arms_touch(low, high)

    world.place_arm(low, (*xy_low, z0))
    if touches(top):
        raise RuntimeError(f"arms {low} and {high} touch {top} m apart: the pre-filter is wrong")
    steps = math.ceil(top / _MARGIN_STEP)
    grid = [top * i / steps for i in range(steps, -1, -1)]  # from the top down
    hit = next((i for i, h in enumerate(grid) if touches(h)), None)
    if hit is None:
        return 0.0
    lo, hi = grid[hit], grid[hit - 1]  # touching at lo, not at hi
    while hi - lo > 1e-6:
        mid = (lo + hi) / 2.0
        lo, hi = (mid, hi) if touches(mid) else (lo, mid)
    return hi


def fit_margin(
    instance_or_world_factory: Instance | WorldFactory,
    encounters: int,
    seed: int,
    config: PhysicsConfig | None = None,
    safety: float = MARGIN_SAFETY,
    progress: bool = False,
) -> MarginFit:
    """Measure ``encounters`` two-arm encounters (see module doc) and return the margin fit.

    ``instance_or_world_factory`` is as for :func:`calibrate`; ``progress`` shows a bar.
    """
    from tqdm import tqdm

    if encounters < 1:
        raise ValueError(f"encounters must be >= 1, got {encounters}")
    if not (math.isfinite(safety) and safety >= 1):
        raise ValueError(f"safety must be >= 1, got {safety}")
    if isinstance(instance_or_world_factory, Instance):
        inst = instance_or_world_factory
        world = PhysicsWorld(inst, config)
    else:
        world = instance_or_world_factory()
    rng = np.random.default_rng(seed)
    worst, touching, done = 0.0, 0, 0
    try:
        if world.n_arms < 2:
            raise ValueError("a margin needs at least two arms")
        pts = np.vstack([world.instance.targets, world.instance.homes])
        box_lo, box_hi = pts.min(0), pts.max(0)
        rail_lo, rail_hi = world.robot.rail_range
        z0 = (rail_lo + rail_hi - world.clearance) / 2.0
        with tqdm(
            total=encounters, desc="margin", unit="encounter", disable=not progress, leave=False
        ) as bar:
            attempts = 0
            while done < encounters:
                attempts += 1
                if attempts > 100 * encounters:
                    raise RuntimeError(
                        f"found only {done} reachable encounters in {attempts} tries"
                    )
                low = int(rng.integers(world.n_arms - 1))
                a, b = rng.uniform(box_lo, box_hi), rng.uniform(box_lo, box_hi)
                try:
                    h = _touch_height(world, low, tuple(a[:2]), tuple(b[:2]), z0)
                except ValueError:
                    continue  # a pose out of reach: draw again
                worst = max(worst, h)
                touching += h > 0
                done += 1
                bar.update()
    finally:
        world.close()
    margin = math.ceil(round(safety * worst * 1e4, 6)) / 1e4
    return MarginFit(margin, worst, safety, encounters, touching)
