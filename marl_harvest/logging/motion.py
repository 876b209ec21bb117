"""Where each arm's frames are at any time of a logged episode: its actions, its zone, its
gripper's path, and the protobuf fields of its transforms."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

from marl_harvest.logging import topics as tp
from marl_harvest.logging import wire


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
        self.sent: tuple[float, float, float] | None = None  # (z, shoulder, elbow) last sent
        self.status: tuple[Any, ...] | None = None  # the fields of the last status sent
        self.status_t = -math.inf
        names = [tp.frame(k, f) for f in tp.FRAMES]
        parents = [tp.WORLD, *names[:-1]]
        self.prefix = [wire.frame_prefix(a, b) for a, b in zip(parents, names, strict=True)]
        l1, l2 = links
        self.base_tail = self.prefix[0] + translation((rail[0], rail[1], 0.0)) + IDENTITY
        self.elbow_translation = translation((l1, 0.0, 0.0))
        self.gripper_translation = translation((l2, 0.0, 0.0))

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


_pack = struct.Struct("<d").pack
IDENTITY = wire.length_delimited(5, wire.doubles((0.0, 0.0, 0.0, 1.0)))
NO_TRANSLATION = wire.length_delimited(4, b"")


def translation(v: tuple[float, float, float]) -> bytes:
    return wire.length_delimited(4, wire.doubles(v))


def carriage_translation(z: float) -> bytes:
    return b"\x22\x09\x19" + _pack(z) if z != 0.0 else NO_TRANSLATION


_YAW = struct.Struct("<BBBdBd").pack  # rotation field: quaternion (0, 0, sin, cos) of a yaw


def yaw_rotation(angle: float) -> bytes:
    """The rotation field of a turn by ``angle`` about z: quaternion (0, 0, sin, cos)."""
    s, c = math.sin(angle / 2.0), math.cos(angle / 2.0)
    if s != 0.0 and c != 0.0:
        return _YAW(0x2A, 18, 0x19, s, 0x21, c)
    return wire.length_delimited(5, wire.doubles((0.0, 0.0, s, c)))  # zeros left out
