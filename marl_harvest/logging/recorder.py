"""Write one episode as an MCAP file that replays in Foxglove.

:class:`Recorder` streams: an episode driver calls ``decide(arm, action, time)`` for every
decision (action ``n`` = WAIT) in time order, then ``finish()``. Everything before the
latest decision's instant is final by then (SPEC section 4: decisions come in time order and
an action is fixed when it starts), so the recorder writes it at once: the 30 Hz /tf and
status ticks, the grasp and pick events, and a /scene update whenever an apple changes state.
The file is written in place, chunk by chunk (a killed run keeps every finished chunk), and
closed in ``finally``/``__exit__``/at interpreter exit: an episode that raises still leaves a
readable file, whose /episode topic then ends with status ``aborted`` instead of ``complete``.

Drivers: :func:`record_episode` (a decision log, e.g. ``HarvestSim.decisions(b)``),
:func:`record_plan` (a SPEC plan: re-simulated to recover its waits), :func:`record_env_episode`
(a finished PettingZoo episode) and :class:`RecordEpisode` (a PettingZoo AEC wrapper that
records every step and finishes the file when the episode ends).
"""

from __future__ import annotations

import heapq
import json
import math
import os
import weakref
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from pettingzoo.utils.wrappers import BaseWrapper

from marl_harvest.logging import kinematics as kin
from marl_harvest.logging import topics as tp
from marl_harvest.problem import HarvestError, Instance, Plan
from marl_harvest.sim import HarvestSim, follow_plans

#: Target uncompressed chunk size. A 2-arm episode logs ~50 KiB per simulated second, so a
#: killed run loses at most ~5 s of it; the tree episode's file is 116 KiB with 256 KiB chunks,
#: 151 KiB with 64 KiB and 107 KiB with one 1 MiB chunk (each chunk is compressed alone).
CHUNK_SIZE = 256 * 1024
#: Zone, time and makespan checks use the validator's tolerance.
_TOL = 1e-9

ARM_COLOURS = (
    (0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.09, 0.75, 0.81),
)  # fmt: skip
WAITING_COLOUR = (0.85, 0.12, 0.10, 1.0)
PICKED_COLOUR = (0.55, 0.55, 0.55, 0.35)
APPLE_SIZE = 0.07  # m, sphere diameter
RAIL_DIAMETER = 0.03  # m


def arm_colour(arm: int, alpha: float = 1.0) -> tuple[float, float, float, float]:
    return (*ARM_COLOURS[arm % len(ARM_COLOURS)], alpha)


def _ns(t: float) -> int:
    return tp.START_NS + round(t * 1e9)


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _colour(c: Sequence[float]) -> fm.Color:
    return fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(w=1.0))


def _point(p: Sequence[float]) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _json_channel(topic: str, schema: dict[str, Any], ctx: foxglove.Context) -> foxglove.Channel:
    s = foxglove.Schema(name=schema["title"], encoding="jsonschema", data=tp.schema_bytes(schema))
    return foxglove.Channel(topic, schema=s, message_encoding="json", context=ctx)


def _dumps(d: dict[str, Any]) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode()


@dataclass
class _Action:
    target: int
    start: float
    arrive: float  # the gripper reaches the target; the grasp begins
    end: float
    p: np.ndarray
    q: np.ndarray

    @property
    def zone(self) -> tuple[float, float]:
        return min(self.p[2], self.q[2]), max(self.p[2], self.q[2])


class _Arm:
    """What the recorder tracks of one arm: its last action and its state as emitted so far."""

    def __init__(self, k: int, home: np.ndarray) -> None:
        self.k = k
        self.name = tp.arm_name(k)
        self.home = home
        self.rest = home  # where the arm stands when not moving
        self.action: _Action | None = None
        self.state = "idle"
        self.picks = 0
        self.waits = 0
        self.route: list[int] = []  # targets started, in order
        self.frames = [tp.frame(k, f) for f in tp.FRAMES]

    def gripper(self, t: float) -> np.ndarray:
        a = self.action
        if a is None or t < a.start:
            return self.rest
        if t < a.arrive:
            return a.p + (a.q - a.p) * ((t - a.start) / (a.arrive - a.start))
        return a.q

    def zone(self) -> tuple[float, float]:
        if self.state in ("moving", "grasping") and self.action is not None:
            return self.action.zone
        z = float(self.rest[2])
        return z, z


