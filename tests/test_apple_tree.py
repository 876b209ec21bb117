"""AppleTreeGenerator: draws in their intervals, skeleton geometry, apples, seeding, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_harvest.generators import AppleTreeGenerator, TargetSample

GEN = AppleTreeGenerator()
N = 30
TOL = 1e-9
seeds = st.integers(0, 2**32 - 1)


def _sample(seed: int, gen: AppleTreeGenerator = GEN, n: int = N) -> TargetSample:
    return gen.sample(np.random.default_rng(seed), n)


def _inside(x: np.ndarray, lo: float, hi: float) -> bool:
    return bool(np.all((x >= lo) & (x <= hi)))


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_params_inside_intervals(seed: int) -> None:
    p = _sample(seed).params
    assert p["trunk_length"].shape == (4,) and p["trunk_tilt_deg"].shape == (4,)
    assert _inside(p["trunk_length"], 0.456, 0.614)
    assert _inside(p["trunk_tilt_deg"], -7.576, 7.576)
    for key in ("branch_height", "branch_heading_deg", "branch_n_segments"):
        assert p[key].shape == (11,)
    h = p["branch_height"]
    assert _inside(h, 0.45, 1.5)
    gaps = np.abs(h[:, None] - h[None, :])[~np.eye(11, dtype=bool)]
    assert np.all(gaps >= 0.01)
    assert _inside(p["branch_heading_deg"], 0.0, 360.0)
    n_seg = p["branch_n_segments"]
    assert np.issubdtype(n_seg.dtype, np.integer) and _inside(n_seg, 2, 4)
    used = np.arange(4)[None, :] < n_seg[:, None]
    for key, table in (
        ("segment_length", GEN.segment_length),
        ("rotation_x_deg", GEN.rotation_x_deg),
        ("rotation_z_deg", GEN.rotation_z_deg),
    ):
        v = p[key]
        assert v.shape == (11, 4)
        assert np.all(np.isnan(v[~used])) and not np.any(np.isnan(v[used]))
        for i, (lo, hi) in enumerate(table):
            assert _inside(v[used[:, i], i], lo, hi), (key, i)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_skeleton_geometry(seed: int) -> None:
    s = _sample(seed)
    p, sk, sb = s.params, s.skeleton, s.segment_branch
    n_seg = p["branch_n_segments"]
    assert sk.shape == (4 + n_seg.sum(), 2, 3) and sk.dtype == np.float64
    assert sb.shape == (len(sk),)
    assert np.array_equal(sb, np.concatenate([np.full(4, -1), np.repeat(np.arange(11), n_seg)]))
    lengths = np.linalg.norm(sk[:, 1] - sk[:, 0], axis=1)
    # Trunk: from the origin, chained, drawn lengths, tilted only about y (no x component).
    trunk = sk[:4]
    np.testing.assert_allclose(trunk[0, 0], 0.0, atol=TOL)
    np.testing.assert_allclose(trunk[1:, 0], trunk[:-1, 1], atol=TOL)
    np.testing.assert_allclose(lengths[:4], p["trunk_length"], atol=TOL)
    np.testing.assert_allclose(trunk[:, :, 1], 0.0, atol=TOL)
    assert np.all(trunk[:, 1, 2] > trunk[:, 0, 2])
    for b in range(11):
        seg = sk[sb == b]
        start = seg[0, 0]
        # Starts on the trunk at the drawn height: on one of the trunk segments.
        assert abs(start[2] - p["branch_height"][b]) <= TOL
        k = np.nonzero((trunk[:, 0, 2] <= start[2]) & (start[2] <= trunk[:, 1, 2]))[0][0]
        a, e = trunk[k]
        frac = (start[2] - a[2]) / (e[2] - a[2])
        np.testing.assert_allclose(start, a + frac * (e - a), atol=TOL)
        np.testing.assert_allclose(seg[1:, 0], seg[:-1, 1], atol=TOL)
        np.testing.assert_allclose(lengths[sb == b], p["segment_length"][b, : n_seg[b]], atol=TOL)


@given(seeds)
@settings(max_examples=30, deadline=None)
def test_apples(seed: int) -> None:
    s = _sample(seed)
    t = s.targets
    assert t.shape == (N, 3) and t.dtype == np.float64
    assert _inside(t[:, 2], 0.3, 1.75)
    d = np.linalg.norm(t[:, None] - t[None, :], axis=-1)[~np.eye(N, dtype=bool)]
    assert np.all(d >= 2 * GEN.apple_radius)
    # Each apple hangs one radius below its drawn point on the skeleton.
    seg = s.skeleton[s.params["apple_segment"]]
    u = s.params["apple_position"][:, None]
    expected = seg[:, 0] + u * (seg[:, 1] - seg[:, 0]) - [0.0, 0.0, GEN.apple_radius]
    np.testing.assert_allclose(t, expected, atol=TOL)


@given(seeds)
@settings(max_examples=10, deadline=None)
def test_reproducible(seed: int) -> None:
    a, b = _sample(seed), _sample(seed)
    for x, y in [(a.targets, b.targets), (a.skeleton, b.skeleton)]:
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.segment_branch, b.segment_branch)
    assert a.params.keys() == b.params.keys()
    for key in a.params:
        np.testing.assert_array_equal(a.params[key], b.params[key])
    assert not np.array_equal(a.targets, _sample(seed + 1).targets)


def test_offset_shifts_everything() -> None:
    off = (1.0, -2.0, 0.5)
    a, b = _sample(7), _sample(7, AppleTreeGenerator(offset=off))
    np.testing.assert_allclose(b.targets, a.targets + off, atol=TOL)
    np.testing.assert_allclose(b.skeleton, a.skeleton + off, atol=TOL)
    np.testing.assert_array_equal(b.segment_branch, a.segment_branch)


def test_other_n_and_zero_apples() -> None:
    assert _sample(3, n=5).targets.shape == (5, 3)
    assert _sample(3, n=0).targets.shape == (0, 3)
    with pytest.raises(ValueError, match="n must be"):
        _sample(3, n=-1)


def test_impossible_raises_runtime_error() -> None:
    with pytest.raises(RuntimeError, match="apples"):
        _sample(0, AppleTreeGenerator(apple_radius=0.3), n=30)
    with pytest.raises(RuntimeError, match="branches"):
        _sample(0, AppleTreeGenerator(branch_start_height=(0.5, 0.6), min_branch_distance=0.05))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"trunk_length": (0.6, 0.5)}, "trunk_length"),
        ({"trunk_tilt_deg": (5.0, -5.0)}, "trunk_tilt_deg"),
        ({"n_trunk_segments": 0}, "n_trunk_segments"),
        ({"n_branches": -1}, "n_branches"),
        ({"branch_start_height": (1.5, 0.45)}, "branch_start_height"),
        ({"min_branch_distance": -0.1}, "min_branch_distance"),
        ({"branch_segments": (4, 2)}, "branch_segments"),
        ({"branch_segments": (2, 5)}, "segment_length"),
        ({"segment_length": ((0.2, 0.1), (0, 0.28), (0.08, 0.23), (0.13, 0.14))}, "segment_length"),
        ({"rotation_x_deg": ((100, 54), (36, 98), (19, 40), (24, 24))}, "rotation_x_deg"),
        ({"rotation_z_deg": ((12, 27), (20, 0.6), (0.6, 31), (35, 35))}, "rotation_z_deg"),
        ({"apple_height": (1.75, 0.3)}, "apple_height"),
        ({"apple_radius": -0.01}, "apple_radius"),
        ({"offset": (0.0, 0.0)}, "offset"),
    ],
)
def test_bad_fields_raise(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        AppleTreeGenerator(**kwargs)
