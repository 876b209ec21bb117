"""Shared test helpers: hypothesis strategies for instances and random legal drivers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import strategies as st

from marl_harvest.problem import Instance, Plan, default_homes

#: Reference instances with their proven optima (a clean clone runs the tests with them).
VECTORS = Path(__file__).resolve().parent / "vectors"
SCENARIOS_DIR = Path(__file__).resolve().parents[1] / "scenarios"
VECTOR_SETS = ["n6_m2", "n8_m2", "n6_m3", "n7_m1"]


@st.composite
def instances(
    draw, max_n: int = 7, max_m: int = 3, allow_margin: bool = True, shape: tuple | None = None
) -> Instance:
    """Small instances whose heights lie on a coarse grid, so exact ties (a target at another
    arm's height, two targets at one height) happen often and the boundaries get tested.
    ``shape``: (m, n), fixed (for batches of instances)."""
    m = draw(st.integers(1, max_m)) if shape is None else shape[0]
    n = draw(st.integers(1, max_n)) if shape is None else shape[1]
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    grid = draw(st.sampled_from([4, 8, 1000]))
    targets = rng.integers(0, grid + 1, size=(n, 3)) / grid
    homes = default_homes(m)
    if draw(st.booleans()):  # some targets exactly at a home (zero-length moves when g = 0)
        k = rng.integers(0, m, size=n)
        pick = rng.random(n) < 0.3
        targets[pick] = homes[k[pick]]
    margin = 0.0
    if allow_margin and m > 1 and draw(st.booleans()):
        margin = draw(st.sampled_from([0.05, 0.1, 0.2]))
    return Instance(
        homes=homes,
        targets=targets,
        velocity=draw(st.sampled_from([0.5, 1.0, 2.0])),
        grasp_time=draw(st.sampled_from([0.0, 0.5, 1.0])),
        margin=margin,
    )


def random_legal(mask: np.ndarray, rng: np.random.Generator) -> int:
    """A uniformly random legal action of a (n + 1,) 0/1 mask."""
    legal = np.flatnonzero(mask)
    assert legal.size > 0, "the agent to act must always have a legal action"
    return int(legal[rng.integers(legal.size)])


def assert_same_plan(a: Plan, b: Plan) -> None:
    """Same picks in the same order; times equal up to rounding (torch may fuse multiply-adds)."""
    assert [[p.target for p in r] for r in a.routes] == [[p.target for p in r] for r in b.routes]
    starts = [[p.start for p in r] for r in a.routes], [[p.start for p in r] for r in b.routes]
    for x, y in zip(*starts, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
    assert a.makespan == pytest.approx(b.makespan, rel=1e-12, abs=1e-12)


class WorkClock:
    """A clock on which time passes only with work, for budget tests without wall time: each
    reading adds ``tick`` seconds, and :meth:`charging` wraps a function so that each call adds
    ``fixed + per_row * rows(args)`` (``rows``: of the call's positional arguments; default 1).
    Under it a budget's logic is deterministic, however loaded the machine."""

    def __init__(self, tick: float = 1e-5) -> None:
        self.now = 0.0
        self.tick = tick
        self.reads = 0

    def __call__(self) -> float:
        self.now += self.tick
        self.reads += 1
        return self.now

    def charging(self, fn, fixed: float, per_row: float = 0.0, rows=None):
        def timed(*args, **kwargs):
            self.now += fixed + per_row * (1 if rows is None else rows(args))
            return fn(*args, **kwargs)

        return timed
