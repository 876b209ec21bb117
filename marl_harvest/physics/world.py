"""A PyBullet world that executes harvesting moves physically and reports what happened.

It holds no harvesting rules (who acts, masks, waiting: :mod:`marl_harvest.sim.simulator`);
it runs the moves it is given and says when each ended, and whether it failed.

* **Arms.** One SCARA arm per instance arm (:mod:`marl_harvest.physics.robot`): a prismatic
  rail, shoulder, elbow and wrist about the vertical axis, a two-finger gripper whose tip link
  is the grasp point. Rail ``k`` stands at ``x = home_x + (k - (m - 1) / 2) * rail_spacing``;
  the link lengths default to :func:`~marl_harvest.kinematics.link_lengths` of the instance
  with its homes moved onto the rails, so every target is reachable from every rail.
* **Motion.** Joint position control with velocity and force limits, targets from the
  closed-form IK of :mod:`marl_harvest.kinematics`, in three phases: *approach* (to a
  pre-grasp point short of the apple, radially outwards as a SCARA reaches), *grasp* (to the
  apple), *dwell* (fingers close, hold ``dwell`` seconds; then the apple is removed). Angle
  targets are the 2-pi equivalents nearest the current angle, so no arm turns the long way.
* **Collisions.** Only link against link of two different arms counts, checked every step
  with ``getClosestPoints`` at ``PhysicsConfig.contact_distance`` (0: the links' surfaces
  touch; pairs whose rail heights are too far apart to touch are skipped). The instance's
  margin plays no part here: it is the rule's clearance between heights (docs/rules.md §4).
  Contacts never act on the dynamics: the world decides what they mean. An arm in an active
  move that touches another fails (``"collision with arm_j"``), is put back to the pose where
  its move began, and its failed move ends at ``contact time + collision_penalty``. The arms
  have thickness, so two arms whose reaches overlap horizontally touch when their heights
  differ by less than about a link's thickness: a legal plan with ``margin = 0`` can fail
  here (hence ``PhysicsConfig.rule_margin``).
* **Nothing else collides.** Apples, the tree and the rail columns are visual only, created at
  the first :meth:`PhysicsWorld.render` (passive bodies still cost PyBullet time every step).
* **Reach.** ``reachable`` (m, n) says which arm reaches which apple (horizontal distance,
  rail range, joint ranges). Construction raises :class:`HarvestError` naming the apples out
  of reach, an arm whose home is out of reach, or two arms touching at their homes.
* **Time.** A fixed step (1/240 s by default), ``time = steps * time_step``. Every
  :class:`MoveResult` of :meth:`PhysicsWorld.advance` ends at a step. A move still active
  ``move_timeout`` seconds after it began fails with ``"timeout"``. The real-time factor is
  measured by ``benchmarks/bench_physics.py`` (README, "Physics").
* **Determinism.** Own ``DIRECT`` client, fixed step, ``deterministicOverlappingPairs=1``,
  sleeping off, no randomness: two worlds driven with the same calls give bit-identical results.

A failed move ends where it began, as :meth:`marl_harvest.sim.HarvestSim.finish` expects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import NamedTuple

import numpy as np

from marl_harvest.errors import HarvestError
from marl_harvest.kinematics import link_lengths, scara_ik
from marl_harvest.physics.quiet import import_pybullet
from marl_harvest.physics.robot import JOINTS, ScaraParams, load_scara
from marl_harvest.problem import Instance

pb = import_pybullet()

TWO_PI = 2.0 * math.pi
#: Slack (m) added to the vertical no-contact bound before skipping a pair's distance query.
Z_SLACK = 0.005
_ACTUATED = JOINTS[:-1]  # rail, shoulder, elbow, wrist, finger_left, finger_right


@dataclass(frozen=True)
class PhysicsConfig:
    """How the world runs; every field has a default that suits the tree scenario."""

    #: Physics time step (s). 1/240 is pybullet's default and its most stable choice.
    time_step: float = 1.0 / 240.0
    #: Constraint solver iterations per step (pybullet's default is 50).
    solver_iterations: int = 50
    gravity: float = 9.81
    #: Distance between neighbouring rail axes (m); None takes ``robot.rail_spacing``.
    rail_spacing: float | None = None
    #: The tip must be this close to the apple (m) for the grasp to start.
    reach_tolerance: float = 0.01
    #: The approach phase ends when the tip is this close to the pre-grasp point (m).
    pregrasp_tolerance: float = 0.02
    #: How far short of the apple the pre-grasp point is, along the approach direction (m).
    pregrasp_offset: float = 0.05
    #: How long the closed gripper holds the apple (s); None takes the instance's grasp_time.
    dwell: float | None = None
    #: A colliding arm is busy this long after the contact (s) before its failed move ends.
    collision_penalty: float = 1.0
    #: A move still active this long after it began fails with reason "timeout" (s).
    move_timeout: float = 30.0
    #: Arm-vs-arm surface distance (m) at or below which two arms are in contact (0: touching).
    #: Not the instance's margin: that is a clearance between the rule's zones (grasp-point
    #: heights), while this is measured between the links' surfaces, which are thick. Keeping
    #: zones ``margin`` apart leaves the surfaces only ``margin - thickness`` apart, so using the
    #: margin here would call every close but legal pass a collision.
    contact_distance: float = 0.0
    #: When True, any (arm, apple) pair out of reach is an error at construction; when False,
    #: only apples no arm can reach are, and :meth:`PhysicsWorld.begin` refuses the others.
    require_all_reachable: bool = True
    #: Add the apples and skeleton (visual-only bodies) at construction rather than at the first
    #: :meth:`PhysicsWorld.render`: they take no part in the physics but passive bodies still
    #: cost pybullet time every step (about 70 bodies almost double a 2-arm step).
    eager_visuals: bool = False
    #: Hz of simulated time at which the joints and grasp point of every arm in a move are
    #: sampled (:attr:`MoveResult.path`, what an episode log draws); 0 samples nothing.
    motion_rate: float = 30.0
    #: Radius of the apple spheres (visual only, m).
    apple_radius: float = 0.04
    #: Radius of the tree skeleton's cylinders (visual only, m).
    branch_radius: float = 0.015
    robot: ScaraParams = field(default_factory=ScaraParams)
    #: The margin (m) the analytic rule's safety mask keeps between arms in this world (used by
    #: :class:`marl_harvest.backends.pybullet.PhysicsEpisode`; the instance's margin if larger).
    #: the rule's zones are heights without thickness, the links are not: measured with
    #: nearest_neighbour on 10 tree episodes (seed 0), margin 0 gave 24 collisions, 0.045
    #: gave 6 and 0.06 none (the links are 0.04 m thick, the fingers add a little).
    rule_margin: float = 0.06

    def __post_init__(self) -> None:
        for name in ("time_step", "reach_tolerance", "pregrasp_tolerance", "move_timeout"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        for name in (
            "pregrasp_offset",
            "collision_penalty",
            "gravity",
            "apple_radius",
            "branch_radius",
            "motion_rate",
            "contact_distance",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        for name in ("rail_spacing", "dwell"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 or None, got {v}")
        if self.rail_spacing is not None and self.rail_spacing <= 0:
            raise ValueError(f"rail_spacing must be > 0, got {self.rail_spacing}")
        if self.solver_iterations < 1:
            raise ValueError(f"solver_iterations must be >= 1, got {self.solver_iterations}")


class MotionSample(NamedTuple):
    """One arm at one physics step, as PyBullet had it (what a log's /tf is drawn from)."""

    t: float
    #: Actuated joints: rail (m), shoulder, elbow, wrist (rad), finger_left, finger_right (m).
    joints: tuple[float, ...]
    #: World position of the grasp point (the ``gripper_tip`` link's frame).
    tip: tuple[float, float, float]


@dataclass(frozen=True)
class MoveResult:
    """One finished move: ``failed`` with ``reason`` ("collision with arm_j", "timeout"), or
    ``reason == "picked"``; ``other_arm`` is the arm it hit. ``end`` is the world time then.

    The world says when things happened, so nobody re-derives it: ``arrive`` is the step the
    grasp began (a pick), ``failed_at`` the step of the contact or the timeout (a failure; the
    arm stands back at its start pose from then on). ``path``: the arm sampled at
    ``PhysicsConfig.motion_rate`` from the start to the end, plus the start, the arrival, the
    contact pose (before the arm is put back) and the end.
    """

    arm: int
    target: int
    start: float
    end: float
    failed: bool
    reason: str
    other_arm: int | None = None
    arrive: float | None = None
    failed_at: float | None = None
    path: tuple[MotionSample, ...] = field(default=(), repr=False, compare=False)

    @property
    def duration(self) -> float:
        return self.end - self.start


_APPROACH, _GRASP, _DWELL, _HOLD = 1, 2, 3, 4  # _HOLD: failed, back at the start, waiting


@dataclass
class _Move:
    arm: int
    target: int
    start: float
    start_q: tuple[float, ...]  # actuated joints at the start
    pre_point: tuple[float, float, float]
    grasp_point: tuple[float, float, float]
    grasp_q: tuple[float, ...]
    phase: int = _APPROACH
    until: float = math.inf  # end of the dwell, or of the hold after a failure
    reason: str = ""
    other: int | None = None
    arrive: float | None = None
    failed_at: float | None = None
    path: list[MotionSample] = field(default_factory=list)
    grasp_fails: bool = False  # an injected failed grasp (docs/rules.md §8)

    def result(self, end: float, failed: bool, reason: str, other: int | None) -> MoveResult:
        return MoveResult(
            self.arm, self.target, self.start, end, failed, reason, other,
            self.arrive, self.failed_at, tuple(self.path),
        )  # fmt: skip


def _nearest_equivalent(angle: float, current: float, lo: float, hi: float) -> float | None:
    """The angle + 2 pi k closest to ``current`` inside [lo, hi] (None when there is none)."""
    best = None
    for k in range(math.floor((lo - angle) / TWO_PI), math.ceil((hi - angle) / TWO_PI) + 1):
        a = angle + k * TWO_PI
        if lo - 1e-9 <= a <= hi + 1e-9 and (best is None or abs(a - current) < abs(best - current)):
            best = a
    return None if best is None else min(hi, max(lo, best))


class PhysicsWorld:
    """The instance's arms, apples and tree in a headless pybullet world (see module doc)."""

    def __init__(
        self,
        instance: Instance,
        config: PhysicsConfig | None = None,
        skeleton: np.ndarray | None = None,
    ) -> None:
        self.instance = instance
        self.config = cfg = PhysicsConfig() if config is None else config
        self.client: int | None = None
        m, n = instance.n_arms, instance.n_targets
        self.n_arms, self.n_targets = m, n
        #: Surface distance (m) at or below which two arms touch (see ``PhysicsConfig``).
        self.contact_distance = float(cfg.contact_distance)
        self.dwell = float(instance.grasp_time if cfg.dwell is None else cfg.dwell)
        spacing = cfg.robot.rail_spacing if cfg.rail_spacing is None else cfg.rail_spacing
        offsets = (np.arange(m) - (m - 1) / 2.0) * spacing
        #: (m, 2) rail axes in the horizontal plane.
        self.rail_axes = np.stack([instance.homes[:, 0] + offsets, instance.homes[:, 1]], 1)
        robot = cfg.robot
        if robot.l1 is None or robot.l2 is None:
            on_rails = np.column_stack([self.rail_axes, instance.homes[:, 2]])
            l1, l2 = link_lengths(replace(instance, homes=on_rails))
            robot = robot.with_links(robot.l1 or l1, robot.l2 or l2)
        self.robot: ScaraParams = robot
        self.l1, self.l2 = float(robot.l1), float(robot.l2)  # type: ignore[arg-type]
        self.reach = (abs(self.l1 - self.l2), self.l1 + self.l2)
        #: (m, n) bool: arm k can reach apple j (IK radius, rail range, joint ranges).
        self.reachable = np.array(
            [[self._ik(k, tuple(q), None) is not None for q in instance.targets] for k in range(m)],
            dtype=bool,
        ).reshape(m, n)
        self._check_reach()
        skeleton = instance.skeleton if skeleton is None else skeleton
        self.skeleton = None if skeleton is None else np.asarray(skeleton, float).reshape(-1, 2, 3)

        self.client = pb.connect(pb.DIRECT)
        try:
            self._build()
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- set-up helpers

    def _build(self) -> None:
        """Everything in the pybullet client: settings, arms at their homes, visuals."""
        c, cfg, robot, instance = self.client, self.config, self.robot, self.instance
        m = self.n_arms
        pb.resetSimulation(physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step,
            numSolverIterations=cfg.solver_iterations,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        pb.setGravity(0.0, 0.0, -cfg.gravity, physicsClientId=c)
        self.bodies: list[int] = []
        for k in range(m):
            x, y = self.rail_axes[k]
            self.bodies.append(load_scara(c, robot, (float(x), float(y), 0.0), f"arm_{k}"))
        names = [
            pb.getJointInfo(self.bodies[0], j, physicsClientId=c)[1].decode()
            for j in range(pb.getNumJoints(self.bodies[0], physicsClientId=c))
        ]
        self._j = [names.index(nm) for nm in _ACTUATED]
        self._tip_link = names.index("gripper")
        self._rail = self._j[0]
        for b in self.bodies:
            for link in range(-1, len(names)):
                pb.changeDynamics(
                    b,
                    link,
                    activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING,
                    linearDamping=0.0,
                    angularDamping=0.0,
                    physicsClientId=c,
                )
        # Contacts are the world's to judge, not the solver's: no link takes part in the
        # dynamics' collision detection at all (group and mask 0), which also spares the
        # broadphase every step; getClosestPoints still measures the shapes.
        for b in self.bodies:
            for link in range(-1, len(names)):
                pb.setCollisionFilterGroupMask(b, link, 0, 0, physicsClientId=c)
        # Vertical half-thickness of an arm's collision shapes, for the pair pre-filter.
        half = max(robot.carriage_size / 2.0, robot.link_radius)
        self._z_skip = 2.0 * half + self.contact_distance + Z_SLACK
        #: Rail-height difference (m) beyond which two arms cannot touch (the pair pre-filter).
        self.clearance = self._z_skip
        self._moves: list[_Move | None] = [None] * m
        rate = cfg.motion_rate
        #: Physics steps between motion samples (0: none), so the rate is at least motion_rate.
        self._sample_every = max(1, math.floor(1.0 / (rate * cfg.time_step) + 1e-9)) if rate else 0
        self._steps = 0
        self._collisions = 0
        self._failed = 0
        self._picked_count = 0
        self._in_contact: set[tuple[int, int]] = set()
        #: (n,) bool: apples picked so far.
        self.picked = np.zeros(self.n_targets, dtype=bool)
        self.home_q: list[tuple[float, ...]] = []
        for k in range(m):
            q = self._ik(k, tuple(instance.homes[k]), (0.0,) * 6, fingers=robot.finger_open)
            if q is None:
                raise HarvestError(
                    f"arm {k}: home {instance.homes[k].tolist()} is outside its workspace "
                    f"(reach {self.reach[0]:.2f}..{self.reach[1]:.2f} m from the rail axis, "
                    f"rail heights {robot.rail_range[0]:.2f}..{robot.rail_range[1]:.2f} m)"
                )
            self.home_q.append(q)
            self._reset_to(k, q)
        for a in range(m):
            for b in range(a + 1, m):
                if pb.getClosestPoints(
                    self.bodies[a], self.bodies[b], self.contact_distance, physicsClientId=c
                ):
                    z = instance.homes[[a, b], 2].tolist()
                    raise HarvestError(
                        f"arms {a} and {b} touch at their homes (heights {z}; the arms are "
                        f"{2 * half:.3f} m thick, contact distance {self.contact_distance} m): "
                        "every move would fail"
                    )
        self._apple_ids: list[int] = []  # body per apple, -1 when picked (once visuals exist)
        self._visuals = False
        if cfg.eager_visuals:
            self._build_visuals()
        self._view = self._camera_view()

    def _check_reach(self) -> None:
        r, rail = self.reach, self.robot.rail_range
        where = (
            f"reach {r[0]:.2f}..{r[1]:.2f} m from the rail axis, "
            f"rail heights {rail[0]:.2f}..{rail[1]:.2f} m"
        )
        nobody = np.flatnonzero(~self.reachable.any(0)).tolist()
        parts = []
        if nobody:
            parts.append(f"apples {nobody} are outside the workspace of every arm ({where})")
        if self.config.require_all_reachable:
            for k in range(self.n_arms):
                some = [j for j in np.flatnonzero(~self.reachable[k]).tolist() if j not in nobody]
                if some:
                    parts.append(f"apples {some} are outside the workspace of arm {k} ({where})")
        if parts:
            raise HarvestError("; ".join(parts))

    def _ik(
        self,
        arm: int,
        point: tuple[float, ...],
        current: tuple[float, ...] | None,
        fingers: float | None = None,
        toward: tuple[float, float] | None = None,
    ) -> tuple[float, ...] | None:
        """Actuated joint targets that put the tip at ``point`` (None: out of reach).

        The gripper faces ``toward`` (a horizontal direction; default radially outwards
        through the point). ``current`` picks the nearest 2-pi equivalents (None: any).
        """
        p = self.robot
        x, y, z = point
        dx, dy = x - float(self.rail_axes[arm, 0]), y - float(self.rail_axes[arm, 1])
        r = math.hypot(dx, dy)
        if not (self.reach[0] - 1e-9 <= r <= self.reach[1] + 1e-9):
            return None
        if not (p.rail_range[0] - 1e-9 <= z <= p.rail_range[1] + 1e-9):
            return None
        shoulder, elbow = scara_ik(dx, dy, self.l1, self.l2)
        cur = (0.0,) * 6 if current is None else current
        s = _nearest_equivalent(shoulder, cur[1], *p.shoulder_range)
        e = _nearest_equivalent(elbow, cur[2], *p.elbow_range)
        if s is None or e is None:
            return None
        ux, uy = toward if toward is not None else ((dx, dy) if r > 1e-9 else (1.0, 0.0))
        w = _nearest_equivalent(math.atan2(uy, ux) - s - e, cur[3], *p.wrist_range)
        if w is None:
            return None
        f = p.finger_open if fingers is None else fingers
        return (min(p.rail_range[1], max(p.rail_range[0], z)), s, e, w, f, f)

    def _build_visuals(self) -> None:
        """The unpicked apples and the skeleton as visual-only bodies (see ``eager_visuals``)."""
        if self._visuals:
            return
        self._visuals = True
        self._apple_ids = self._add_apples()
        self._add_skeleton()

    def _add_apples(self) -> list[int]:
        c, r = self.client, self.config.apple_radius
        vis = pb.createVisualShape(
            pb.GEOM_SPHERE, radius=max(r, 1e-3), rgbaColor=(0.85, 0.1, 0.1, 1.0), physicsClientId=c
        )
        return [
            -1
            if done
            else pb.createMultiBody(
                0.0,
                -1,
                vis,
                basePosition=tuple(map(float, q)),
                useMaximalCoordinates=True,
                physicsClientId=c,
            )
            for q, done in zip(self.instance.targets, self.picked, strict=True)
        ]

    def _add_skeleton(self) -> None:
        if self.skeleton is None or not len(self.skeleton):
            return
        c = self.client
        for a, b in self.skeleton:
            d = b - a
            length = float(np.linalg.norm(d))
            if length < 1e-9:
                continue
            u = d / length
            axis = np.cross([0.0, 0.0, 1.0], u)
            s = float(np.linalg.norm(axis))
            angle = math.atan2(s, float(u[2]))
            axis = axis / s if s > 1e-12 else np.array([1.0, 0.0, 0.0])
            quat = pb.getQuaternionFromAxisAngle(axis.tolist(), angle)
            vis = pb.createVisualShape(
                pb.GEOM_CYLINDER,
                radius=self.config.branch_radius,
                length=length,
                rgbaColor=(0.45, 0.3, 0.15, 1.0),
                physicsClientId=c,
            )
            pb.createMultiBody(
                0.0,
                -1,
                vis,
                basePosition=((a + b) / 2).tolist(),
                baseOrientation=quat,
                useMaximalCoordinates=True,
                physicsClientId=c,
            )

    def _camera_view(self) -> list[float]:
        pts = [self.instance.targets, np.column_stack([self.rail_axes, self.instance.homes[:, 2]])]
        if self.skeleton is not None and len(self.skeleton):
            pts.append(self.skeleton.reshape(-1, 3))
        allp = np.vstack(pts)
        lo, hi = allp.min(0), allp.max(0)
        centre = ((lo + hi) / 2).tolist()
        extent = float(np.max(hi - lo))
        view = pb.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=centre,
            distance=1.1 * extent + 0.4,
            yaw=-45.0,
            pitch=-15.0,
            roll=0.0,
            upAxisIndex=2,
            physicsClientId=self.client,
        )
        return list(view)

    # ----------------------------------------------------------------- joint helpers

    def _joint_values(self, arm: int) -> tuple[float, ...]:
        states = pb.getJointStates(self.bodies[arm], self._j, physicsClientId=self.client)
        return tuple(s[0] for s in states)

    def _command(self, arm: int, q: tuple[float, ...]) -> None:
        """Position targets for the actuated joints (pybullet's array call has no maxVelocity)."""
        b, c = self.bodies[arm], self.client
        for j, target, vel, force in zip(
            self._j, q, self.robot.velocities, self.robot.forces, strict=True
        ):
            pb.setJointMotorControl2(
                b,
                j,
                pb.POSITION_CONTROL,
                targetPosition=target,
                maxVelocity=vel,
                force=force,
                physicsClientId=c,
            )

    def _reset_to(self, arm: int, q: tuple[float, ...]) -> None:
        b, c = self.bodies[arm], self.client
        for j, v in zip(self._j, q, strict=True):
            pb.resetJointState(b, j, v, 0.0, physicsClientId=c)
        self._command(arm, q)

    def _sample(self, mv: _Move, t: float) -> None:
        """Append the arm's pose at ``t`` to its move's path (the first sample of a step wins:
        a failure samples the contact pose before the arm is put back)."""
        if self._sample_every and (not mv.path or mv.path[-1].t != t):
            mv.path.append(MotionSample(t, self._joint_values(mv.arm), self._tip(mv.arm)))

    def move_path(self, arm: int) -> tuple[MotionSample, ...]:
        """The path so far of arm ``arm``'s move still under way (() when it has none)."""
        mv = self._moves[arm]
        return () if mv is None else tuple(mv.path)

    def _tip(self, arm: int) -> tuple[float, float, float]:
        return pb.getLinkState(
            self.bodies[arm],
            self._tip_link,
            computeForwardKinematics=True,
            physicsClientId=self.client,
        )[0]

    # ----------------------------------------------------------------- public API

    @property
    def time(self) -> float:
        """Simulated seconds since construction."""
        return self._steps * self.config.time_step

    @property
    def moving(self) -> list[int]:
        """Arms whose move has not been reported yet (including failed ones still holding)."""
        return [k for k, mv in enumerate(self._moves) if mv is not None]

    @property
    def stats(self) -> dict[str, float | int]:
        """Counters: contact onsets, failed and picked moves, physics steps, sim time."""
        return {
            "collisions": self._collisions,
            "failed_moves": self._failed,
            "picked": self._picked_count,
            "physics_steps": self._steps,
            "sim_time": self.time,
        }

    def gripper_position(self, arm: int) -> np.ndarray:
        """(3,) world position of arm ``arm``'s grasp point (its ``gripper`` tip link)."""
        return np.array(self._tip(arm), dtype=np.float64)

    def joint_positions(self, arm: int) -> dict[str, float]:
        """Rail (m), shoulder, elbow, wrist (rad) and fingers (m, mean opening per finger)."""
        q = self._joint_values(arm)
        return {
            "rail": q[0],
            "shoulder": q[1],
            "elbow": q[2],
            "wrist": q[3],
            "fingers": (q[4] + q[5]) / 2.0,
        }

    def begin(self, arm: int, target: int, grasp_fails: bool = False) -> None:
        """Start arm ``arm``'s move to apple ``target`` now (phases in the module doc).
        ``grasp_fails`` (the outcome model, docs/rules.md §8): the move runs as any other, but
        when the dwell ends the apple stays on the tree (reason ``"missed"``)."""
        if not 0 <= arm < self.n_arms:
            raise ValueError(f"arm {arm} is not in 0..{self.n_arms - 1}")
        if not 0 <= target < self.n_targets:
            raise ValueError(f"target {target} is not in 0..{self.n_targets - 1}")
        if self._moves[arm] is not None:
            raise ValueError(f"arm {arm} is already moving (to target {self._moves[arm].target})")
        if self.picked[target]:
            raise ValueError(f"target {target} was already picked")
        for k, mv in enumerate(self._moves):
            if mv is not None and mv.target == target and mv.phase != _HOLD:
                raise ValueError(f"target {target} is being picked by arm {k}")
        if not self.reachable[arm, target]:
            raise ValueError(f"target {target} is outside the workspace of arm {arm}")
        now = self._joint_values(arm)
        q = tuple(float(v) for v in self.instance.targets[target])
        ax, ay = float(self.rail_axes[arm, 0]), float(self.rail_axes[arm, 1])
        dx, dy = q[0] - ax, q[1] - ay
        r = math.hypot(dx, dy)
        ux, uy = (dx / r, dy / r) if r > 1e-9 else (1.0, 0.0)
        r_pre = max(r - self.config.pregrasp_offset, self.reach[0])
        pre = (ax + ux * r_pre, ay + uy * r_pre, q[2])
        pre_q = self._ik(arm, pre, now, toward=(ux, uy))
        grasp_q = self._ik(arm, q, pre_q, toward=(ux, uy))
        if pre_q is None or grasp_q is None:  # reachable says otherwise: a bug, not an input
            raise RuntimeError(f"no IK for arm {arm} target {target}")
        mv = self._moves[arm] = _Move(arm, target, self.time, now, pre, q, grasp_q,
                                      grasp_fails=bool(grasp_fails))  # fmt: skip
        self._sample(mv, mv.start)
        self._command(arm, pre_q)

    def begin_yield(self, arm: int, z: float) -> None:
        """Start arm ``arm``'s yield now (docs/rules.md §5): its rail slides the gripper to
        height ``z``; shoulder, elbow, wrist and fingers hold. It ends when the tip is there
        (``MoveResult.target == -1``, reason ``"yielded"``), or fails as any move does."""
        if not 0 <= arm < self.n_arms:
            raise ValueError(f"arm {arm} is not in 0..{self.n_arms - 1}")
        if self._moves[arm] is not None:
            raise ValueError(f"arm {arm} is already moving (to target {self._moves[arm].target})")
        if not math.isfinite(z):
            raise ValueError(f"arm {arm}: yield height {z} is not a finite number")
        now = self._joint_values(arm)
        tip = self._tip(arm)
        point = (float(tip[0]), float(tip[1]), float(z))
        q = (now[0] + (float(z) - float(tip[2])),) + tuple(now[1:])
        mv = self._moves[arm] = _Move(arm, -1, self.time, now, point, point, q, phase=_GRASP)
        self._sample(mv, mv.start)
        self._command(arm, q)

    def place_arm(self, arm: int, point: np.ndarray | tuple[float, float, float]) -> None:
        """Teleport idle arm ``arm``'s gripper to ``point`` (IK, zero velocity, holding there).

        Not physics: a set-up tool (calibration start points, parking arms out of the way).
        Raises ValueError when the arm is moving or the point is out of its reach.
        """
        if self._moves[arm] is not None:
            raise ValueError(f"arm {arm} is moving; only an idle arm can be placed")
        pt = tuple(float(v) for v in np.asarray(point, dtype=np.float64).reshape(3))
        q = self._ik(arm, pt, self._joint_values(arm), fingers=self.robot.finger_open)
        if q is None:
            raise ValueError(f"point {list(pt)} is outside the workspace of arm {arm}")
        self._reset_to(arm, q)

    def arms_touch(self, a: int, b: int) -> bool:
        """Whether arms ``a`` and ``b`` touch in their current poses (surfaces within
        ``PhysicsConfig.contact_distance``), the test every physics step applies."""
        for k in (a, b):
            if not 0 <= k < self.n_arms:
                raise ValueError(f"arm {k} is not in 0..{self.n_arms - 1}")
        pts = pb.getClosestPoints(
            self.bodies[a], self.bodies[b], self.contact_distance, physicsClientId=self.client
        )
        return bool(pts)

    def advance(self, until: float | None = None) -> list[MoveResult]:
        """Step until at least one move ends (or the world time reaches ``until``); return the
        moves that ended at that step, by arm. Without moves and without ``until``: []."""
        dt = self.config.time_step
        if until is None and all(mv is None for mv in self._moves):
            return []
        stop = math.inf if until is None else until - 1e-9 * max(1.0, abs(until))
        c = self.client
        while (self._steps * dt) < stop:
            pb.stepSimulation(physicsClientId=c)
            self._steps += 1
            done = self._update()
            if done:
                return done
        return []

    def render(self, width: int = 320, height: int = 240) -> np.ndarray:
        """(height, width, 3) uint8 RGB image from a camera looking at the tree (CPU renderer).

        The first call adds the apples and the skeleton, unless ``eager_visuals`` did already.
        """
        self._build_visuals()
        proj = pb.computeProjectionMatrixFOV(
            fov=50.0, aspect=width / height, nearVal=0.05, farVal=20.0, physicsClientId=self.client
        )
        img = pb.getCameraImage(
            width,
            height,
            self._view,
            proj,
            renderer=pb.ER_TINY_RENDERER,
            physicsClientId=self.client,
        )
        rgba = np.asarray(img[2], dtype=np.uint8).reshape(height, width, 4)
        return np.ascontiguousarray(rgba[:, :, :3])

    def close(self) -> None:
        """Disconnect the pybullet client (safe to call twice)."""
        if self.client is not None:
            try:
                pb.disconnect(physicsClientId=self.client)
            finally:
                self.client = None

    def __enter__(self) -> PhysicsWorld:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # ----------------------------------------------------------------- the step

    def _fail(
        self, mv: _Move, reason: str, t: float, until: float, other: int | None = None
    ) -> None:
        self._sample(mv, t)  # the contact pose, before the arm is put back
        mv.phase, mv.reason, mv.other, mv.until, mv.failed_at = _HOLD, reason, other, until, t
        self._reset_to(mv.arm, mv.start_q)

    def _update(self) -> list[MoveResult]:
        t = self._steps * self.config.time_step
        cfg, moves, c = self.config, self._moves, self.client
        active = [mv is not None and mv.phase != _HOLD for mv in moves]
        if self.n_arms > 1 and any(active):
            self._check_contacts(t, active)
        out: list[MoveResult] = []
        eps = 1e-9 * max(1.0, t)
        every = self._sample_every
        for k, mv in enumerate(moves):
            if mv is None:
                continue
            if every and self._steps % every == 0:
                self._sample(mv, t)
            if mv.phase == _HOLD:
                if t >= mv.until - eps:
                    self._sample(mv, t)
                    out.append(mv.result(t, True, mv.reason, mv.other))
                    moves[k] = None
                    self._failed += 1
                continue
            if t - mv.start > cfg.move_timeout + eps:
                self._fail(mv, "timeout", t, t)
                out.append(mv.result(t, True, "timeout", None))
                moves[k] = None
                self._failed += 1
                continue
            if mv.phase == _APPROACH:
                if math.dist(self._tip(k), mv.pre_point) <= cfg.pregrasp_tolerance:
                    mv.phase = _GRASP
                    self._command(k, mv.grasp_q)
                continue  # the grasp pose is checked from the next step on
            if mv.phase == _GRASP:
                if math.dist(self._tip(k), mv.grasp_point) > cfg.reach_tolerance:
                    continue
                if mv.target < 0:  # a yield: there, nothing to grasp
                    mv.arrive = t
                    self._sample(mv, t)
                    out.append(mv.result(t, False, "yielded", None))
                    moves[k] = None
                    continue
                mv.phase, mv.until, mv.arrive = _DWELL, t + self.dwell, t
                self._sample(mv, t)
                closed = self.robot.finger_closed
                self._command(k, mv.grasp_q[:4] + (closed, closed))
            if mv.phase == _DWELL and t >= mv.until - eps:
                self._sample(mv, t)
                out.append(mv.result(t, False, "missed" if mv.grasp_fails else "picked", None))
                moves[k] = None
                if mv.grasp_fails:
                    continue
                self.picked[mv.target] = True
                self._picked_count += 1
                if self._visuals and self._apple_ids[mv.target] >= 0:
                    pb.removeBody(self._apple_ids[mv.target], physicsClientId=c)
                    self._apple_ids[mv.target] = -1
        return out

    def _check_contacts(self, t: float, active: list[bool]) -> None:
        c, bodies, moves = self.client, self.bodies, self._moves
        m = self.n_arms
        z = [pb.getJointState(b, self._rail, physicsClientId=c)[0] for b in bodies]
        touching: set[tuple[int, int]] = set()
        for a in range(m):
            for b in range(a + 1, m):
                if not (active[a] or active[b]) or abs(z[a] - z[b]) > self._z_skip:
                    continue
                if pb.getClosestPoints(
                    bodies[a], bodies[b], self.contact_distance, physicsClientId=c
                ):
                    touching.add((a, b))
        if not touching and not self._in_contact:
            return
        self._collisions += len(touching - self._in_contact)
        for a, b in sorted(touching):
            for k, other in ((a, b), (b, a)):
                mv = moves[k]
                if mv is not None and mv.phase != _HOLD:
                    self._fail(
                        mv, f"collision with arm_{other}", t, t + self.config.collision_penalty,
                        other,
                    )  # fmt: skip
        self._in_contact = touching
