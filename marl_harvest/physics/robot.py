"""One SCARA arm on a vertical rail, as a URDF generated from a few parameters.

The arm is the one the analytic model and the logs assume (:mod:`marl_harvest.kinematics`):
a carriage on a vertical prismatic ``rail``, a horizontal two-link arm (``shoulder`` and
``elbow`` turn about the vertical axis), a ``wrist`` that turns the gripper about the vertical
axis, and a two-finger gripper whose ``gripper`` tip link is the grasp point. All links lie in
the horizontal plane of the carriage, so the rail joint's value *is* the grasp point's height
and the planar closed-form IK of the kinematics module applies unchanged; the grasp point sits
on the wrist axis (the fingers straddle it), so the wrist angle only orients the gripper.

The rail column is drawn but has no collision shape, so no arm can ever be blocked by a column;
every moving link (carriage, both links, hand, fingers) has one, for the world's arm-vs-arm
distance check. The URDF is a string; :func:`load_scara` writes it to a temporary file that is
removed again once pybullet has read it.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, replace

#: The joints every generated arm has, in URDF order (look pybullet's indices up by name).
JOINTS = ("rail", "shoulder", "elbow", "wrist", "finger_left", "finger_right", "gripper")
#: The links, in the same order (link ``i`` is the child of joint ``i``).
LINKS = (
    "carriage",
    "upper_arm",
    "forearm",
    "hand",
    "finger_left_link",
    "finger_right_link",
    "gripper_tip",
)

Range = tuple[float, float]


@dataclass(frozen=True)
class ScaraParams:
    """The physical arm: geometry, joint ranges, speed and force limits.

    ``l1``/``l2`` of None take the instance's equal links (the world computes them with
    :func:`marl_harvest.kinematics.link_lengths`, from the rail axes). Velocities are
    the motors' ``maxVelocity`` in position control (m/s for the rail and fingers, rad/s for
    the revolute joints); forces are their ``force`` limits (N, N m).
    """

    l1: float | None = None
    l2: float | None = None
    #: Radius of the capsule links (the arm is 2 * link_radius thick vertically).
    link_radius: float = 0.02
    #: The rail joint's range: the heights the grasp point can reach (m).
    rail_range: Range = (0.0, 2.0)
    shoulder_range: Range = (-math.pi, math.pi)
    elbow_range: Range = (-math.pi, math.pi)
    wrist_range: Range = (-math.pi, math.pi)
    rail_velocity: float = 1.0
    shoulder_velocity: float = 2.0
    elbow_velocity: float = 2.5
    wrist_velocity: float = 5.0
    finger_velocity: float = 0.2
    rail_force: float = 2000.0
    shoulder_force: float = 500.0
    elbow_force: float = 300.0
    wrist_force: float = 50.0
    finger_force: float = 50.0
    #: Distance between neighbouring rail axes (m), along x.
    rail_spacing: float = 0.2
    #: Visual rail column radius; the carriage is a cube of side ``carriage_size``.
    column_radius: float = 0.03
    carriage_size: float = 0.08
    #: Each finger's distance from the grasp point's centre line, open and closed (m).
    finger_open: float = 0.05
    finger_closed: float = 0.04
    finger_length: float = 0.08
    #: Masses (kg) of the carriage, the two links and the hand.
    masses: tuple[float, float, float, float] = (2.0, 1.5, 1.0, 0.3)

    def __post_init__(self) -> None:
        for name in ("l1", "l2"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0 or None, got {v}")
        positive = (
            "link_radius",
            "rail_velocity",
            "shoulder_velocity",
            "elbow_velocity",
            "wrist_velocity",
            "finger_velocity",
            "rail_force",
            "shoulder_force",
            "elbow_force",
            "wrist_force",
            "finger_force",
            "rail_spacing",
            "column_radius",
            "carriage_size",
            "finger_length",
        )
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        for name in ("rail_range", "shoulder_range", "elbow_range", "wrist_range"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)}")
        if not 0 <= self.finger_closed <= self.finger_open:
            raise ValueError(
                f"need 0 <= finger_closed <= finger_open, got {self.finger_closed}, "
                f"{self.finger_open}"
            )
        if self.carriage_size >= self.rail_spacing:
            raise ValueError(
                f"carriage_size {self.carriage_size} must be below rail_spacing "
                f"{self.rail_spacing}: neighbouring carriages would overlap"
            )
        if len(self.masses) != 4 or min(self.masses) <= 0:
            raise ValueError(f"masses must be 4 positive numbers, got {self.masses}")

    @property
    def velocities(self) -> tuple[float, ...]:
        """Max velocity per actuated joint, in :data:`JOINTS` order (without ``gripper``)."""
        f = self.finger_velocity
        return (
            self.rail_velocity,
            self.shoulder_velocity,
            self.elbow_velocity,
            self.wrist_velocity,
            f,
            f,
        )

    @property
    def forces(self) -> tuple[float, ...]:
        """Max force per actuated joint, in :data:`JOINTS` order (without ``gripper``)."""
        f = self.finger_force
        return self.rail_force, self.shoulder_force, self.elbow_force, self.wrist_force, f, f

    def with_links(self, l1: float, l2: float) -> ScaraParams:
        """A copy with the link lengths filled in (for the instance-dependent default)."""
        return replace(self, l1=l1, l2=l2)


def _f(x: float) -> str:
    return repr(float(x))


def _inertial(mass: float, sx: float, sy: float, sz: float, x: float = 0.0) -> str:
    """A solid box's inertia about its centre, placed at (x, 0, 0)."""
    ixx, iyy, izz = (mass * (b * b + c * c) / 12.0 for b, c in ((sy, sz), (sx, sz), (sx, sy)))
    return (
        f'<inertial><origin xyz="{_f(x)} 0 0"/><mass value="{_f(mass)}"/>'
        f'<inertia ixx="{_f(ixx)}" iyy="{_f(iyy)}" izz="{_f(izz)}" ixy="0" ixz="0" iyz="0"/>'
        "</inertial>"
    )


