"""Draw what Foxglove's 3D panel shows, from a log read back (not from the recorder's memory).

Left: the /scene message in force at time ``at`` (rails, tree, apples coloured by state,
planned routes) with the arms posed by composing the latest transform of each frame at or
before that instant (/tf holds only the frames that changed, plus a keyframe every second).
Right: every arm's rail carriage height over the episode (from /tf), which shows the
collision rule at work: the curves never cross. matplotlib is imported here only, on first use.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from marl_harvest.atomic import atomic_write
from marl_harvest.logging import topics as tp
from marl_harvest.logging.replay import EpisodeLog, decode, episode_of, read_log


def _rotate(q: tuple[float, float, float, float], v: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    u = np.array([x, y, z])
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def world_positions(transforms: Any) -> dict[str, np.ndarray]:
    """Every frame's origin in ``world``, composed from FrameTransform objects (or a decoded
    FrameTransforms message holding a transform of every frame)."""
    items = getattr(transforms, "transforms", transforms)
    edges = {}
    for t in items:
        tr, r = t.translation, t.rotation
        edges[t.child_frame_id] = (
            t.parent_frame_id,
            np.array([tr.x, tr.y, tr.z]),
            (r.x, r.y, r.z, r.w),
        )
    out: dict[str, tuple[np.ndarray, tuple[float, float, float, float]]] = {
        tp.WORLD: (np.zeros(3), (0.0, 0.0, 0.0, 1.0))
    }

    def pose(name: str) -> tuple[np.ndarray, tuple[float, float, float, float]] | None:
        if name not in out:
            if name not in edges or name in busy:  # a parent never sent, or a loop
                return None
            busy.add(name)
            parent, trans, rot = edges[name]
            above = pose(parent)
            if above is None:
                return None
            ppos, prot = above
            out[name] = (ppos + _rotate(prot, trans), _mul(prot, rot))
        return out[name]

    busy: set[str] = set()
    # A frame whose chain does not reach ``world`` (cut from a damaged log) has no position.
    return {name: p[0] for name in edges if (p := pose(name)) is not None}


def transforms_at(tf_msgs: Iterable[Any], at_ns: int) -> dict[str, Any]:
    """child frame -> its latest FrameTransform at or before ``at_ns``, from /tf LogMessages
    in log-time order (what Foxglove shows without interpolation)."""
    latest: dict[str, Any] = {}
    for msg in tf_msgs:
        if msg.log_time > at_ns:
            break
        for t in decode(msg).transforms:
            latest[t.child_frame_id] = t
    return latest


def frame_tracks(tf_msgs: Iterable[Any]) -> dict[str, tuple[np.ndarray, list[Any]]]:
    """child frame -> (log times in s, its FrameTransforms), from /tf LogMessages."""
    times: dict[str, list[float]] = {}
    values: dict[str, list[Any]] = {}
    for msg in tf_msgs:
        s = (msg.log_time - tp.START_NS) / 1e9
        for t in decode(msg).transforms:
            times.setdefault(t.child_frame_id, []).append(s)
            values.setdefault(t.child_frame_id, []).append(t)
    return {k: (np.array(times[k]), values[k]) for k in times}


class _Bounds:
    """The box the drawn points span (grown as they are drawn)."""

    def __init__(self) -> None:
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def grow(self, p: np.ndarray) -> None:
        self.lo, self.hi = np.minimum(self.lo, p.min(0)), np.maximum(self.hi, p.max(0))


def _draw_world(ax: Any, scene: Any, grow: Any) -> None:
    """The scene's world-frame entities: the tree, routes, apples (arm parts come from /tf)."""
    for e in scene.entities:
        if e.frame_id != tp.WORLD:
            continue  # arm parts: drawn below from /tf
        for c in e.cylinders:
            p, h = c.pose.position, c.size.z
            ax.plot([p.x, p.x], [p.y, p.y], [p.z - h / 2, p.z + h / 2], color="0.4", lw=3)
        for ln in e.lines:
            pts = np.array([[q.x, q.y, q.z] for q in ln.points])
            if len(pts) == 0:
                continue
            col = (ln.color.r, ln.color.g, ln.color.b, ln.color.a)
            if ln.type == ln.LINE_LIST:
                for a, b in zip(pts[0::2], pts[1::2], strict=False):  # as Foxglove: odd one out
                    ax.plot(*np.stack([a, b]).T, color=col, lw=2.5)
            else:
                ax.plot(*pts.T, color=col, lw=1.0, ls="--")
            grow(pts)
        state = {kv.key: kv.value for kv in e.metadata}.get("state", "")
        for s in e.spheres:
            p, c = s.pose.position, s.color
            big = state.startswith("claimed")
            ax.scatter(
                [p.x],
                [p.y],
                [p.z],
                s=150 if big else 60,
                color=[(c.r, c.g, c.b, c.a)],
                edgecolors="k",
                linewidths=1.2 if big else 0.3,
                depthshade=False,
            )
            grow(np.array([[p.x, p.y, p.z]]))


