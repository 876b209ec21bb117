"""The thesis's hand-made tall-spindle apple-tree generator (section 6.3, Tables 1 and 2).

The thesis had one measured prototype tree (Bloch, Degani and Bechar), too little data to fit a
distribution, so it varies the prototype with uniform noise: a trunk of tilted segments, branches
of 2-4 segments that arc downwards, and apples hung on random points of that skeleton. Every
interval below is the min/max seen on the prototype. The thesis does not say how the per-segment
"rotations about x and z" compose, so these are our explicit choices:

* Trunk segment ``k`` points straight up tilted about the y-axis by its own angle (not cumulative):
  direction ``(sin a, 0, cos a)``.
* Each branch gets a base heading ``U(0, 360)`` degrees (not in the thesis tables: prototype
  branches grow in all directions). Segment ``i`` has inclination from vertical-up
  ``theta_i = min(180, sum of x-rotations 1..i)`` and azimuth ``phi_i = heading + sum of
  z-rotations 1..i``; direction ``(sin th cos ph, sin th sin ph, cos th)``. So branches leave about
  horizontally and arc down.
* Branch start heights are drawn one after another, each redrawn until it is ``min_distance``
  from all earlier ones; a branch starts on the trunk polyline at that height.
* An apple centre hangs ``apple_radius`` below a point uniform along the whole skeleton (segment
  chosen with probability proportional to length); candidates whose centre is outside
  ``apple_height`` or closer than ``2 * apple_radius`` to an accepted apple are rejected.

Constraints apply in the tree's own frame; ``offset`` is added to every output point afterwards.
All randomness comes from the ``rng`` passed to :meth:`AppleTreeGenerator.sample`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marl_harvest.generators.base import GenerationError, TargetSample

Interval = tuple[float, float]


def _check_interval(name: str, iv: Interval, lo_min: float | None = None) -> None:
    if len(iv) != 2 or not iv[0] <= iv[1]:
        raise ValueError(f"{name} must be an interval (low, high) with low <= high, got {iv}")
    if lo_min is not None and iv[0] < lo_min:
        raise ValueError(f"{name} low must be >= {lo_min}, got {iv}")


@dataclass(frozen=True)
class AppleTreeGenerator:
    n_apples: int = 30  # the thesis's count; sample() uses its own ``n`` argument
    n_trunk_segments: int = 4
    trunk_length: Interval = (0.456, 0.614)
    trunk_tilt_deg: Interval = (-7.576, 7.576)
    n_branches: int = 11
    branch_start_height: Interval = (0.45, 1.5)
    min_branch_distance: float = 0.01
    branch_segments: tuple[int, int] = (2, 4)
    segment_length: tuple[Interval, ...] = ((0.05, 0.19), (0.0, 0.28), (0.08, 0.23), (0.13, 0.14))
    rotation_x_deg: tuple[Interval, ...] = ((54, 100), (36, 98), (19, 40), (24, 24))
    rotation_z_deg: tuple[Interval, ...] = ((12, 27), (0.6, 20), (0.6, 31), (35, 35))
    apple_height: Interval = (0.3, 1.75)
    apple_radius: float = 0.04
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.n_trunk_segments < 1:
            raise ValueError(f"n_trunk_segments must be >= 1, got {self.n_trunk_segments}")
        if self.n_branches < 0:
            raise ValueError(f"n_branches must be >= 0, got {self.n_branches}")
        if self.min_branch_distance < 0:
            raise ValueError(f"min_branch_distance must be >= 0, got {self.min_branch_distance}")
        if self.apple_radius < 0:
            raise ValueError(f"apple_radius must be >= 0, got {self.apple_radius}")
        if len(self.offset) != 3:
            raise ValueError(f"offset must have 3 coordinates, got {self.offset}")
        _check_interval("trunk_length", self.trunk_length, 0.0)
        if self.trunk_length[0] <= 0:
            raise ValueError(f"trunk_length low must be > 0, got {self.trunk_length}")
        _check_interval("trunk_tilt_deg", self.trunk_tilt_deg)
        if max(abs(t) for t in self.trunk_tilt_deg) >= 90:
            raise ValueError(f"trunk_tilt_deg must lie inside (-90, 90), got {self.trunk_tilt_deg}")
        _check_interval("branch_start_height", self.branch_start_height, 0.0)
        _check_interval("apple_height", self.apple_height)
        _check_interval("branch_segments", self.branch_segments, 1)
        for name in ("segment_length", "rotation_x_deg", "rotation_z_deg"):
            table = getattr(self, name)
            if len(table) < self.branch_segments[1]:
                raise ValueError(
                    f"{name} needs {self.branch_segments[1]} intervals, has {len(table)}"
                )
            for i, iv in enumerate(table):
                _check_interval(f"{name}[{i}]", iv, 0.0 if name == "segment_length" else None)
        # The shortest, most tilted trunk must still reach every branch start height.
        lowest_top = self.n_trunk_segments * self.trunk_length[0]
        lowest_top *= np.cos(np.radians(max(abs(t) for t in self.trunk_tilt_deg)))
        if self.n_branches > 0 and self.branch_start_height[1] > lowest_top:
            raise ValueError(
                f"branch_start_height {self.branch_start_height} exceeds the "
                f"shortest possible trunk ({lowest_top:.3f} m)"
            )

    def sample(self, rng: np.random.Generator, n: int) -> TargetSample:
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        # Trunk: independent tilts about y, segments chained from the origin.
        nt, nb, m = self.n_trunk_segments, self.n_branches, self.branch_segments[1]
        t_len = rng.uniform(*self.trunk_length, size=nt)
        tilt = rng.uniform(*self.trunk_tilt_deg, size=nt)
        a = np.radians(tilt)
        t_dir = np.stack([np.sin(a), np.zeros(nt), np.cos(a)], axis=1)
        t_pts = np.vstack([np.zeros((1, 3)), np.cumsum(t_len[:, None] * t_dir, axis=0)])
        # Branch start heights, each at least min_branch_distance from the earlier ones.
        heights = self._branch_heights(rng)
        k = np.clip(np.searchsorted(t_pts[:, 2], heights, side="right") - 1, 0, nt - 1)
        frac = (heights - t_pts[k, 2]) / (t_pts[k + 1, 2] - t_pts[k, 2])
        starts = t_pts[k] + frac[:, None] * (t_pts[k + 1] - t_pts[k])
        # Branches: per-segment draws (drawn for all m slots, unused slots NaN'd afterwards).
        heading = rng.uniform(0.0, 360.0, size=nb)
        n_seg = rng.integers(self.branch_segments[0], m + 1, size=nb)
        used = np.arange(m)[None, :] < n_seg[:, None]

        def draw(table: tuple[Interval, ...]) -> np.ndarray:
            lo, hi = np.asarray(table[:m], dtype=float).T
            return np.where(used, rng.uniform(lo, hi, size=(nb, m)), np.nan)

        s_len, rot_x = draw(self.segment_length), draw(self.rotation_x_deg)
        rot_z = draw(self.rotation_z_deg)
        theta = np.radians(np.minimum(np.cumsum(np.nan_to_num(rot_x), axis=1), 180.0))
        phi = np.radians(heading[:, None] + np.cumsum(np.nan_to_num(rot_z), axis=1))
        b_dir = np.stack(
            [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1
        )
        b_pts = starts[:, None] + np.cumsum(np.nan_to_num(s_len)[..., None] * b_dir, axis=1)
        b_pts = np.concatenate([starts[:, None], b_pts], axis=1)  # (nb, m + 1, 3)
        b_seg = np.stack([b_pts[:, :-1], b_pts[:, 1:]], axis=2)[used]  # branch order, then segment
        skeleton = np.concatenate([np.stack([t_pts[:-1], t_pts[1:]], axis=1), b_seg])
        seg_branch = np.concatenate([np.full(nt, -1), np.nonzero(used)[0]])
        targets, a_seg, a_pos = self._apples(rng, n, skeleton)
        off = np.asarray(self.offset, dtype=float)
        params = {
            "trunk_length": t_len, "trunk_tilt_deg": tilt, "branch_height": heights,
            "branch_heading_deg": heading, "branch_n_segments": n_seg, "segment_length": s_len,
            "rotation_x_deg": rot_x, "rotation_z_deg": rot_z,
            "apple_segment": a_seg, "apple_position": a_pos,
        }  # fmt: skip
        return TargetSample(targets + off, skeleton + off, seg_branch, params)

    def _branch_heights(self, rng: np.random.Generator) -> np.ndarray:
        lo, hi = self.branch_start_height
        d, nb = self.min_branch_distance, self.n_branches
        heights: list[float] = []
        for _ in range(1000 * nb):
            if len(heights) == nb:
                break
            h = float(rng.uniform(lo, hi))
            if all(abs(h - g) >= d for g in heights):
                heights.append(h)
        if len(heights) < nb:
            raise GenerationError(
                f"placed only {len(heights)} of {nb} branches {d} m apart "
                f"within branch_start_height {self.branch_start_height}"
            )
        return np.asarray(heights, dtype=float)

    def _apples(
        self, rng: np.random.Generator, n: int, skeleton: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        seg_len = np.linalg.norm(skeleton[:, 1] - skeleton[:, 0], axis=1)
        p = seg_len / max(seg_len.sum(), 1e-300)
        r, (z_lo, z_hi) = self.apple_radius, self.apple_height
        fit = _most_apples(skeleton, r, z_lo, z_hi)
        if n > fit:  # the search below could only fail, after 10000 n attempts
            raise GenerationError(
                f"cannot place {n} apples on this tree: at most {fit} apples of radius {r} m fit "
                f"{2 * r} m apart with centres in apple_height {self.apple_height}"
            )
        centres, segs, pos = np.empty((n, 3)), np.empty(n, dtype=int), np.empty(n)
        placed, tried, budget, batch = 0, 0, 10000 * n, max(64, 4 * n)
        while placed < n and tried < budget:
            seg = rng.choice(len(skeleton), size=batch, p=p)
            t = rng.uniform(size=batch)
            cand = skeleton[seg, 0] + t[:, None] * (skeleton[seg, 1] - skeleton[seg, 0])
            cand[:, 2] -= r
            for c, s, u in zip(cand, seg, t, strict=True):
                if placed == n or tried == budget:
                    break
                tried += 1
                if not z_lo <= c[2] <= z_hi:
                    continue
                if placed and np.min(np.linalg.norm(centres[:placed] - c, axis=1)) < 2 * r:
                    continue
                centres[placed], segs[placed], pos[placed] = c, s, u
                placed += 1
        if placed < n:
            raise GenerationError(
                f"placed only {placed} of {n} apples in {budget} attempts (apple_radius "
                f"{r} m is too large for {n} apples on this tree)"
            )
        return centres, segs, pos


def _most_apples(skeleton: np.ndarray, r: float, z_lo: float, z_hi: float) -> int | float:
    """An upper bound on how many apple centres fit: pairwise >= 2r apart, in the box of the
    skeleton lowered by r and clipped to the height band. Cubes of diagonal just under 2r hold
    at most one centre each, so the bound never refuses a tree on which the apples fit."""
    lo, hi = skeleton.reshape(-1, 3).min(0), skeleton.reshape(-1, 3).max(0)
    lo[2], hi[2] = max(lo[2] - r, z_lo), min(hi[2] - r, z_hi)
    if hi[2] < lo[2]:
        return 0
    if r <= 0:
        return math.inf
    side = 2 * r / math.sqrt(3) * (1 - 1e-9)
    with np.errstate(over="ignore"):
        count = float(np.prod(np.floor((hi - lo) / side) + 1))
    return int(count) if count < 2**62 else math.inf