def _geom(kind: str, geometry: str, xyz: str, rpy: str = "0 0 0", colour: str = "") -> str:
    tag = colour.replace(" ", "_").replace(".", "p")
    mat = f'<material name="c_{tag}"><color rgba="{colour}"/></material>'
    return (
        f'<{kind}><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{geometry}</geometry>'
        f"{mat if kind == 'visual' else ''}</{kind}>"
    )


def _both(geometry: str, xyz: str, rpy: str = "0 0 0", colour: str = "0.6 0.6 0.6 1") -> str:
    return _geom("visual", geometry, xyz, rpy, colour) + _geom("collision", geometry, xyz, rpy)


def _joint(
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: str,
    axis: str = "0 0 1",
    limits: tuple[float, float, float, float] | None = None,
) -> str:
    lim = ""
    if limits is not None:
        lo, hi, effort, vel = limits
        lim = (
            f'<limit lower="{_f(lo)}" upper="{_f(hi)}" effort="{_f(effort)}" velocity="{_f(vel)}"/>'
        )
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{xyz}" rpy="0 0 0"/><axis xyz="{axis}"/>{lim}</joint>'
    )


def scara_urdf(params: ScaraParams, name: str = "scara") -> str:
    """The URDF text of one arm; the base frame is the rail's foot (the rail axis at z = 0).

    ``params.l1`` and ``params.l2`` must be set (see :meth:`ScaraParams.with_links`).
    """
    if params.l1 is None or params.l2 is None:
        raise ValueError("scara_urdf needs the link lengths l1 and l2 (ScaraParams.with_links)")
    p, l1, l2, r = params, float(params.l1), float(params.l2), params.link_radius
    lo, hi = p.rail_range
    col_len = hi - lo + p.carriage_size
    c, fl, fo = p.carriage_size, p.finger_length, p.finger_open
    m_car, m_up, m_fore, m_hand = p.masses
    t = 2 * r  # vertical thickness of the arm
    palm = (0.03, 2 * fo + 0.02, t)
    half_pi = _f(math.pi / 2)
    links = [
        # Base: the rail column, drawn only (nothing can hit it).
        '<link name="base"><inertial><mass value="0"/>'
        '<inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial>'
        + _geom(
            "visual",
            f'<cylinder radius="{_f(p.column_radius)}" length="{_f(col_len)}"/>',
            f"0 0 {_f((lo + hi) / 2)}",
            colour="0.3 0.3 0.35 1",
        )
        + "</link>",
        '<link name="carriage">'
        + _inertial(m_car, c, c, c)
        + _both(f'<box size="{_f(c)} {_f(c)} {_f(c)}"/>', "0 0 0", colour="0.2 0.4 0.8 1")
        + "</link>",
        '<link name="upper_arm">'
        + _inertial(m_up, l1, t, t, l1 / 2)
        + _both(
            f'<capsule radius="{_f(r)}" length="{_f(l1)}"/>',
            f"{_f(l1 / 2)} 0 0",
            f"0 {half_pi} 0",
            "0.85 0.55 0.1 1",
        )
        + "</link>",
        '<link name="forearm">'
        + _inertial(m_fore, l2, t, t, l2 / 2)
        + _both(
            f'<capsule radius="{_f(r)}" length="{_f(l2)}"/>',
            f"{_f(l2 / 2)} 0 0",
            f"0 {half_pi} 0",
            "0.9 0.7 0.2 1",
        )
        + "</link>",
        '<link name="hand">'
        + _inertial(m_hand, *palm, -(fl / 2 + palm[0] / 2))
        + _both(
            f'<box size="{_f(palm[0])} {_f(palm[1])} {_f(palm[2])}"/>',
            f"{_f(-(fl / 2 + palm[0] / 2))} 0 0",
            colour="0.25 0.25 0.25 1",
        )
        + "</link>",
    ]
    for side, sign in (("left", 1.0), ("right", -1.0)):
        links.append(
            f'<link name="finger_{side}_link">'
            + _inertial(0.05, fl, 0.01, t)
            + _both(
                f'<box size="{_f(fl)} 0.01 {_f(t)}"/>',
                f"0 {_f(sign * 0.005)} 0",
                colour="0.15 0.15 0.15 1",
            )
            + "</link>"
        )
    links.append(
        '<link name="gripper_tip"><inertial><mass value="0.001"/>'
        '<inertia ixx="1e-7" iyy="1e-7" izz="1e-7" ixy="0" ixz="0" iyz="0"/></inertial></link>'
    )
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}">\n'
        + "\n".join(links + _scara_joints(p, l1, l2))
        + "\n</robot>\n"
    )