def _draw_carriages(ax2: Any, tf_msgs: list, m: int, colours: dict, t_at: float, ep: Any) -> None:
    """The right panel: every rail carriage's height over time from /tf."""
    tracks = frame_tracks(tf_msgs)
    for k in range(m):
        times, trs = tracks.get(tp.frame(k, "carriage"), (np.zeros(0), []))
        zs = [t.translation.z for t in trs]
        ax2.plot(times, zs, color=colours.get(f"arm_{k}", f"C{k}"), label=tp.arm_name(k))
    ax2.axvline(t_at, color="k", lw=0.8, ls=":")
    ax2.set_xlabel("sim time (s)")
    ax2.set_ylabel("carriage height z (m)")
    ax2.legend(loc="best", fontsize=8)
    meta = ep.meta
    ax2.set_title(
        f"rail carriages from /tf; {meta.get('scenario')}, {meta.get('method')}, "
        f"seed {meta.get('seed')}, {ep.backend}",
        fontsize=9,
    )


def draw_scene(
    log: EpisodeLog | str | os.PathLike, out: str | os.PathLike, at: float | None = None
) -> Path:
    """Write a PNG of the logged scene at sim time ``at`` (default: half the makespan)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = log if isinstance(log, EpisodeLog) else read_log(log)
    ep = episode_of(log)
    tf_msgs = log.on(tp.TF)
    scenes = log.on(tp.SCENE)
    if not tf_msgs or not scenes:
        raise ValueError(f"{log.path}: no /tf or /scene messages to draw")
    end_ns = tf_msgs[-1].log_time
    if at is None:
        at_ns = end_ns // 2
    else:  # after the end: the end (so a huge ``at`` has nanoseconds too)
        at_ns = min(tp.START_NS + round(min(at, (end_ns - tp.START_NS) / 1e9) * 1e9), end_ns)
    before = [s for s in scenes if s.log_time <= at_ns]
    scene = decode(before[-1] if before else scenes[0])
    frames = world_positions(transforms_at(tf_msgs, at_ns).values())

    fig = plt.figure(figsize=(13, 6.5), dpi=110)
    grid = fig.add_gridspec(1, 2, width_ratios=[1.3, 1])
    ax = fig.add_subplot(grid[0], projection="3d")
    bounds = _Bounds()
    _draw_world(ax, scene, bounds.grow)
    m = ep.instance.n_arms if ep.instance is not None else 0
    colours = {}
    for e in scene.entities:
        if e.id.endswith("_upper") and e.cubes:
            c = e.cubes[0].color
            colours[e.id.removesuffix("_upper")] = (c.r, c.g, c.b)
    for k in range(m):
        parts = [tp.frame(k, f) for f in ("base", "carriage", "forearm", tp.GRIPPER)]
        if not all(f in frames for f in parts):
            continue  # no pose of this arm at ``at`` in the log (a damaged one): not drawn
        chain = [frames[f] for f in parts]
        col = colours.get(f"arm_{k}", "C0")
        ax.plot(*np.stack(chain[1:]).T, color=col, lw=4, solid_capstyle="round")
        ax.scatter(*chain[1], color=col, s=50, marker="s")
        ax.scatter(*chain[3], color="k", s=18)
        bounds.grow(np.stack(chain))
    span = np.maximum(bounds.hi - bounds.lo, 1e-3)
    ax.set_box_aspect(tuple(span), zoom=1.15)
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(plt.MaxNLocator(3))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=18, azim=-60)
    t_at = (at_ns - tp.START_NS) / 1e9
    ax.set_title(
        f"/scene and /tf at t = {t_at:.2f} s\nred: waiting, arm colour: claimed, "
        "grey: picked; dashed: planned routes",
        fontsize=9,
    )

    _draw_carriages(fig.add_subplot(grid[1]), tf_msgs, m, colours, t_at, ep)
    fig.tight_layout()
    out = Path(out)
    fmt = out.suffix.lstrip(".").lower() or "png"  # the format the name asks for, as before

    def save(f: Any) -> None:
        fig.savefig(f, format=fmt, bbox_inches="tight")

    try:  # a temp file, then a rename: never through a link, never over the log it draws
        atomic_write(out, save, binary=True, inputs=[log.path])
    finally:
        plt.close(fig)
    return out
