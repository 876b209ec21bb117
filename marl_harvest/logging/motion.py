"""Where each arm's frames are at any time of a logged episode: its actions, its zone, its
joints, and its transforms (the Foxglove SDK's message classes).

Two kinds of motion. *Modelled* (analytic episodes, or a measured move given without a path):
the gripper goes in a straight line at the instance's velocity and the joints follow from the
closed-form IK. *Recorded* (PyBullet): the joints are the world's own samples
(:attr:`MeasuredMove.path`), drawn at their instants.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from foxglove import messages as fm

from marl_harvest import kinematics as kin
from marl_harvest.logging import topics as tp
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
        #: (parent_frame_id, child_frame_id) of each of the arm's frames.
        self.ids = {f: (parent[f], names[f]) for f in tp.FRAMES}
        l1, l2 = links
        self.base_translation = fm.Vector3(x=rail[0], y=rail[1])
        self.forearm_translation = fm.Vector3(x=l1)
        self.hand_translation = fm.Vector3(x=l2)

    def frames(self, stamp: fm.Timestamp, q: Joints, full: bool) -> list[fm.FrameTransform]:
        """The arm's transforms at joints ``q``, stamped ``stamp``: every frame (``full``), or
        those that changed since the arm's previous ``frames`` (the transforms of several arms
        at one instant go out as one FrameTransforms message)."""
        prev = self.sent
        self.sent = q
        z, sh, el, wr, fl, fr = q
        ids, out = self.ids, []

        def tf(frame: str, translation: fm.Vector3, rotation: fm.Quaternion) -> None:
            parent, child = ids[frame]
            out.append(_FT(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                           translation=translation, rotation=rotation))  # fmt: skip

        if full:
            tf("base", self.base_translation, IDENTITY)
        if full or prev is None or z != prev[0]:
            tf("carriage", _V3(z=z), IDENTITY)
        if full or prev is None or sh != prev[1]:
            tf("upper_arm", NO_TRANSLATION, yaw_rotation(sh))
        if full or prev is None or el != prev[2]:
            tf("forearm", self.forearm_translation, yaw_rotation(el))
        if full or prev is None or wr != prev[3]:
            tf("hand", self.hand_translation, yaw_rotation(wr))
        if full or prev is None or fl != prev[4]:
            tf("finger_left_link", _V3(y=fl), IDENTITY)
        if full or prev is None or fr != prev[5]:
            tf("finger_right_link", _V3(y=-fr), IDENTITY)
        if full:
            tf(tp.GRIPPER, NO_TRANSLATION, IDENTITY)
        return out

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


_FT, _V3, _Q = fm.FrameTransform, fm.Vector3, fm.Quaternion
IDENTITY = fm.Quaternion(w=1.0)
#: A frame at its parent's origin (the translation field present, all zeros).
NO_TRANSLATION = fm.Vector3()


def yaw_rotation(angle: float) -> fm.Quaternion:
    """A turn by ``angle`` about z: the quaternion (0, 0, sin, cos) of half the angle."""
    return _Q(z=math.sin(angle / 2.0), w=math.cos(angle / 2.0))
