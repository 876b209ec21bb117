"""Where each arm's frames are at any time of a logged episode: its actions, its zone, its
joints, and the protobuf fields of its transforms.

Two kinds of motion. *Modelled* (analytic episodes, or a measured move given without a path):
the gripper goes in a straight line at the instance's velocity and the joints follow from the
closed-form IK. *Recorded* (PyBullet): the joints are the world's own samples
(:attr:`MeasuredMove.path`), drawn at their instants.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from marl_harvest import kinematics as kin
from marl_harvest.logging import topics as tp
from marl_harvest.logging import wire
from marl_harvest.physics.robot import ScaraParams

#: (rail, shoulder, elbow, wrist, finger_left, finger_right): one arm's joints.
Joints = tuple[float, float, float, float, float, float]
#: Finger opening drawn for modelled motion (the physics arm's open gripper).
MODEL_FINGER = ScaraParams().finger_open


@dataclass(frozen=True)
class MeasuredMove:
    """How a move ended when a backend measured it (PyBullet) instead of ``d / v + g``.

    A successful move reaches its target at ``arrive`` (the grasp begins) and ends at ``end``.
    A failed one (``failed_at`` set: the contact or the timeout) stands back where it began
    from ``failed_at`` on, its target free again, and ends at ``end`` (the penalty's end);
    ``reason`` is "collision" (``other_arm`` the arm it touched), "timeout", "truncated", ...
    """

    end: float
    arrive: float | None = None
    failed_at: float | None = None
    reason: str = "picked"
    other_arm: int | None = None
    #: The arm's joints as the physics sampled them, (t, joints) pairs in time order (the
    #: world's :class:`~marl_harvest.physics.world.MotionSample` fits); joints are rail,
    #: shoulder, elbow, wrist, finger_left, finger_right. Empty: modelled motion.
    path: Sequence[Any] = field(default=(), repr=False, compare=False)

    @property
    def failed(self) -> bool:
        return self.failed_at is not None


Point = tuple[float, float, float]


@dataclass
class Action:
    target: int
    start: float
    reach: float  # when the gripper would be at the target (arrival, or at the velocity)
    stop: float  # the motion towards the target ends: arrival, or the failure
    end: float
    p: Point
    q: Point
    failed: bool = False
    reason: str = "picked"
    other: int | None = None
    #: Recorded joints (t, joints) from the start to the end (a pick) or the failure.
    path: Sequence[Any] = ()

    @property
    def zone(self) -> tuple[float, float]:
        return min(self.p[2], self.q[2]), max(self.p[2], self.q[2])

    def heading(self, t: float) -> Point:
        """The gripper on its way to the target at ``t`` (straight line, constant speed)."""
        if t >= self.reach:
            return self.q
        f = (t - self.start) / (self.reach - self.start)
        p, q = self.p, self.q
        return (p[0] + (q[0] - p[0]) * f, p[1] + (q[1] - p[1]) * f, p[2] + (q[2] - p[2]) * f)


class ArmMotion:
    """What the recorder tracks of one arm: its last action and its state as emitted so far."""

    def __init__(
        self, k: int, home: Point, rail: tuple[float, float], links: tuple[float, float]
    ) -> None:
        self.k = k
        self.name = tp.arm_name(k)
        self.home = home
        self.rest = home  # where the arm stands when not moving
        self.rail = rail
        self.action: Action | None = None
        self.state = "idle"
        self.picks = 0
        self.waits = 0
        self.failed = 0
        self.collisions = 0
        self.route: list[int] = []  # targets started, in order
        self.moving = (0.0, 0.0)  # (start, stop) of the current motion: ticks inside it only
        self.links = links
        #: The joints last drawn from recorded motion (None: the motion is modelled).
        self.joints: Joints | None = None
        self.rest_joints: Joints | None = None  # where a failed recorded move is put back
        self.path_i = 0  # the recorded sample scheduled next
        self.sent: Joints | None = None  # the joints of the last transforms sent
        self.status: tuple[Any, ...] | None = None  # the fields of the last status sent
        self.status_t = -math.inf
        names = {f: tp.frame(k, f) for f in tp.FRAMES}
        parent = {f: names.get(p, p) for f, p in tp.FRAME_PARENTS.items()}
        self.prefix = {f: wire.frame_prefix(parent[f], names[f]) for f in tp.FRAMES}
        l1, l2 = links
        self.base_tail = self.prefix["base"] + translation((rail[0], rail[1], 0.0)) + IDENTITY
        self.tip_tail = self.prefix[tp.GRIPPER] + NO_TRANSLATION + IDENTITY
        self.forearm_translation = translation((l1, 0.0, 0.0))
        self.hand_translation = translation((l2, 0.0, 0.0))
        self._moving: dict[int, tuple[struct.Struct, tuple[bytes, ...]]] = {}  # by len(ts)

    def frames(self, ts: bytes, q: Joints, full: bool) -> bytes:
        """The arm's transforms at joints ``q`` as FrameTransforms entries (field ``transforms``,
        so the entries of several arms joined are one message): every frame (``full``), or those
        that changed since the arm's previous ``frames``; ``ts`` from
        :func:`~marl_harvest.logging.wire.timestamp_field`.

        Recorded motion moves every joint at every sample, so that case is one ``struct`` pack
        (:meth:`_moving_frames`); the bytes are those of :meth:`_frames_by_part` either way.
        """
        prev = self.sent
        self.sent = q
        z, sh, el, wr, fl, fr = q
        if (
            (
                full
                or prev is None
                or (
                    z != prev[0] and sh != prev[1] and el != prev[2] and wr != prev[3]
                    and fl != prev[4] and fr != prev[5]
                )
            )
            and z != 0.0 and fl != 0.0 and fr != 0.0
        ):  # fmt: skip
            s1, c1 = math.sin(sh / 2.0), math.cos(sh / 2.0)
            s2, c2 = math.sin(el / 2.0), math.cos(el / 2.0)
            s3, c3 = math.sin(wr / 2.0), math.cos(wr / 2.0)
            if s1 != 0.0 and c1 != 0.0 and s2 != 0.0 and c2 != 0.0 and s3 != 0.0 and c3 != 0.0:
                packed = self._moving_frames(ts, z, s1, c1, s2, c2, s3, c3, fl, -fr)
                if full:
                    return self._entry(ts, self.base_tail) + packed + self._entry(ts, self.tip_tail)
                return packed
        return b"".join([self._entry(ts, tail) for tail in self._frames_by_part(prev, q, full)])

    @staticmethod
    def _entry(ts: bytes, tail: bytes) -> bytes:
        """One FrameTransforms ``transforms`` entry: a FrameTransform of ``ts`` + ``tail``."""
        return _FTS_TAG + wire.varint(len(ts) + len(tail)) + ts + tail

    def _frames_by_part(self, prev: Joints | None, q: Joints, full: bool) -> list[bytes]:
        """The changed frames' FrameTransform bodies after their timestamp (any joint values)."""
        z, sh, el, wr, fl, fr = q
        pre = self.prefix
        out = []
        if full:
            out.append(self.base_tail)
        if full or prev is None or z != prev[0]:
            out.append(pre["carriage"] + carriage_translation(z) + IDENTITY)
        if full or prev is None or sh != prev[1]:
            out.append(pre["upper_arm"] + NO_TRANSLATION + yaw_rotation(sh))
        if full or prev is None or el != prev[2]:
            out.append(pre["forearm"] + self.forearm_translation + yaw_rotation(el))
        if full or prev is None or wr != prev[3]:
            out.append(pre["hand"] + self.hand_translation + yaw_rotation(wr))
        if full or prev is None or fl != prev[4]:
            out.append(pre["finger_left_link"] + finger_translation(fl) + IDENTITY)
        if full or prev is None or fr != prev[5]:
            out.append(pre["finger_right_link"] + finger_translation(-fr) + IDENTITY)
        if full:
            out.append(self.tip_tail)
        return out

    def _moving_frames(self, ts: bytes, *v: float) -> bytes:
        """The six moving frames, every value non-zero (no field left out), in one pack: per
        timestamp length, everything but the timestamp and the ten doubles is constant."""
        n = len(ts)
        plan = self._moving.get(n)
        if plan is None:
            plan = self._moving[n] = self._moving_plan(n)
        st, k = plan
        z, s1, c1, s2, c2, s3, c3, fl, fr = v
        return st.pack(
            k[0], ts, k[1], z, k[2], ts, k[3], s1, k[4], c1, k[5], ts, k[6], s2, k[4], c2,
            k[7], ts, k[8], s3, k[4], c3, k[9], ts, k[10], fl, k[11], ts, k[12], fr, k[13],
        )  # fmt: skip

    def _moving_plan(self, n: int) -> tuple[struct.Struct, tuple[bytes, ...]]:
        pre = self.prefix
        yaw = b"\x2a\x12\x19"  # rotation: 18 bytes, then field 3 (z), a double
        c = pre["carriage"] + b"\x22\x09\x19"
        u = pre["upper_arm"] + NO_TRANSLATION + yaw
        f = pre["forearm"] + self.forearm_translation + yaw
        h = pre["hand"] + self.hand_translation + yaw
        fl = pre["finger_left_link"] + b"\x22\x09\x11"
        fr = pre["finger_right_link"] + b"\x22\x09\x11"

        def head(mid: bytes, tail: int) -> bytes:  # the entry's tag and length
            return _FTS_TAG + wire.varint(n + len(mid) + tail)

        yaw_tail = 8 + 1 + 8  # s, the w tag, c
        fixed_tail = 8 + len(IDENTITY)
        k = (
            head(c, fixed_tail), c, IDENTITY + head(u, yaw_tail), u, b"\x21",
            head(f, yaw_tail), f, head(h, yaw_tail), h, head(fl, fixed_tail), fl,
            IDENTITY + head(fr, fixed_tail), fr, IDENTITY,
        )  # fmt: skip
        s = lambda b: f"{len(b)}s"  # noqa: E731
        t = f"{n}s"
        fmt = "<" + "".join(
            [
                s(k[0]), t, s(k[1]), "d", s(k[2]), t, s(k[3]), "d", s(k[4]), "d",
                s(k[5]), t, s(k[6]), "d", s(k[4]), "d", s(k[7]), t, s(k[8]), "d", s(k[4]), "d",
                s(k[9]), t, s(k[10]), "d", s(k[11]), t, s(k[12]), "d", s(k[13]),
            ]
        )  # fmt: skip
        return struct.Struct(fmt), k

    def pose(self, t: float) -> Joints:
        """The joints at ``t``: the latest recorded ones, or those of the modelled gripper."""
        if self.joints is not None:
            return self.joints
        return model_joints(self.gripper(t), self.rail, self.links)

    def gripper(self, t: float) -> Point:
        a = self.action
        if a is None or t <= a.start:
            return self.rest
        if t < a.stop:
            return a.heading(t)
        return self.rest if a.failed else a.q

    def zone(self) -> tuple[float, float]:
        if self.state in ("moving", "grasping", "holding") and self.action is not None:
            return self.action.zone
        z = float(self.rest[2])
        return z, z


