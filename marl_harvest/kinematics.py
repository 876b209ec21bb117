"""SCARA geometry shared by the logs and the PyBullet world: link lengths and a 2-link planar IK.

The logs also draw the analytic motion from it: linear moves and a still grasp.

The analytic backend only knows that an action from ``p`` to ``q`` takes ``|p - q| / v + g``
seconds. To draw it, the gripper (and with it the rail carriage's height) moves in a straight
line at speed ``v`` from ``p`` to ``q`` for ``|p - q| / v`` seconds, then holds still at ``q``
for the grasp time ``g``.

The SCARA arm turns in the horizontal plane about its rail's axis (the home's x, y): a
shoulder link ``l1`` and an elbow link ``l2``. Both links have the same length
``L = ceil(1.05 * r_max / 2 / 5 cm) * 5 cm``, where ``r_max`` is the largest horizontal distance
from any rail axis to any target of the instance, so every target is reachable by every arm
(reach ``0 .. 2L``: equal links also reach the rail axis itself, where the homes are). The elbow
always bends the same way (positive elbow angle), so the arm never flips between solutions.
For the tree scenario (rails at y = -0.3, apples up to 1.14 m away) this gives L = 0.6 m.
"""

from __future__ import annotations

import math

import numpy as np

from marl_harvest.problem import Instance

LINK_STEP = 0.05


def link_lengths(inst: Instance) -> tuple[float, float]:
    """(l1, l2): equal links long enough for every target of the instance (see module doc)."""
    r = 0.0
    for home in inst.homes:
        d = inst.targets[:, :2] - home[:2]
        r = max(r, float(np.max(np.hypot(d[:, 0], d[:, 1]))))
    steps = max(1, math.ceil(round(1.05 * r / 2 / LINK_STEP, 9)))
    length = round(steps * LINK_STEP, 9)
    return length, length


def scara_ik(dx: float, dy: float, l1: float, l2: float) -> tuple[float, float]:
    """(shoulder, elbow) angles in radians that put the gripper at (dx, dy) from the axis.

    Out-of-reach points are clamped to the nearest reachable radius.
    """
    r2 = dx * dx + dy * dy
    c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    c2 = min(1.0, max(-1.0, c2))
    elbow = math.acos(c2)
    shoulder = math.atan2(dy, dx) - math.atan2(l2 * math.sin(elbow), l1 + l2 * c2)
    return shoulder, elbow


def scara_fk(shoulder: float, elbow: float, l1: float, l2: float) -> tuple[float, float]:
    """The gripper's (dx, dy) from the axis for the given joint angles (the inverse of IK)."""
    return (
        l1 * math.cos(shoulder) + l2 * math.cos(shoulder + elbow),
        l1 * math.sin(shoulder) + l2 * math.sin(shoulder + elbow),
    )