class Recorder:
    """One episode streamed to ``path`` (see the module docstring). Use as a context manager."""

    def __init__(
        self,
        path: str | os.PathLike,
        instance: Instance,
        *,
        method: str = "",
        seed: int | None = None,
        scenario: str = "",
        plan: Plan | None = None,
        plan_path: str | os.PathLike | None = None,
        rate_hz: float = tp.RATE_HZ,
        chunk_size: int = CHUNK_SIZE,
    ) -> None:
        self.path = Path(path)
        self.instance = instance
        self.meta = {
            "scenario": scenario,
            "method": method,
            "seed": None if seed is None else int(seed),
            "n": instance.n_targets,
            "m": instance.n_arms,
            "plan_path": None if plan_path is None else str(plan_path),
        }
        self.rate_hz = float(rate_hz)
        self.links = kin.link_lengths(instance)
        self.closed = False
        self.finished = False
        self.makespan: float | None = None
        self._n = instance.n_targets
        self._arms = [_Arm(k, instance.homes[k]) for k in range(instance.n_arms)]
        self._planned = None if plan is None else [[p.target for p in r] for r in plan.routes]
        self._apple_arm = [-1] * self._n  # -1 waiting, k claimed by arm k
        self._picked = [False] * self._n
        self._heap: list[tuple[float, int, str, int]] = []  # (time, seq, kind, arm)
        self._seq = 0
        self._tick = 0  # index of the next /tf tick
        self._last_tick_t = -math.inf
        self._now = 0.0  # time of the latest decision
        self._written_t = 0.0  # time of the latest message written
        self._scene_dirty_t: float | None = None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        ctx = self._ctx = foxglove.Context()
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=chunk_size, compression_threads=0
        )
        try:
            self._writer = foxglove.open_mcap(
                self.path, allow_overwrite=True, context=ctx, writer_options=options
            )
        except Exception as e:  # the SDK's errors are plain exceptions
            raise HarvestError(f"{self.path}: cannot open for writing ({e})") from None
        try:
            self._tf = fch.FrameTransformsChannel(tp.TF, context=ctx)
            self._scene = fch.SceneUpdateChannel(tp.SCENE, context=ctx)
            self._events = fch.LogChannel(tp.EVENTS, context=ctx)
            self._episode = _json_channel(tp.EPISODE, tp.EPISODE_SCHEMA, ctx)
            self._instance = _json_channel(tp.INSTANCE, tp.INSTANCE_SCHEMA, ctx)
            self._status = [
                _json_channel(tp.status_topic(k), tp.ARM_STATUS_SCHEMA, ctx)
                for k in range(instance.n_arms)
            ]
            self._static = self._static_entities()
            self._begin()
        except BaseException:
            self._writer.close()
            self.closed = True
            raise

    # ------------------------------------------------------------------ public API

    def decide(self, arm: int, action: int, time: float) -> None:
        """Record one decision: ``arm`` starts towards target ``action`` at ``time``, or WAITs."""
        if self.closed or self.finished:
            raise HarvestError(f"{self.path}: the recording is already closed")
        t = float(time)
        n = self._n
        if not 0 <= arm < len(self._arms):
            raise HarvestError(
                f"decision at t={t:.9g}: arm {arm} is not in 0..{len(self._arms) - 1}"
            )
        if not 0 <= action <= n:
            raise HarvestError(f"decision at t={t:.9g}: arm {arm}: action {action} not in 0..{n}")
        if not (math.isfinite(t) and t >= self._now - _TOL * max(1.0, abs(t))):
            raise HarvestError(
                f"decision of arm {arm} at t={t!r} is earlier than the previous one "
                f"(t={self._now!r}): decisions must come in time order"
            )
        a = self._arms[arm]
        if a.action is not None and t < a.action.end - _TOL * max(1.0, a.action.end):
            raise HarvestError(
                f"decision at t={t:.9g}: arm {arm} is busy until t={a.action.end:.9g}"
            )
        if action < n and (self._apple_arm[action] >= 0 or self._picked[action]):
            raise HarvestError(f"decision at t={t:.9g}: arm {arm}: target {action} was taken")
        self._advance(t, ticks_at_t=False)
        self._now = max(self._now, t)
        self._log(
            t,
            a.name,
            tp.format_event("decide", target=action if action < n else "WAIT", t=t),
            fm.LogLevel.Debug,
        )
        if action == n:
            a.state = "waiting"
            a.waits += 1
            self._log(t, a.name, tp.format_event("wait", t=t))
        else:
            self._start_action(a, action, t)
        self._send_status(a, t)
        self._advance(t, ticks_at_t=False)  # a zero-duration action ends at once

    def finish(self, makespan: float | None = None, truncated: bool = False) -> Path:
        """Write the rest of the episode (until the last action ends), the summary, and close."""
        if self.closed or self.finished:
            raise HarvestError(f"{self.path}: the recording is already closed")
        ends = [a.action.end for a in self._arms if a.action is not None]
        end = max(ends, default=self._now)
        if makespan is not None and abs(makespan - end) > _TOL * max(1.0, end):
            raise HarvestError(
                f"makespan {makespan!r} disagrees with the recorded actions, which end at {end!r}"
            )
        for a in self._arms:  # nobody decides any more: waiting arms stand idle
            if a.state == "waiting":
                a.state = "idle"
                self._send_status(a, self._now)
        self._advance(end, ticks_at_t=True)
        if self._last_tick_t < end:
            self._emit_tick(end)
        self._flush_scene(math.inf)
        for a in self._arms:
            self._send_status(a, end)
        self._log(end, "episode", tp.format_event("episode_done", makespan=end))
        self.makespan = end
        self._send_episode(end, "complete", makespan=end, truncated=bool(truncated))
        self.finished = True
        self.close()
        return self.path

    def close(self, error: BaseException | str | None = None) -> None:
        """Close the file; an unfinished episode is marked ``aborted`` (with ``error``)."""
        if self.closed:
            return
        self.closed = True
        try:
            if not self.finished:
                t = self._written_t
                self._flush_scene(math.inf)
                text = "closed before the episode finished" if error is None else repr(error)
                self._log(
                    t,
                    "episode",
                    tp.format_event("episode_aborted", t=t, error=text),
                    fm.LogLevel.Error,
                )
                self._send_episode(t, "aborted", error=text)
        finally:
            self._writer.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        self.close(exc)

    # ------------------------------------------------------------------ timeline

    def _start_action(self, a: _Arm, j: int, t: float) -> None:
        inst = self.instance
        p, q = a.rest, inst.targets[j]
        move = float(np.linalg.norm(q - p)) / inst.velocity
        act = _Action(j, t, t + move, t + move + inst.grasp_time, p, q)
        a.action, a.state = act, "moving"
        a.route.append(j)
        self._push(act.arrive, "arrive", a.k)
        self._push(act.end, "done", a.k)
        self._set_apple(j, a.k, t)
        self._log(
            t, a.name, tp.format_event("pick_start", target=j, t=t, arrive=act.arrive, end=act.end)
        )

    def _push(self, t: float, kind: str, arm: int) -> None:
        heapq.heappush(self._heap, (t, self._seq, kind, arm))
        self._seq += 1

    def _advance(self, t: float, ticks_at_t: bool) -> None:
        """Emit every event at or before ``t`` and every tick before ``t`` (or at it).

        Events within the validator's tolerance after ``t`` count as at ``t``: the simulator
        lets an arm decide at an instant its action ends up to rounding (``TIE_RTOL``).
        """
        heap = self._heap
        until = t + _TOL * max(1.0, abs(t))
        while True:
            te = heap[0][0] if heap else math.inf
            tt = self._tick / self.rate_hz
            tick_due = tt < t or (ticks_at_t and tt <= t)
            if te <= until and (te <= tt or not tick_due):
                _, _, kind, k = heapq.heappop(heap)
                self._apply(kind, self._arms[k], te)
            elif tick_due:
                self._emit_tick(tt)
                self._tick += 1
            else:
                return

    def _apply(self, kind: str, a: _Arm, t: float) -> None:
        act = a.action
        assert act is not None
        if kind == "arrive":
            a.state = "grasping"
            self._log(t, a.name, tp.format_event("grasp_start", target=act.target, t=t))
        else:
            a.state, a.rest = "idle", act.q
            a.picks += 1
            self._set_apple(act.target, -1, t, picked=True)
            self._log(t, a.name, tp.format_event("pick_done", target=act.target, t=t))
        self._send_status(a, t)

    # ------------------------------------------------------------------ messages

    def _write_time(self, t: float) -> None:
        self._flush_scene(t)
        self._written_t = max(self._written_t, t)

    def _log(self, t: float, name: str, text: str, level: Any = fm.LogLevel.Info) -> None:
        self._write_time(t)
        ns = _ns(t)
        self._events.log(
            fm.Log(timestamp=_stamp(ns), level=level, message=text, name=name), log_time=ns
        )

    def _send_status(self, a: _Arm, t: float) -> None:
        self._write_time(t)
        lo, hi = a.zone()
        act = a.action
        target = act.target if act is not None and a.state in ("moving", "grasping") else "null"
        end = act.end if act is not None else 0.0
        # Formatted by hand (floats as reprs: exact, valid JSON): 3x faster than json.dumps, and
        # status messages are most of what a log holds.
        text = (
            f'{{"arm":"{a.name}","clock":{float(t)!r},"state":"{a.state}","target":{target},'
            f'"zone_lo":{float(lo)!r},"zone_hi":{float(hi)!r},"picks":{a.picks},'
            f'"busy_until":{float(end)!r}}}'
        )
        self._status[a.k].log(text.encode(), log_time=_ns(t))

    def _send_episode(self, t: float, status: str, **extra: Any) -> None:
        d: dict[str, Any] = {"status": status, **self.meta, "makespan": None}
        d["picks"] = [a.picks for a in self._arms]
        d["waits"] = [a.waits for a in self._arms]
        d["truncated"] = False
        d["error"] = None
        d.update(extra)
        self._write_time(t)
        self._episode.log(_dumps(d), log_time=_ns(t))

    def _begin(self) -> None:
        inst = self.instance
        d = inst.to_json()
        d["links"] = list(self.links)
        self._instance.log(_dumps(d), log_time=_ns(0.0))
        self._send_episode(0.0, "running")
        meta = self.meta
        self._log(
            0.0,
            "episode",
            tp.format_event(
                "episode_start",
                scenario=meta["scenario"] or "-",
                method=meta["method"] or "-",
                seed=meta["seed"],
                n=meta["n"],
                m=meta["m"],
            ),
        )
        self._publish_scene(0.0)
        for a in self._arms:
            self._send_status(a, 0.0)

    def _emit_tick(self, t: float) -> None:
        """/tf (5 frames per arm) and every arm's status at time ``t``."""
        self._write_time(t)
        ns = _ns(t)
        ts = _stamp(ns)
        l1, l2 = self.links
        tr = []
        V, Q, FT = fm.Vector3, fm.Quaternion, fm.FrameTransform
        ident = Q(w=1.0)
        for a in self._arms:
            hx, hy = float(a.home[0]), float(a.home[1])
            g = a.gripper(t)
            sh, el = kin.scara_ik(float(g[0]) - hx, float(g[1]) - hy, l1, l2)
            names = a.frames
            tr += [
                FT(timestamp=ts, parent_frame_id=tp.WORLD, child_frame_id=names[0],
                   translation=V(x=hx, y=hy, z=0.0), rotation=ident),
                FT(timestamp=ts, parent_frame_id=names[0], child_frame_id=names[1],
                   translation=V(z=float(g[2])), rotation=ident),
                FT(timestamp=ts, parent_frame_id=names[1], child_frame_id=names[2],
                   translation=V(), rotation=Q(z=math.sin(sh / 2), w=math.cos(sh / 2))),
                FT(timestamp=ts, parent_frame_id=names[2], child_frame_id=names[3],
                   translation=V(x=l1), rotation=Q(z=math.sin(el / 2), w=math.cos(el / 2))),
                FT(timestamp=ts, parent_frame_id=names[3], child_frame_id=names[4],
                   translation=V(x=l2),
                   rotation=Q(z=-math.sin((sh + el) / 2), w=math.cos((sh + el) / 2))),
            ]  # fmt: skip
        self._tf.log(fm.FrameTransforms(transforms=tr), log_time=ns)
        self._last_tick_t = t
        for a in self._arms:
            self._send_status(a, t)

    # ------------------------------------------------------------------ scene

    def _set_apple(self, j: int, arm: int, t: float, picked: bool = False) -> None:
        self._flush_scene(t)  # changes at an earlier instant go out first
        self._apple_arm[j] = arm
        self._picked[j] = picked
        self._scene_dirty_t = t

    def _flush_scene(self, before: float) -> None:
        """Publish the pending scene change if the next message is at a later instant."""
        t = self._scene_dirty_t
        if t is not None and before > t:
            self._scene_dirty_t = None
            self._publish_scene(t)

    def _static_entities(self) -> list[tuple[str, str, dict[str, Any]]]:
        """(id, frame, primitives) of what never changes: rails, tree, arm links, gripper."""
        inst = self.instance
        out: list[tuple[str, str, dict[str, Any]]] = []
        top = float(max(inst.targets[:, 2].max(), inst.homes[:, 2].max())) + 0.2
        l1, l2 = self.links
        grey = _colour((0.4, 0.4, 0.45, 1.0))
        for k, home in enumerate(inst.homes):
            c = _colour(arm_colour(k))
            rail = fm.CylinderPrimitive(
                pose=_pose(float(home[0]), float(home[1]), top / 2),
                size=fm.Vector3(x=RAIL_DIAMETER, y=RAIL_DIAMETER, z=top),
                bottom_scale=1.0,
                top_scale=1.0,
                color=grey,
            )
            out.append((f"rail_{k}", tp.WORLD, {"cylinders": [rail]}))
            for part, frame, x, size in (
                ("carriage", "carriage", 0.0, (0.08, 0.08, 0.04)),
                ("upper", "shoulder", l1 / 2, (l1, 0.035, 0.025)),
                ("fore", "elbow", l2 / 2, (l2, 0.03, 0.02)),
            ):
                cube = fm.CubePrimitive(
                    pose=_pose(x), size=fm.Vector3(x=size[0], y=size[1], z=size[2]), color=c
                )
                out.append((f"arm_{k}_{part}", tp.frame(k, frame), {"cubes": [cube]}))
            grip = fm.SpherePrimitive(
                pose=_pose(),
                size=fm.Vector3(x=0.04, y=0.04, z=0.04),
                color=_colour((0.1, 0.1, 0.1, 1.0)),
            )
            out.append((f"arm_{k}_gripper", tp.frame(k, "gripper"), {"spheres": [grip]}))
        if inst.skeleton is not None and len(inst.skeleton):
            pts = [_point(p) for seg in np.asarray(inst.skeleton) for p in seg]
            tree = fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineList,
                pose=_pose(),
                thickness=0.02,
                points=pts,
                color=_colour((0.45, 0.30, 0.15, 1.0)),
            )
            out.append(("tree", tp.WORLD, {"lines": [tree]}))
        return out

    def _publish_scene(self, t: float) -> None:
        """The whole scene (so any single message shows it all, e.g. after a seek)."""
        self._written_t = max(self._written_t, t)
        ns = _ns(t)
        ts = _stamp(ns)
        inst = self.instance
        ents = [
            fm.SceneEntity(
                timestamp=ts, frame_id=frame, id=eid, frame_locked=frame != tp.WORLD, **prims
            )
            for eid, frame, prims in self._static
        ]
        size = fm.Vector3(x=APPLE_SIZE, y=APPLE_SIZE, z=APPLE_SIZE)
        for j in range(self._n):
            k = self._apple_arm[j]
            if self._picked[j]:
                state, colour = "picked", PICKED_COLOUR
            elif k >= 0:
                state, colour = f"claimed by arm_{k}", arm_colour(k)
            else:
                state, colour = "waiting", WAITING_COLOUR
            x, y, z = (float(v) for v in inst.targets[j])
            ents.append(
                fm.SceneEntity(
                    timestamp=ts,
                    frame_id=tp.WORLD,
                    id=f"apple_{j}",
                    metadata=[fm.KeyValuePair(key="state", value=state)],
                    spheres=[
                        fm.SpherePrimitive(pose=_pose(x, y, z), size=size, color=_colour(colour))
                    ],
                )
            )
        for a in self._arms:
            route = self._planned[a.k] if self._planned is not None else a.route
            pts = [a.home] + [inst.targets[j] for j in route]
            ents.append(
                fm.SceneEntity(
                    timestamp=ts,
                    frame_id=tp.WORLD,
                    id=f"route_{a.k}",
                    lines=[
                        fm.LinePrimitive(
                            type=fm.LinePrimitiveLineType.LineStrip,
                            pose=_pose(),
                            thickness=0.008,
                            points=[_point(p) for p in pts],
                            color=_colour(arm_colour(a.k, 0.8)),
                        )
                    ],
                )
            )
        self._scene.log(fm.SceneUpdate(entities=ents), log_time=ns)