def model_joints(g: Point, rail: tuple[float, float], links: tuple[float, float]) -> Joints:
    """Modelled joints with the grasp point at ``g``: the SCARA IK, the hand along world x."""
    sh, el = kin.scara_ik(g[0] - rail[0], g[1] - rail[1], *links)
    return (g[2], sh, el, -(sh + el), MODEL_FINGER, MODEL_FINGER)


_pack = struct.Struct("<d").pack
_FTS_TAG = wire.frame_transforms_tag()
IDENTITY = wire.length_delimited(5, wire.doubles((0.0, 0.0, 0.0, 1.0)))
NO_TRANSLATION = wire.length_delimited(4, b"")


def translation(v: tuple[float, float, float]) -> bytes:
    return wire.length_delimited(4, wire.doubles(v))


def carriage_translation(z: float) -> bytes:
    return b"\x22\x09\x19" + _pack(z) if z != 0.0 else NO_TRANSLATION


def finger_translation(y: float) -> bytes:
    """(0, y, 0): a finger slides along the hand's y axis."""
    return b"\x22\x09\x11" + _pack(y) if y != 0.0 else NO_TRANSLATION


_YAW = struct.Struct("<BBBdBd").pack  # rotation field: quaternion (0, 0, sin, cos) of a yaw


def yaw_rotation(angle: float) -> bytes:
    """The rotation field of a turn by ``angle`` about z: quaternion (0, 0, sin, cos)."""
    s, c = math.sin(angle / 2.0), math.cos(angle / 2.0)
    if s != 0.0 and c != 0.0:
        return _YAW(0x2A, 18, 0x19, s, 0x21, c)
    return wire.length_delimited(5, wire.doubles((0.0, 0.0, s, c)))  # zeros left out
