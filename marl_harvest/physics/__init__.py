"""A pybullet world that executes harvesting moves physically (see :mod:`.world`).

:class:`PhysicsWorld` runs the moves it is told to and reports how they ended; the harvesting
rules stay in :mod:`marl_harvest.sim`. :func:`calibrate` fits the analytic ``d / v + g`` to it.
Needs ``pybullet``.
"""

from marl_harvest.physics.calibrate import Calibration, calibrate, fit_duration
from marl_harvest.physics.robot import JOINTS, ScaraParams, load_scara, scara_urdf
from marl_harvest.physics.world import MotionSample, MoveResult, PhysicsConfig, PhysicsWorld

__all__ = [
    "JOINTS",
    "Calibration",
    "MotionSample",
    "MoveResult",
    "PhysicsConfig",
    "PhysicsWorld",
    "ScaraParams",
    "calibrate",
    "fit_duration",
    "load_scara",
    "scara_urdf",
]