def _scara_joints(p: ScaraParams, l1: float, l2: float) -> list[str]:
    """The joints of :func:`scara_urdf`: rail, shoulder, elbow, wrist, fingers, gripper tip."""
    lo, hi = p.rail_range
    fo = p.finger_open
    vel, frc = p.velocities, p.forces
    return [
        _joint("rail", "prismatic", "base", "carriage", "0 0 0", "0 0 1", (lo, hi, frc[0], vel[0])),
        _joint(
            "shoulder",
            "revolute",
            "carriage",
            "upper_arm",
            "0 0 0",
            "0 0 1",
            (*p.shoulder_range, frc[1], vel[1]),
        ),
        _joint(
            "elbow",
            "revolute",
            "upper_arm",
            "forearm",
            f"{_f(l1)} 0 0",
            "0 0 1",
            (*p.elbow_range, frc[2], vel[2]),
        ),
        _joint(
            "wrist",
            "revolute",
            "forearm",
            "hand",
            f"{_f(l2)} 0 0",
            "0 0 1",
            (*p.wrist_range, frc[3], vel[3]),
        ),
        _joint(
            "finger_left",
            "prismatic",
            "hand",
            "finger_left_link",
            "0 0 0",
            "0 1 0",
            (0.0, fo, frc[4], vel[4]),
        ),
        _joint(
            "finger_right",
            "prismatic",
            "hand",
            "finger_right_link",
            "0 0 0",
            "0 -1 0",
            (0.0, fo, frc[5], vel[5]),
        ),
        _joint("gripper", "fixed", "hand", "gripper_tip", "0 0 0"),
    ]


def load_scara(
    client: int,
    params: ScaraParams,
    base_position: tuple[float, float, float],
    name: str = "scara",
    flags: int = 0,
) -> int:
    """Load :func:`scara_urdf` into pybullet client ``client`` with a fixed base; return its id.

    The URDF goes through a temporary file (pybullet reads URDFs only from disk), removed again
    whatever happens.
    """
    from marl_harvest.physics.quiet import import_pybullet

    pb = import_pybullet()

    fd, path = tempfile.mkstemp(suffix=".urdf", prefix=f"{name}_")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(scara_urdf(params, name))
        return pb.loadURDF(
            path,
            basePosition=base_position,
            useFixedBase=True,
            flags=flags,
            physicsClientId=client,
        )
    finally:
        os.unlink(path)
