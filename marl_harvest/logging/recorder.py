"""Write one episode as an MCAP file that replays in Foxglove.

:class:`Recorder` streams: an episode driver calls ``decide(arm, action, time)`` for every
decision (action ``n`` = WAIT) in time order, then ``finish()``. Everything before the
latest decision's instant is final by then (docs/rules.md §5: decisions come in time order and
an action is fixed when it starts), so the recorder writes it at once: /tf, the status
messages, the grasp and pick events, and a /scene update whenever an apple changes state.
The file is written in place, chunk by chunk (a killed run keeps every finished chunk), and
closed in ``finally``/``__exit__``/at interpreter exit: an episode that raises still leaves a
readable file, whose /episode topic then ends with status ``aborted`` instead of ``complete``.

Two backends. Analytic (default): an action's arrival and end follow from the duration model
``|p - q| / v + g``. PyBullet (``backend="pybullet"``): the driver passes each move's measured
outcome (:class:`MeasuredMove`) with its decision, and the arms are drawn on the physics
world's rails with its link lengths. A move the physics rejected heads for its target (at the
instance's velocity) until it fails, snaps back to where it began, holds until its end, and
its apple waits again; its events (``attempt_start``, ``collision``/``rejected``,
``pick_failed``) are not ``pick_start`` lines, so the plan rebuilt from the log holds the
successful picks only.

What goes out when (issue #6: writing must stay cheap next to the episode's compute): /tf at
``topics.RATE_HZ`` holds only the frames that changed since the arm's previous transform, plus
each arm's frames at the instants its motion starts, stops or snaps back (Foxglove interpolates
between transforms), and every frame of every arm each ``topics.KEYFRAME_S`` and at the end.
/arm_k/status goes out at every event and with the keyframes. The hot protobuf messages are
encoded by :mod:`marl_harvest.logging.wire` (what never changes is encoded once).

The episode drivers that feed it are in :mod:`marl_harvest.logging.episodes`; the per-arm
motion model (where each frame is at any time) in :mod:`marl_harvest.logging.motion`.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove import messages as fm
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from marl_harvest import kinematics as kin
from marl_harvest.atomic import check_output, give_plain_mode
from marl_harvest.logging import topics as tp
from marl_harvest.logging import wire
from marl_harvest.logging.motion import (
    IDENTITY,
    NO_TRANSLATION,
    Action,
    ArmMotion,
    Joints,
    MeasuredMove,
    carriage_translation,
    finger_translation,
    model_joints,
    yaw_rotation,
)
from marl_harvest.logging.scene import PICKED, WAITING, SceneDrawing
from marl_harvest.physics.robot import JOINTS
from marl_harvest.problem import PLANS_FORMAT, HarvestError, Instance, Plan, travel_time
from marl_harvest.version import git_commit, package_version

#: Target uncompressed chunk size. A 2-arm tree episode logs ~25 KiB per simulated second (most
#: of it /scene), so a killed run loses at most ~10 s of it; each chunk is compressed alone, so
#: smaller chunks make a bigger file (the tree episode's: 65 KiB with 256 KiB chunks, 81 KiB
#: with 64 KiB, 62 KiB with 1 MiB; ``benchmarks/bench_logging.py --compare``).
CHUNK_SIZE = 256 * 1024
#: How long after a failed move's contact its arm is drawn back at its start pose.
SNAP_BACK_S = 1e-3
#: Sim seconds between flushes: a killed recording loses at most this much of the episode.
FLUSH_EVERY_S = 1.0
#: How a log's /tf was obtained (metadata key ``motion``): ``modelled`` (straight lines at the
#: instance's velocity, joints from the IK) or ``physics`` (the joints the physics world
#: sampled, :attr:`MeasuredMove.path`).
MOTIONS = {
    "modelled": "straight lines at the instance's velocity (the duration model), joints by IK",
    "physics": "the joints PyBullet sampled at >= 30 Hz of simulated time during every move",
}
#: Zone, time and makespan checks use the validator's tolerance.
_TOL = 1e-9

_DEBUG, _INFO, _WARNING, _ERROR = (
    int(fm.LogLevel.Debug), int(fm.LogLevel.Info), int(fm.LogLevel.Warning), int(fm.LogLevel.Error)
)  # fmt: skip
#: The SDK message class of every protobuf schema in the registry (its schema goes in the file).
_SDK_MESSAGES: dict[str, Any] = {
    "foxglove.FrameTransforms": fm.FrameTransforms,
    "foxglove.SceneUpdate": fm.SceneUpdate,
    "foxglove.Log": fm.Log,
    "foxglove.JointStates": fm.JointStates,
}
assert set(_SDK_MESSAGES) == set(tp.PROTOBUF_SCHEMAS)


def _ns(t: float) -> int:
    return tp.START_NS + round(t * 1e9)


_SCHEMA_BYTES: dict[str, bytes] = {}  # title -> the JSON schema, serialised once per process


def _channel(name: str, topic: tp.Topic, ctx: foxglove.Context) -> foxglove.Channel:
    """A channel of registry entry ``topic``: protobuf with the SDK's own schema (it takes the
    bytes :mod:`~marl_harvest.logging.wire` encodes), or JSON with the registry's schema."""
    if topic.encoding == "protobuf":
        schema = _SDK_MESSAGES[topic.schema].get_schema()
        return foxglove.Channel(name, schema=schema, message_encoding="protobuf", context=ctx)
    data = _SCHEMA_BYTES.get(topic.schema)
    if data is None:
        data = _SCHEMA_BYTES[topic.schema] = tp.schema_bytes(tp.JSON_SCHEMAS[topic.schema])
    s = foxglove.Schema(name=topic.schema, encoding="jsonschema", data=data)
    return foxglove.Channel(name, schema=s, message_encoding="json", context=ctx)


