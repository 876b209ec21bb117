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
between transforms), and every frame of every arm each ``topics.KEYFRAME_S`` and at the end;
one /tf message per instant holds every arm's transforms of that instant. /arm_k/status goes
out at every event and with the keyframes. Every protobuf message is built from the Foxglove
SDK's message classes and encoded by them (``encode()``); what never changes (a frame's fixed
translation, the scene's primitives) is built once.

This module decides what each event writes; the order of the events and ticks is
:mod:`marl_harvest.logging.timeline`'s, the file and its channels
:mod:`marl_harvest.logging.channels`', the per-arm motion (where each frame is at any time)
:mod:`marl_harvest.logging.motion`'s; the episode drivers that feed it are in
:mod:`marl_harvest.logging.episodes`.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np
from foxglove import messages as fm

from marl_harvest import kinematics as kin
from marl_harvest.errors import HarvestError
from marl_harvest.logging import topics as tp
from marl_harvest.logging.channels import CHUNK_SIZE, LogFile
from marl_harvest.logging.motion import (
    Action,
    ArmMotion,
    Joints,
    MeasuredMove,
    model_joints,
)
from marl_harvest.logging.scene import PICKED, WAITING, SceneDrawing, scene_update
from marl_harvest.logging.timeline import TICK, TOL, Timeline
from marl_harvest.physics.robot import JOINTS, ScaraParams, scara_urdf
from marl_harvest.problem import PLANS_FORMAT, Instance, Plan, travel_time, yield_time
from marl_harvest.version import git_commit, package_version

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
_TOL = TOL

_DEBUG, _INFO, _WARNING, _ERROR = (
    fm.LogLevel.Debug, fm.LogLevel.Info, fm.LogLevel.Warning, fm.LogLevel.Error
)  # fmt: skip
_JOINT_NAMES = JOINTS[:6]
_JS, _JSS, _LOG = fm.JointState, fm.JointStates, fm.Log


def _joint_states(stamp: fm.Timestamp, q: Joints) -> bytes:
    """An arm's encoded JointStates at ``stamp``: its six joints at ``q``."""
    return _JSS(
        timestamp=stamp,
        joints=[_JS(name=n, position=p) for n, p in zip(_JOINT_NAMES, q, strict=True)],
    ).encode()


def _ns(t: float) -> int:
    return tp.START_NS + round(t * 1e9)


def _dumps(d: dict[str, Any]) -> bytes:
    return json.dumps(d, separators=(",", ":")).encode()


def event_token(text: str) -> str:
    """A reason as one /events token (the grammar splits fields at spaces)."""
    return "_".join(text.split()) or "-"


#: The most simulated time one log holds: an episode's ticks are written at ``rate_hz``, so a
#: plan of 400,000 s (a grasp time of a day, say) would write half a gigabyte.
MAX_LOG_SECONDS = 3600.0


def check_log_length(seconds: float, path: object) -> None:
    """HarvestError when an episode of ``seconds`` is longer than a log holds."""
    if not seconds <= MAX_LOG_SECONDS:  # NaN too
        raise HarvestError(
            f"{path}: the episode lasts {seconds:g} s of simulated time; a log holds at most "
            f"{MAX_LOG_SECONDS:g} s (run it without --log)"
        )


