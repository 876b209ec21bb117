"""What /scene draws: rails, arm links (locked to their /tf frames), the tree, apples coloured
by state and the planned routes, each as a SceneEntity's fields but its timestamp (a
:data:`Body`), cached, since the same bodies go out again and again (every /scene message holds
the whole scene, so any single one shows it all): :func:`scene_update` stamps them."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from foxglove import messages as fm

from marl_harvest.logging import topics as tp
from marl_harvest.problem import Instance

ARM_COLOURS = (
    (0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.09, 0.75, 0.81),
)  # fmt: skip
WAITING_COLOUR = (0.85, 0.12, 0.10, 1.0)
PICKED_COLOUR = (0.55, 0.55, 0.55, 0.35)
APPLE_SIZE = 0.07  # m, sphere diameter
RAIL_DIAMETER = 0.03  # m
#: Apple states besides k >= 0, "claimed by arm k".
PICKED, WAITING = -2, -1

Point = tuple[float, float, float]
#: A SceneEntity's fields but its timestamp (the SDK's primitives, built once).
Body = dict[str, Any]


def arm_colour(arm: int, alpha: float = 1.0) -> tuple[float, float, float, float]:
    return (*ARM_COLOURS[arm % len(ARM_COLOURS)], alpha)


def _colour(c: Sequence[float]) -> fm.Color:
    return fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(w=1.0))


def _point(p: Sequence[float]) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _body(frame: str, eid: str, **fields: Any) -> Body:
    return {"frame_id": frame, "id": eid, **fields}


def scene_update(stamp: fm.Timestamp, bodies: list[Body]) -> bytes:
    """The encoded SceneUpdate of ``bodies``, every entity stamped ``stamp``."""
    entity = fm.SceneEntity
    return fm.SceneUpdate(entities=[entity(timestamp=stamp, **b) for b in bodies]).encode()


class SceneDrawing:
    """The bodies of one episode's scene: :attr:`static` (what never changes), an apple in a
    state (:meth:`apple`) and an arm's route so far or as planned (:meth:`route`)."""

    def __init__(
        self,
        instance: Instance,
        rails: np.ndarray,
        links: tuple[float, float],
        planned: list[list[int]] | None = None,
    ) -> None:
        self.instance = instance
        self.targets = [tuple(map(float, q)) for q in instance.targets]
        self.planned = planned
        self._apples: dict[tuple[int, int], Body] = {}
        self._routes: dict[tuple[int, int], Body] = {}
        self.static = self._static_bodies(rails, links)

    def _static_bodies(self, rails: np.ndarray, links: tuple[float, float]) -> list[Body]:
        """Rails, tree, arm links, gripper."""
        inst = self.instance
        out: list[Body] = []
        top = float(max(inst.targets[:, 2].max(), inst.homes[:, 2].max())) + 0.2
        l1, l2 = links
        grey = _colour((0.4, 0.4, 0.45, 1.0))
        for k, (rx, ry) in enumerate(rails):
            c = _colour(arm_colour(k))
            rail = fm.CylinderPrimitive(
                pose=_pose(float(rx), float(ry), top / 2),
                size=fm.Vector3(x=RAIL_DIAMETER, y=RAIL_DIAMETER, z=top),
                bottom_scale=1.0,
                top_scale=1.0,
                color=grey,
            )
            out.append(_body(tp.WORLD, f"rail_{k}", cylinders=[rail]))
            for part, frame, x, size in (
                ("carriage", "carriage", 0.0, (0.08, 0.08, 0.04)),
                ("upper", "upper_arm", l1 / 2, (l1, 0.035, 0.025)),
                ("fore", "forearm", l2 / 2, (l2, 0.03, 0.02)),
            ):
                cube = fm.CubePrimitive(
                    pose=_pose(x), size=fm.Vector3(x=size[0], y=size[1], z=size[2]), color=c
                )
                frame_id = tp.frame(k, frame)
                out.append(_body(frame_id, f"arm_{k}_{part}", frame_locked=True, cubes=[cube]))
            grip = fm.SpherePrimitive(
                pose=_pose(),
                size=fm.Vector3(x=0.04, y=0.04, z=0.04),
                color=_colour((0.1, 0.1, 0.1, 1.0)),
            )
            out.append(
                _body(
                    tp.frame(k, tp.GRIPPER), f"arm_{k}_gripper", frame_locked=True, spheres=[grip]
                )
            )
        if inst.skeleton is not None and len(inst.skeleton):
            pts = [_point(p) for seg in np.asarray(inst.skeleton) for p in seg]
            tree = fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineList,
                pose=_pose(),
                thickness=0.02,
                points=pts,
                color=_colour((0.45, 0.30, 0.15, 1.0)),
            )
            out.append(_body(tp.WORLD, "tree", lines=[tree]))
        return out

    def apple(self, j: int, state: int) -> Body:
        """Apple ``j`` as WAITING, PICKED or claimed by arm ``state``."""
        key = (j, state)
        body = self._apples.get(key)
        if body is None:
            if state == PICKED:
                name, colour = "picked", PICKED_COLOUR
            elif state == WAITING:
                name, colour = "waiting", WAITING_COLOUR
            else:
                name, colour = f"claimed by arm_{state}", arm_colour(state)
            x, y, z = self.targets[j]
            size = fm.Vector3(x=APPLE_SIZE, y=APPLE_SIZE, z=APPLE_SIZE)
            body = self._apples[key] = _body(
                tp.WORLD,
                f"apple_{j}",
                metadata=[fm.KeyValuePair(key="state", value=name)],
                spheres=[fm.SpherePrimitive(pose=_pose(x, y, z), size=size, color=_colour(colour))],
            )
        return body

    def route(self, k: int, home: Point, started: list[int]) -> Body:
        """Arm ``k``'s planned route (or, without a plan, the targets it ``started`` so far)."""
        route = self.planned[k] if self.planned is not None else started
        key = (k, len(route))  # a route only grows
        body = self._routes.get(key)
        if body is None:
            pts = [home] + [self.targets[j] for j in route]
            line = fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip,
                pose=_pose(),
                thickness=0.008,
                points=[_point(p) for p in pts],
                color=_colour(arm_colour(k, 0.8)),
            )
            body = self._routes[key] = _body(tp.WORLD, f"route_{k}", lines=[line])
        return body