# --------------------------------------------------------------------------- drivers


def record_episode(
    path: str | os.PathLike,
    instance: Instance,
    decisions: Iterable[tuple[int, int, float]],
    *,
    method: str = "",
    seed: int | None = None,
    scenario: str = "",
    plan: Plan | None = None,
    plan_path: str | os.PathLike | None = None,
    makespan: float | None = None,
    truncated: bool = False,
) -> Path:
    """Write a finished episode from its decision log ((arm, action, time), action n = WAIT)."""
    with Recorder(
        path, instance, method=method, seed=seed, scenario=scenario, plan=plan, plan_path=plan_path
    ) as rec:
        for arm, action, t in decisions:
            rec.decide(arm, action, t)
        return rec.finish(makespan, truncated=truncated)


def decisions_from_plan(instance: Instance, plan: Plan) -> list[tuple[int, int, float]]:
    """The decision log of a plan: re-simulated (so its waits appear) when that reproduces it.

    A plan whose starts are not decision instants of SPEC's process (hand-made, say) gives its
    picks alone, in start order.
    """
    sim = HarvestSim.from_instances([instance], backend="numpy")
    try:
        follow_plans(sim, [plan])
        again = sim.plans()[0]
        same = [[(p.target, p.start) for p in r] for r in again.routes] == [
            [(p.target, p.start) for p in r] for r in plan.routes
        ]
    except RuntimeError:
        same = False
    if same:
        return sim.decisions(0)
    picks = [(p.start, k, p.target) for k, r in enumerate(plan.routes) for p in r]
    return [(k, j, s) for s, k, j in sorted(picks)]