class Recorder:
    """One episode streamed to ``path`` (see the module docstring). Use as a context manager.

    ``backend="pybullet"`` needs every target decision's :class:`MeasuredMove`, and takes the
    physics' geometry: ``rails`` ((m, 2) rail axes, the base frames; default the homes' x, y)
    and ``links`` ((l1, l2); default :func:`~marl_harvest.kinematics.link_lengths`).
    ``extra`` goes into every /episode message (e.g. the physics settings). ``urdf`` goes out
    on /urdf (default: :func:`~marl_harvest.physics.robot.scara_urdf` of the default arm with
    ``links``), for the layout's URDF layers. ``flush_every_s``: simulated seconds between
    flushes, the most a killed recording loses (``math.inf``: a chunk is cut by size only).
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
        urdf: str | None = None,
        flush_every_s: float = FLUSH_EVERY_S,
    ) -> None:
        if backend not in tp.BACKENDS:
            raise HarvestError(f"backend {backend!r} is not one of {', '.join(tp.BACKENDS)}")
        if motion not in MOTIONS or (motion == "physics" and backend == "analytic"):
            raise HarvestError(
                f"motion {motion!r} is not one of {', '.join(MOTIONS)} (physics needs a physics "
                "backend)"
            )
        if not flush_every_s > 0:  # also NaN
            raise HarvestError(f"flush_every_s must be > 0 (inf: never), got {flush_every_s!r}")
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
        if plan is not None:  # before the file exists: a refused log leaves nothing behind
            check_log_length(plan.makespan, self.path)
        self.links = kin.link_lengths(instance) if links is None else tuple(map(float, links))
        self.rails = rails
        #: The arms' URDF on /urdf: the default arm with these links unless given.
        self.urdf = scara_urdf(ScaraParams().with_links(*self.links)) if urdf is None else urdf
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
        self.flush_every_s = float(flush_every_s)
        self._apple = [WAITING] * self._n  # WAITING, PICKED, or k: claimed by arm k
        arms = self._arms
        self._timeline = Timeline(
            self.rate_hz,
            round(tp.KEYFRAME_S * self.rate_hz),
            lambda t: any(a.moving[0] < t < a.moving[1] for a in arms),
        )
        self._now = 0.0  # time of the latest decision
        self._written_t = 0.0  # time of the latest message written
        self._scene_dirty_t: float | None = None
        self._ts_ns, self._ts = -1, fm.Timestamp(sec=0)
        self._tf_ns = -1  # the instant of the /tf transforms not written yet:
        self._tf_parts: list[fm.FrameTransform] = []

        self._out = LogFile(self.path, m, chunk_size)
        self.partial_path = self._out.partial_path
        try:
            out = self._out.channels
            self._tf, self._scene, self._events = out[tp.TF][0], out[tp.SCENE][0], out[tp.EVENTS][0]
            self._episode, self._instance = out[tp.EPISODE][0], out[tp.INSTANCE][0]
            self._urdf = out[tp.URDF][0]
            self._status, self._joints = out["/arm_{k}/status"], out["/arm_{k}/joints"]
            self._drawing = SceneDrawing(instance, self.rails, self.links, self._planned)
            self._apple_now = [self._drawing.apple(j, WAITING) for j in range(self._n)]
            self._out.metadata("marl-harvest", self._provenance())
            self._begin()
        except BaseException:
            self._close_file()
            raise

    # ------------------------------------------------------------------ public API

    def decide(
        self,
        arm: int,
        action: int,
        time: float,
        measured: MeasuredMove | None = None,
        z: float | None = None,
    ) -> None:
        """Record one decision: ``arm`` starts towards target ``action`` at ``time``, or WAITs,
        or yields (``action`` = the simulator's YIELD code, ``2n + 1``) to height ``z``.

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
        if action == 2 * n + 1:  # HarvestSim's YIELD code
            if z is None or not math.isfinite(z):
                raise HarvestError(f"decision at t={t:.9g}: arm {arm}: a yield needs its height")
            self._yield(self._arms[arm], t, float(z), measured)
            return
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
        path: list[tuple[float, Joints]] = []  # a recorded move's samples, checked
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
            path = self._check_measured(arm, t, measured)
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
            self._start_action(a, action, t, measured, path)
        self._send_status(a, t)
        self._advance(t)  # a zero-duration action ends at once

    def attach(self, name: str, media_type: str, data: bytes, time: float = 0.0) -> None:
        """Store a file in the log (an MCAP attachment), e.g. the URDF the physics ran."""
        if self.closed:
            raise HarvestError(f"{self.path}: the recording is already closed")
        self._out.attach(name, media_type, data, _ns(time))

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
        self._flush_tf()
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
                self._flush_tf()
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
        """Close the file and put it in its place (:meth:`LogFile.close`: an aborted log may
        end up beside the target, and ``self.path`` then says where)."""
        self.closed = True
        self.path = self._out.close(self.finished, error)

    # ------------------------------------------------------------------ timeline

    def _check_measured(self, arm: int, t: float, mv: MeasuredMove) -> list[tuple[float, Joints]]:
        """The move's recorded path as (time, joints) floats, after checking the move."""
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
        last, end = t - tol, mv.end + tol
        path: list[tuple[float, Joints]] = []
        for s in mv.path:
            try:
                ts, q = float(s[0]), tuple(map(float, s[1]))
            except (TypeError, ValueError, IndexError):
                ts, q = math.nan, ()
            if not (last <= ts <= end) or len(q) != 6:  # NaN fails the first
                raise HarvestError(
                    f"{where}: the recorded path has a sample at t={s[0]!r} that is not 6 "
                    "joints in time order within the move"
                )
            path.append((ts, q))  # type: ignore[arg-type]
            last = ts
        return path

    def _yield(self, a: ArmMotion, t: float, z: float, mv: MeasuredMove | None) -> None:
        """A yield (docs/rules.md §5): the arm slides to height ``z``, picking nothing; a
        measured one ends when the physics says (a failed one ends where it began)."""
        if a.action is not None and t < a.action.end - _TOL * max(1.0, a.action.end):
            raise HarvestError(f"yield at t={t:.9g}: arm {a.k} is busy until t={a.action.end:.9g}")
        self._advance(t)
        self._now = max(self._now, t)
        p = a.rest
        q = (p[0], p[1], z)
        if mv is None:
            end = t + float(yield_time(z - p[2], self.instance.velocity))
        else:
            end = max(float(mv.end), t)
        failed = mv is not None and mv.failed
        act = Action(-1, t, end, end, end, p, p if failed else q, failed)
        a.action, a.state = act, "moving"
        a.moving = (act.start, act.stop)
        self._timeline.push(act.end, "done", a.k)
        self._log(t, a.name, tp.format_event("yield_start", t=t, z=z, end=end))
        a.joints = None
        self._arm_tf(t, a, a.pose(t))
        self._send_status(a, t)
        self._advance(t)

    def _start_action(
        self,
        a: ArmMotion,
        j: int,
        t: float,
        mv: MeasuredMove | None,
        path: list[tuple[float, Joints]],
    ) -> None:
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
        if path:
            # Recorded motion: the samples up to the end (a pick) or the contact (a failure),
            # each drawn at its instant; no ticks for this arm.
            last = act.stop if act.failed else act.end
            act.path = [s for s in path if s[0] <= last + _TOL * max(1.0, last)]
        a.action, a.state = act, "moving"
        a.route.append(j)
        a.moving = (0.0, 0.0) if act.path else (act.start, act.stop)
        self._timeline.push(act.stop, "fail" if act.failed else "arrive", a.k)
        self._timeline.push(act.end, "done", a.k)
        if act.failed:
            text = tp.format_event("attempt_start", target=j, t=t, failed_at=act.stop, end=act.end)
        else:
            text = tp.format_event("pick_start", target=j, t=t, arrive=act.stop, end=act.end)
        self._log(t, a.name, text)
        self._set_apple(j, a.k, t)
        if act.path:
            a.joints = a.rest_joints = act.path[0][1]
            self._next_pose(a, 1)
        else:
            a.joints = None
        self._arm_tf(t, a, a.pose(t))  # the motion starts here (Foxglove interpolates transforms)

    def _next_pose(self, a: ArmMotion, i: int) -> None:
        """Schedule sample ``i`` of the arm's recorded path (heap entries stay small)."""
        path = a.action.path  # type: ignore[union-attr]
        if i < len(path):
            a.path_i = i
            self._timeline.push(path[i][0], "pose", a.k)

    def _advance(self, t: float) -> None:
        """Write every event at or before ``t`` and every tick before ``t``, in time order."""
        if t > MAX_LOG_SECONDS:
            check_log_length(t, self.path)
        arms, push = self._arms, self._timeline.push
        for kind, te, k in self._timeline.due(t):
            if kind == "pose":  # a recorded sample: the hot path of a physics log
                a = arms[k]
                path = a.action.path  # type: ignore[union-attr]
                i = a.path_i
                a.joints = q = path[i][1]
                self._arm_tf(te, a, q)
                i += 1
                if i < len(path):  # the next sample (heap entries stay small)
                    a.path_i = i
                    push(path[i][0], "pose", k)
            elif k < 0:
                self._emit_tick(te, keyframe=kind != TICK)
            else:
                self._apply(kind, arms[k], te)

    def _apply(self, kind: str, a: ArmMotion, t: float) -> None:
        act = a.action
        assert act is not None
        j = act.target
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
            self._timeline.push(t + SNAP_BACK_S, "snap", a.k)
        elif act.failed:
            a.state = "idle"
            a.failed += 1
            self._log(t, a.name, tp.format_event("pick_failed", target=j, t=t, reason=act.reason))
        elif j < 0:  # a yield
            a.state, a.rest = "idle", act.q
            self._log(t, a.name, tp.format_event("yield_done", t=t))
        else:
            a.state, a.rest = "idle", act.q
            a.picks += 1
            self._set_apple(j, PICKED, t)
            self._log(t, a.name, tp.format_event("pick_done", target=j, t=t))
        self._send_status(a, t)

    # ------------------------------------------------------------------ messages

    def _stamp(self, ns: int) -> fm.Timestamp:
        if ns != self._ts_ns:
            sec, nsec = divmod(ns, 1_000_000_000)
            self._ts_ns, self._ts = ns, fm.Timestamp(sec=sec, nsec=nsec)
        return self._ts

    def _write_time(self, t: float, ns: int) -> None:
        """A message at ``t`` (``ns``) is next: write what is pending from before it first."""
        if self._tf_parts and ns > self._tf_ns:
            self._flush_tf()
        if self._scene_dirty_t is not None:
            self._flush_scene(t)
        if t > self._written_t:
            self._written_t = t
            if t >= self._flushed_t + self.flush_every_s:  # out to the file: a SIGKILL keeps it
                self._flushed_t = t
                self._out.flush()

    def _log(self, t: float, name: str, text: str, level: fm.LogLevel = _INFO) -> None:
        ns = _ns(t)
        self._write_time(t, ns)
        self._events(
            _LOG(timestamp=self._stamp(ns), level=level, message=text, name=name).encode(), ns
        )

    def _send_status(self, a: ArmMotion, t: float) -> None:
        """A's status at ``t``; when a number in it changes, first the previous status again."""
        lo, hi = a.zone()
        act = a.action
        busy = a.state in ("moving", "grasping", "holding")
        fields = (
            a.state,
            act.target if act is not None and busy and act.target >= 0 else "null",  # -1: a yield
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
        ns = _ns(t)
        self._write_time(t, ns)
        a.status, a.status_t = f, t
        # Formatted by hand (floats as reprs: exact, valid JSON): 3x faster than json.dumps.
        text = (
            f'{{"arm":"{a.name}","clock":{float(t)!r},"state":"{f[0]}","target":{f[1]},'
            f'"zone_lo":{f[2]!r},"zone_hi":{f[3]!r},"picks":{f[4]},'
            f'"busy_until":{f[5]!r},"failed":{f[6]}}}'
        )
        self._status[a.k](text.encode(), ns)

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
        ns = _ns(t)
        self._write_time(t, ns)
        self._episode(_dumps(d), ns)

    def _begin(self) -> None:
        d = self.instance.to_json()
        d["links"] = list(self.links)
        d["rail_axes"] = self.rails.tolist()
        self._instance(_dumps(d), _ns(0.0))
        self._urdf(_dumps({"data": self.urdf}), _ns(0.0))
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
        self._emit_tick(0.0, keyframe=True)  # tick 0 (the timeline hands out the rest)

    def _arm_tf(self, t: float, a: ArmMotion, q: Joints) -> None:
        """Arm ``a``'s changed frames at the instant ``t`` its motion starts, stops or snaps."""
        ns = _ns(t)
        self._write_time(t, ns)
        ts = self._stamp(ns)
        parts = a.frames(ts, q, full=False)
        if not parts:  # unchanged (a start from rest): resend its moving frames as the anchor
            a.sent = None
            parts = a.frames(ts, q, full=False)
        self._queue_tf(ns, parts)
        self._joints[a.k](_joint_states(ts, q), ns)

    def _queue_tf(self, ns: int, transforms: list[fm.FrameTransform]) -> None:
        """/tf at ``ns`` gets ``transforms``: one message per instant holds every arm's
        transforms (the arms' samples share instants), written once a later instant is."""
        if ns != self._tf_ns:
            self._flush_tf()
            self._tf_ns = ns
        self._tf_parts += transforms

    def _flush_tf(self) -> None:
        if self._tf_parts:
            self._tf(fm.FrameTransforms(transforms=self._tf_parts).encode(), self._tf_ns)
            self._tf_parts = []

    def _emit_tick(self, t: float, keyframe: bool) -> None:
        """/tf at ``t``: the frames of the arms in motion, or everything (and status) in a
        keyframe."""
        ns = _ns(t)
        ts = None
        sent = []
        for a in self._arms:
            if keyframe or a.moving[0] < t < a.moving[1]:
                if ts is None:
                    self._write_time(t, ns)
                    ts = self._stamp(ns)
                q = a.pose(t)
                self._queue_tf(ns, a.frames(ts, q, keyframe))
                sent.append((a.k, q))
        for k, q in sent:  # each arm's joints go out with its transforms
            self._joints[k](_joint_states(ts, q), ns)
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
        if self._tf_parts and ns > self._tf_ns:
            self._flush_tf()
        d = self._drawing
        bodies = d.static + self._apple_now + [d.route(a.k, a.home, a.route) for a in self._arms]
        self._scene(scene_update(self._stamp(ns), bodies), ns)


# --------------------------------------------------------------------------- drivers