def _dumps(d: dict[str, Any]) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode()


def event_token(text: str) -> str:
    """A reason as one /events token (the grammar splits fields at spaces)."""
    return "_".join(text.split()) or "-"


class Recorder:
    """One episode streamed to ``path`` (see the module docstring). Use as a context manager.

    ``backend="pybullet"`` needs every target decision's :class:`MeasuredMove`, and takes the
    physics' geometry: ``rails`` ((m, 2) rail axes, the base frames; default the homes' x, y)
    and ``links`` ((l1, l2); default :func:`~marl_harvest.kinematics.link_lengths`).
    ``extra`` goes into every /episode message (e.g. the physics settings).
    """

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
        backend: str = "analytic",
        rails: np.ndarray | None = None,
        links: tuple[float, float] | None = None,
        extra: dict[str, Any] | None = None,
        motion: str = "modelled",
    ) -> None:
        if backend not in tp.BACKENDS:
            raise HarvestError(f"backend {backend!r} is not one of {', '.join(tp.BACKENDS)}")
        if motion not in MOTIONS or (motion == "physics" and backend == "analytic"):
            raise HarvestError(
                f"motion {motion!r} is not one of {', '.join(MOTIONS)} (physics needs a physics "
                "backend)"
            )
        self.motion = motion
        m = instance.n_arms
        rails = instance.homes[:, :2] if rails is None else np.asarray(rails, dtype=np.float64)
        if rails.shape != (m, 2):
            raise HarvestError(f"rails: expected shape ({m}, 2), got {rails.shape}")
        self.path = Path(path)
        self.instance = instance
        self.backend = backend
        self.meta: dict[str, Any] = {
            "scenario": scenario,
            "method": method,
            "seed": None if seed is None else int(seed),
            "n": instance.n_targets,
            "m": m,
            # Absolute: the log must not depend on the folder it was written from.
            "plan_path": None if plan_path is None else str(Path(plan_path).resolve()),
            "backend": backend,
            **(extra or {}),
        }
        self.rate_hz = float(rate_hz)
        self.links = kin.link_lengths(instance) if links is None else tuple(map(float, links))
        self.rails = rails
        self.closed = False
        self.finished = False
        self.makespan: float | None = None
        self._n = instance.n_targets
        self._targets = [tuple(map(float, q)) for q in instance.targets]
        homes = [tuple(map(float, h)) for h in instance.homes]
        self._arms = [
            ArmMotion(k, homes[k], (float(rails[k, 0]), float(rails[k, 1])), self.links)
            for k in range(m)
        ]
        self._plan = plan
        self._planned = None if plan is None else [[p.target for p in r] for r in plan.routes]
        self._flushed_t = 0.0  # sim time of the last flush (a killed run keeps everything before)
        self._apple = [WAITING] * self._n  # WAITING, PICKED, or k: claimed by arm k
        self._heap: list[tuple[float, int, str, int]] = []  # (time, seq, kind, arm)
        self._seq = 0
        self._tick = 0  # index of the next /tf tick
        self._key_every = max(1, round(tp.KEYFRAME_S * self.rate_hz))
        self._now = 0.0  # time of the latest decision
        self._written_t = 0.0  # time of the latest message written
        self._scene_dirty_t: float | None = None
        self._ts_ns, self._ts = -1, b""

        check_output(self.path)
        ctx = self._ctx = foxglove.Context()
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=chunk_size, compression_threads=0
        )
        # Our own file object (the SDK closes a writer it opened from a path on helper threads,
        # which costs ~3 ms a file), under a temporary name beside the target: the target is
        # replaced only when the file is closed (see ``_close_file``), so an old log survives a
        # failed rewrite, and a killed process leaves the readable temporary file.
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(
                prefix=f".{self.path.stem}.", suffix=f".partial{self.path.suffix}",
                dir=self.path.parent,
            )  # fmt: skip
            self.partial_path = Path(tmp)
            self._file = os.fdopen(fd, "wb")
        except OSError as e:
            raise HarvestError(f"{self.path}: cannot open for writing ({e})") from None
        try:
            self._writer = foxglove.open_mcap(self._file, context=ctx, writer_options=options)
        except Exception as e:  # the SDK's errors are plain exceptions
            self._file.close()
            self.partial_path.unlink(missing_ok=True)
            raise HarvestError(f"{self.path}: cannot open for writing ({e})") from None
        try:
            # One channel per registry entry and arm; ``base.log(bytes, log_time)`` (Channel.log's
            # checks cost more than the write), looked up by topic, never by position.
            out: dict[str, list[Any]] = {}
            for topic in tp.TOPICS:
                out[topic.name] = [_channel(name, topic, ctx).base.log for name in topic.names(m)]
            self._tf, self._scene, self._events = out[tp.TF][0], out[tp.SCENE][0], out[tp.EVENTS][0]
            self._episode, self._instance = out[tp.EPISODE][0], out[tp.INSTANCE][0]
            self._status, self._joints = out["/arm_{k}/status"], out["/arm_{k}/joints"]
            self._joint_msg = wire.JointStatesEncoder(JOINTS[:6]).encode
            self._drawing = SceneDrawing(instance, self.rails, self.links, self._planned)
            self._apple_now = [self._drawing.apple(j, WAITING) for j in range(self._n)]
            self._writer.write_metadata("marl-harvest", self._provenance())
            self._begin()
        except BaseException:
            self._close_file()
            raise

    # ------------------------------------------------------------------ public API

    def decide(
        self, arm: int, action: int, time: float, measured: MeasuredMove | None = None
    ) -> None:
        """Record one decision: ``arm`` starts towards target ``action`` at ``time``, or WAITs.

        ``measured``: the move's outcome, required by (and only allowed with) a non-analytic
        backend, for every target decision.
        """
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
        measured_ok = self.backend == "analytic" or action == n
        if (measured is None) != measured_ok:
            raise HarvestError(
                f"decision at t={t:.9g}: arm {arm}: action {action}: "
                + (
                    f"the {self.backend} backend needs the move's measured outcome"
                    if measured is None
                    else "a measured outcome only goes with a target decision of a physics log"
                )
            )
        if measured is not None:
            if (self.motion == "physics") != bool(measured.path):
                raise HarvestError(
                    f"decision at t={t:.9g}: arm {arm}: action {action}: "
                    + (
                        "a physics-motion log needs each move's recorded path"
                        if self.motion == "physics"
                        else "a recorded path only goes with motion='physics'"
                    )
                )
            self._check_measured(arm, t, measured)
        self._advance(t)  # a failed move frees its target before t
        if action < n and self._apple[action] != WAITING:
            raise HarvestError(f"decision at t={t:.9g}: arm {arm}: target {action} was taken")
        self._now = max(self._now, t)
        self._log(
            t,
            a.name,
            tp.format_event("decide", target=action if action < n else "WAIT", t=t),
            _DEBUG,
        )
        if action == n:
            a.state = "waiting"
            a.waits += 1
            self._log(t, a.name, tp.format_event("wait", t=t))
        else:
            self._start_action(a, action, t, measured)
        self._send_status(a, t)
        self._advance(t)  # a zero-duration action ends at once

    def attach(self, name: str, media_type: str, data: bytes, time: float = 0.0) -> None:
        """Store a file in the log (an MCAP attachment), e.g. the URDF the physics ran."""
        if self.closed:
            raise HarvestError(f"{self.path}: the recording is already closed")
        ns = _ns(time)
        self._writer.attach(
            log_time=ns, create_time=ns, name=name, media_type=media_type, data=data
        )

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
        self._advance(end)
        self._emit_tick(end, keyframe=True)  # every frame and status at the end
        self._flush_scene(math.inf)
        self._log(end, "episode", tp.format_event("episode_done", makespan=end))
        self.makespan = end
        self._send_episode(end, "complete", makespan=end, truncated=bool(truncated))
        if self._plan is not None:
            doc = {"format": PLANS_FORMAT, "method": self.meta["method"]}
            doc["plans"] = [self._plan.to_json()]
            self.attach("plan.json", "application/json", json.dumps(doc).encode(), end)
        self.finished = True
        self.close()
        return self.path

    def close(self, error: BaseException | str | None = None) -> None:
        """Close the file; an unfinished episode is marked ``aborted`` (with ``error``)."""
        if self.closed:
            return
        try:
            if not self.finished:
                t = self._written_t
                self._flush_scene(math.inf)
                text = "closed before the episode finished" if error is None else repr(error)
                self._log(t, "episode", tp.format_event("episode_aborted", t=t, error=text), _ERROR)
                self._send_episode(t, "aborted", error=text)
        finally:
            self._close_file(error)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        self.close(exc)

    def _close_file(self, error: BaseException | str | None = None) -> None:
        """Close, then put the file in its place: a finished episode replaces the target; an
        interrupted one (Ctrl-C, SIGTERM) is deleted, leaving any old log as it was; one that
        aborted for another reason is kept as evidence, at the target when nothing is there,
        else beside it as ``<name>.aborted.mcap`` (``self.path`` then says where)."""
        self.closed = True
        try:
            self._writer.close()
        finally:
            self._file.close()
            tmp = self.partial_path
            if not self.finished and isinstance(error, KeyboardInterrupt | SystemExit):
                tmp.unlink(missing_ok=True)
            else:
                if not self.finished and self.path.exists():
                    self.path = self.path.with_name(f"{self.path.stem}.aborted{self.path.suffix}")
                try:
                    give_plain_mode(tmp)
                    check_output(self.path)
                    os.replace(tmp, self.path)
                except BaseException:
                    tmp.unlink(missing_ok=True)
                    raise

    # ------------------------------------------------------------------ timeline

    def _check_measured(self, arm: int, t: float, mv: MeasuredMove) -> None:
        tol = _TOL * max(1.0, abs(mv.end))
        inner = mv.failed_at if mv.failed else mv.arrive
        where = f"decision at t={t:.9g}: arm {arm}"
        if not (math.isfinite(mv.end) and mv.end >= t - tol):
            raise HarvestError(f"{where}: the move ends at {mv.end!r}, before it starts")
        if inner is None or not (t - tol <= inner <= mv.end + tol):
            what = "failed_at" if mv.failed else "arrive"
            raise HarvestError(f"{where}: {what}={inner!r} is not between start and end")
        if mv.other_arm is not None and not (0 <= mv.other_arm < len(self._arms)):
            raise HarvestError(f"{where}: other_arm {mv.other_arm} is not an arm")
        last = t - tol
        for s in mv.path:
            ts, q = s[0], s[1]
            if not (math.isfinite(ts) and last <= ts <= mv.end + tol) or len(q) != 6:
                raise HarvestError(
                    f"{where}: the recorded path has a sample at t={ts!r} that is not 6 joints "
                    "in time order within the move"
                )
            last = ts

    def _start_action(self, a: ArmMotion, j: int, t: float, mv: MeasuredMove | None) -> None:
        inst = self.instance
        p, q = a.rest, self._targets[j]
        travel = travel_time(math.dist(p, q), inst.velocity)
        if mv is None:
            arrive = t + travel
            act = Action(j, t, arrive, arrive, arrive + inst.grasp_time, p, q)
        elif not mv.failed:
            arrive = min(max(float(mv.arrive), t), mv.end)  # type: ignore[arg-type]
            act = Action(j, t, arrive, arrive, float(mv.end), p, q)
        else:
            stop = min(max(float(mv.failed_at), t), mv.end)  # type: ignore[arg-type]
            reason = "collision" if mv.other_arm is not None else event_token(mv.reason)
            act = Action(j, t, t + travel, stop, float(mv.end), p, q, True, reason, mv.other_arm)
        if mv is not None and mv.path:
            # Recorded motion: the samples up to the end (a pick) or the contact (a failure),
            # each drawn at its instant; no ticks for this arm.
            last = act.stop if act.failed else act.end
            act.path = [s for s in mv.path if s[0] <= last + _TOL * max(1.0, last)]
        a.action, a.state = act, "moving"
        a.route.append(j)
        a.moving = (0.0, 0.0) if act.path else (act.start, act.stop)
        self._push(act.stop, "fail" if act.failed else "arrive", a.k)
        self._push(act.end, "done", a.k)
        if act.failed:
            text = tp.format_event("attempt_start", target=j, t=t, failed_at=act.stop, end=act.end)
        else:
            text = tp.format_event("pick_start", target=j, t=t, arrive=act.stop, end=act.end)
        self._log(t, a.name, text)
        self._set_apple(j, a.k, t)
        if act.path:
            a.joints = a.rest_joints = tuple(map(float, act.path[0][1]))  # type: ignore[assignment]
            self._next_pose(a, 1)
        else:
            a.joints = None
        self._arm_tf(t, a, a.pose(t))  # the motion starts here (Foxglove interpolates transforms)

    def _next_pose(self, a: ArmMotion, i: int) -> None:
        """Schedule sample ``i`` of the arm's recorded path (heap entries stay small)."""
        path = a.action.path  # type: ignore[union-attr]
        if i < len(path):
            a.path_i = i
            self._push(float(path[i][0]), "pose", a.k)

    def _push(self, t: float, kind: str, arm: int) -> None:
        heapq.heappush(self._heap, (t, self._seq, kind, arm))
        self._seq += 1

    def _advance(self, t: float) -> None:
        """Emit every event at or before ``t`` and every tick before ``t``.

        Events within the validator's tolerance after ``t`` count as at ``t``: the simulator
        lets an arm decide at an instant its action ends up to rounding (``TIE_RTOL``).
        """
        heap = self._heap
        until = t + _TOL * max(1.0, abs(t))
        while True:
            te = heap[0][0] if heap else math.inf
            tt = self._tick / self.rate_hz
            tick_due = tt < t
            if te <= until and (te <= tt or not tick_due):
                _, _, kind, k = heapq.heappop(heap)
                self._apply(kind, self._arms[k], te)
            elif tick_due:
                i, key = self._tick, self._key_every
                if i % key:
                    if not any(a.moving[0] < tt < a.moving[1] for a in self._arms):
                        # Nothing moves until the next decision (only decisions start motion):
                        # skip to the next keyframe, or towards the first tick not before t.
                        self._tick = min(
                            (i // key + 1) * key, max(i + 1, math.floor(t * self.rate_hz))
                        )
                        continue
                self._emit_tick(tt, keyframe=i % key == 0)
                self._tick += 1
            else:
                return

    def _apply(self, kind: str, a: ArmMotion, t: float) -> None:
        act = a.action
        assert act is not None
        j = act.target
        if kind == "pose":  # a recorded sample
            a.joints = tuple(map(float, act.path[a.path_i][1]))  # type: ignore[assignment]
            self._arm_tf(t, a, a.joints)  # type: ignore[arg-type]
            self._next_pose(a, a.path_i + 1)
            return
        if kind == "snap":
            if a.rest_joints is not None and act.path:
                a.joints = a.rest_joints
            self._arm_tf(t, a, a.pose(t))
            return
        if kind == "arrive":
            a.state = "grasping"
            self._log(t, a.name, tp.format_event("grasp_start", target=j, t=t))
            if not act.path:
                self._arm_tf(t, a, a.pose(t))  # the motion stops here
        elif kind == "fail":
            if not act.path:  # where it was when it failed (recorded: its sample at t) ...
                self._arm_tf(t, a, model_joints(act.heading(t), a.rail, self.links))
            a.state = "holding"
            self._set_apple(j, WAITING, t)
            if act.other is not None:
                a.collisions += 1
                text = tp.format_event("collision", target=j, t=t, other=tp.arm_name(act.other))
            else:
                text = tp.format_event("rejected", target=j, t=t, reason=act.reason)
            self._log(t, a.name, text, _WARNING)
            # ... and where it is put back, SNAP_BACK_S later: Foxglove keeps only the last of
            # two transforms with one timestamp, so the contact pose would never show.
            self._push(t + SNAP_BACK_S, "snap", a.k)
        elif act.failed:
            a.state = "idle"
            a.failed += 1
            self._log(t, a.name, tp.format_event("pick_failed", target=j, t=t, reason=act.reason))
        else:
            a.state, a.rest = "idle", act.q
            a.picks += 1
            self._set_apple(j, PICKED, t)
            self._log(t, a.name, tp.format_event("pick_done", target=j, t=t))
        self._send_status(a, t)

    # ------------------------------------------------------------------ messages

    def _stamp(self, ns: int) -> bytes:
        if ns != self._ts_ns:
            self._ts_ns, self._ts = ns, wire.timestamp_field(ns)
        return self._ts

    def _write_time(self, t: float) -> None:
        if self._scene_dirty_t is not None:
            self._flush_scene(t)
        if t > self._written_t:
            self._written_t = t
            if t >= self._flushed_t + FLUSH_EVERY_S:  # out to the file: a SIGKILL keeps it
                self._flushed_t = t
                self._writer.flush()

    def _log(self, t: float, name: str, text: str, level: int = _INFO) -> None:
        self._write_time(t)
        ns = _ns(t)
        self._events(wire.log(self._stamp(ns), level, text, name), ns)

    def _send_status(self, a: ArmMotion, t: float) -> None:
        """A's status at ``t``; when a number in it changes, first the previous status again."""
        lo, hi = a.zone()
        act = a.action
        busy = a.state in ("moving", "grasping", "holding")
        fields = (
            a.state,
            act.target if act is not None and busy else "null",
            float(lo),
            float(hi),
            a.picks,
            float(act.end) if act is not None else 0.0,
            a.failed,
        )
        prev = a.status
        if prev is not None and fields[2:] != prev[2:] and a.status_t < t:
            self._write_status(a, t, prev)  # a number changes: Plot draws a step, not a ramp
        self._write_status(a, t, fields)

    def _write_status(self, a: ArmMotion, t: float, f: tuple[Any, ...]) -> None:
        self._write_time(t)
        a.status, a.status_t = f, t
        # Formatted by hand (floats as reprs: exact, valid JSON): 3x faster than json.dumps.
        text = (
            f'{{"arm":"{a.name}","clock":{float(t)!r},"state":"{f[0]}","target":{f[1]},'
            f'"zone_lo":{f[2]!r},"zone_hi":{f[3]!r},"picks":{f[4]},'
            f'"busy_until":{f[5]!r},"failed":{f[6]}}}'
        )
        self._status[a.k](text.encode(), _ns(t))

    def _provenance(self) -> dict[str, str]:
        """The ``marl-harvest`` metadata record: which code wrote the file, from which command,
        and how its motion was obtained (every value a string, as MCAP metadata must be)."""
        out = {
            "version": package_version(),
            "commit": git_commit(),
            "command": shlex.join(sys.argv),
            "backend": self.backend,
            "motion": self.motion,
            "motion_source": MOTIONS[self.motion],
            "times": "modelled (|p - q| / v + g)"
            if self.backend == "analytic"
            else "measured: move ends and failures as the physics reported them",
        }
        out.update({k: json.dumps(v) for k, v in self.meta.items() if k not in out})
        return out

    def _send_episode(self, t: float, status: str, **extra: Any) -> None:
        d: dict[str, Any] = {"status": status, **self.meta, "makespan": None}
        d["picks"] = [a.picks for a in self._arms]
        d["waits"] = [a.waits for a in self._arms]
        d["truncated"] = False
        d["error"] = None
        if self.backend != "analytic":
            d["collisions"] = sum(a.collisions for a in self._arms)
            d["failed"] = sum(a.failed for a in self._arms)
        d.update(extra)
        self._write_time(t)
        self._episode(_dumps(d), _ns(t))

    def _begin(self) -> None:
        d = self.instance.to_json()
        d["links"] = list(self.links)
        d["rail_axes"] = self.rails.tolist()
        self._instance(_dumps(d), _ns(0.0))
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
        self._emit_tick(0.0, keyframe=True)
        self._tick = 1

    def _frames(self, ts: bytes, a: ArmMotion, q: Joints, full: bool) -> list[bytes]:
        """The encoded transforms of arm ``a`` at joints ``q``: every frame (``full``) or those
        that changed since the arm's previous transforms."""
        z, sh, el, wr, fl, fr = q
        prev = a.sent
        pre = a.prefix
        out = []
        if full:
            out.append(ts + a.base_tail)
        if full or prev is None or z != prev[0]:
            out.append(ts + pre["carriage"] + carriage_translation(z) + IDENTITY)
        if full or prev is None or sh != prev[1]:
            out.append(ts + pre["upper_arm"] + NO_TRANSLATION + yaw_rotation(sh))
        if full or prev is None or el != prev[2]:
            out.append(ts + pre["forearm"] + a.forearm_translation + yaw_rotation(el))
        if full or prev is None or wr != prev[3]:
            out.append(ts + pre["hand"] + a.hand_translation + yaw_rotation(wr))
        if full or prev is None or fl != prev[4]:
            out.append(ts + pre["finger_left_link"] + finger_translation(fl) + IDENTITY)
        if full or prev is None or fr != prev[5]:
            out.append(ts + pre["finger_right_link"] + finger_translation(-fr) + IDENTITY)
        if full:
            out.append(ts + a.tip_tail)
        a.sent = q
        return out

    def _arm_tf(self, t: float, a: ArmMotion, q: Joints) -> None:
        """Arm ``a``'s changed frames at the instant ``t`` its motion starts, stops or snaps."""
        self._write_time(t)
        ns = _ns(t)
        ts = self._stamp(ns)
        parts = self._frames(ts, a, q, full=False)
        if not parts:  # unchanged (a start from rest): resend its moving frames as the anchor
            a.sent = None
            parts = self._frames(ts, a, q, full=False)
        self._tf(wire.frame_transforms(parts), ns)
        self._joints[a.k](self._joint_msg(ts, q), ns)

    def _emit_tick(self, t: float, keyframe: bool) -> None:
        """/tf at ``t``: the frames of the arms in motion, or everything (and status) in a
        keyframe."""
        ns = _ns(t)
        parts: list[bytes] = []
        ts = b""
        sent = []
        for a in self._arms:
            if keyframe or a.moving[0] < t < a.moving[1]:
                if not ts:
                    self._write_time(t)
                    ts = self._stamp(ns)
                q = a.pose(t)
                parts += self._frames(ts, a, q, keyframe)
                sent.append((a.k, q))
        if parts:
            self._tf(wire.frame_transforms(parts), ns)
        for k, q in sent:  # each arm's joints go out with its transforms
            self._joints[k](self._joint_msg(ts, q), ns)
        if keyframe:
            for a in self._arms:
                self._send_status(a, t)

    # ------------------------------------------------------------------ scene

    def _set_apple(self, j: int, state: int, t: float) -> None:
        self._flush_scene(t)  # changes at an earlier instant go out first
        self._apple[j] = state
        self._apple_now[j] = self._drawing.apple(j, state)
        self._scene_dirty_t = t

    def _flush_scene(self, before: float) -> None:
        """Publish the pending scene change if the next message is at a later instant."""
        t = self._scene_dirty_t
        if t is not None and before > t:
            self._scene_dirty_t = None
            self._publish_scene(t)

    def _publish_scene(self, t: float) -> None:
        """The whole scene (so any single message shows it all, e.g. after a seek)."""
        self._written_t = max(self._written_t, t)
        ns = _ns(t)
        d = self._drawing
        bodies = d.static + self._apple_now + [d.route(a.k, a.home, a.route) for a in self._arms]
        self._scene(wire.scene_update(self._stamp(ns), bodies), ns)


# --------------------------------------------------------------------------- drivers