def record_plan(path: str | os.PathLike, instance: Instance, plan: Plan, **kwargs: Any) -> Path:
    """Write the episode of a SPEC plan (keyword arguments as :func:`record_episode`)."""
    kwargs.setdefault("makespan", plan.makespan)
    return record_episode(path, instance, decisions_from_plan(instance, plan), plan=plan, **kwargs)


def record_env_episode(
    env: Any, path: str | os.PathLike, *, method: str = "policy", seed: int | None = None
) -> Path:
    """Write the episode a PettingZoo env has played so far, from ``env.unwrapped.simulator``."""
    raw = env.unwrapped
    sim = raw.simulator
    if sim is None or raw.instance is None:
        raise HarvestError("the environment has no episode yet: call reset() first")
    truncated = bool(any(getattr(raw, "truncations", {}).values())) or bool(sim.truncated[0])
    scenario = getattr(getattr(raw, "scenario", None), "name", "")
    with Recorder(path, raw.instance, method=method, seed=seed, scenario=scenario) as rec:
        for arm, action, t in sim.decisions(0):
            rec.decide(arm, action, t)
        if bool(sim.done[0]) or truncated:
            return rec.finish(float(sim.makespan[0]), truncated=truncated)
    return Path(path)  # unfinished: closed as aborted


def default_log_path(scenario: str, method: str, seed: int | None, folder: str = "logs") -> Path:
    safe = f"{scenario or 'episode'}_{method or 'method'}".replace("+", "_").replace("/", "_")
    return Path(folder) / f"{safe}_s{seed if seed is not None else 'x'}.mcap"


class RecordEpisode(BaseWrapper):
    """PettingZoo AEC wrapper: every episode is streamed to an MCAP file as it is played.

    ``path`` may hold ``{episode}`` (0, 1, ...) and ``{seed}``; without them episodes after the
    first get ``-1``, ``-2``, ... before the suffix. A file is finished when the episode
    terminates or truncates; one left unfinished (a later ``reset``, ``close``, or the
    interpreter exiting after an exception) is closed and marked aborted.
    """

    def __init__(self, env: Any, path: str | os.PathLike, *, method: str = "policy") -> None:
        super().__init__(env)
        self.path_template = str(path)
        self.method = method
        self.recorder: Recorder | None = None
        self.paths: list[Path] = []
        self._seen = 0
        self._finalizer: weakref.finalize | None = None

    def _path_for(self, index: int, seed: int | None) -> Path:
        if "{" in self.path_template:
            return Path(self.path_template.format(episode=index, seed=seed))
        p = Path(self.path_template)
        return p if index == 0 else p.with_name(f"{p.stem}-{index}{p.suffix}")

    def _stop(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # closes the recorder once (a no-op when finished)
            self._finalizer = None
        self.recorder = None

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        self._stop()
        self.env.reset(seed=seed, options=options)
        raw = self.env.unwrapped
        path = self._path_for(len(self.paths), seed)
        scenario = getattr(getattr(raw, "scenario", None), "name", "")
        rec = Recorder(path, raw.instance, method=self.method, seed=seed, scenario=scenario)
        self.recorder = rec
        self._finalizer = weakref.finalize(self, rec.close)
        self.paths.append(path)
        self._seen = 0
        self._pull()

    def step(self, action: Any) -> None:
        self.env.step(action)
        self._pull()

    def close(self) -> None:
        self._stop()
        self.env.close()

    def _pull(self) -> None:
        """Pass the simulator's new decisions to the recorder; finish at the episode's end."""
        rec = self.recorder
        if rec is None or rec.closed:
            return
        raw = self.env.unwrapped
        sim = raw.simulator
        for i in range(self._seen, sim.t):
            k = int(sim.log_arm[0, i])
            if k >= 0:
                rec.decide(k, int(sim.log_action[0, i]), float(sim.log_time[0, i]))
        self._seen = sim.t
        truncated = any(raw.truncations.values())
        if truncated or all(raw.terminations.values()):
            rec.finish(float(sim.makespan[0]), truncated=truncated)
