"""The log's contract: the topic registry, JSON schemas, the /events grammar and the time base.

The recorder opens a channel for every entry of :data:`TOPICS` and the replay checker checks
every one, so the two cannot drift: a new topic costs one entry here plus the code that writes
it. The README's topic list is :func:`topics_markdown` (a test compares them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

# The backends a log can come from: marl_harvest.backends.BACKENDS.
from marl_harvest.backends import BACKENDS
from marl_harvest.physics.robot import LINKS

#: Log time = publish time = START_NS + sim time. Zero, so a log's timestamps read directly as
#: simulated seconds in Foxglove and in ``mcap info``; fixed, so two runs give identical files.
START_NS = 0
#: Rate of /tf, in Hz of simulated time: at each tick the frames of the arms that moved since the
#: previous tick. Foxglove interpolates a frame between its two nearest transforms, so the
#: recorder also sends an arm's frames at the exact instants its motion starts, stops or snaps
#: back (a failed physics move), and a still arm needs no ticks at all.
RATE_HZ = 30.0
#: Every KEYFRAME_S of simulated time (and at the end) /tf holds every frame of every arm, and
#: every /arm_k/status goes out: after a seek Foxglove shows the latest message of each topic,
#: so a missing frame is back within a second. Status also goes out at every event (State
#: Transitions gets exact switch times); when one of its numbers changes, the previous status
#: goes out again at that instant first, so Foxglove's Plot (which joins samples with straight
#: lines) draws a step, not a ramp from the previous message.
KEYFRAME_S = 1.0
#: The one root frame.
WORLD = "world"

TF = "/tf"
SCENE = "/scene"
EVENTS = "/events"
EPISODE = "/episode"
INSTANCE = "/instance"
#: The arm's URDF, for the layout's URDF layers (one per arm, frame prefix ``arm_k/``). Not
#: ``/robot_description``: Foxglove's 3D panel shows that topic as a robot of its own, with
#: unprefixed frames that /tf never poses.
URDF = "/urdf"


def status_topic(arm: int) -> str:
    return f"/arm_{arm}/status"


def joints_topic(arm: int) -> str:
    return f"/arm_{arm}/joints"


def arm_name(arm: int) -> str:
    return f"arm_{arm}"


#: Frames of arm k, parent first: the links of the URDF PyBullet runs
#: (:func:`marl_harvest.physics.robot.scara_urdf`), each prefixed ``arm_k/``, so Foxglove's URDF
#: layer (frame prefix ``arm_k/``) poses the robot model from /tf. ``base`` is the rail's foot,
#: ``carriage`` rides the rail, ``upper_arm`` turns at the shoulder, ``forearm`` at the elbow,
#: ``hand`` at the wrist (its origin is the grasp point), the fingers slide in the hand, and
#: ``gripper_tip`` is the grasp point.
FRAMES = ("base", *LINKS)
#: Each frame's parent (``world`` for the base), from the URDF's joints.
FRAME_PARENTS = {
    "base": WORLD,
    "carriage": "base",
    "upper_arm": "carriage",
    "forearm": "upper_arm",
    "hand": "forearm",
    "finger_left_link": "hand",
    "finger_right_link": "hand",
    "gripper_tip": "hand",
}
#: The frame at the grasp point.
GRIPPER = "gripper_tip"


def frame(arm: int, part: str) -> str:
    return f"arm_{arm}/{part}"


#: ``holding``: a physics move failed; the arm is back where the move began and waits out the
#: collision penalty (``PhysicsConfig.collision_penalty``) until the move's end.
ARM_STATES = ("idle", "moving", "grasping", "waiting", "holding")

ARM_STATUS_SCHEMA: dict[str, Any] = {
    "title": "marl_harvest.ArmStatus",
    "description": "One arm at one instant of simulated time",
    "type": "object",
    "properties": {
        "arm": {"type": "string"},
        "clock": {"type": "number", "description": "simulated time (s)"},
        "state": {"type": "string", "enum": list(ARM_STATES)},
        "target": {"type": ["integer", "null"], "description": "target of the current action"},
        "zone_lo": {"type": "number", "description": "docs/rules.md §4 zone, low end (m)"},
        "zone_hi": {"type": "number", "description": "docs/rules.md §4 zone, high end (m)"},
        "picks": {"type": "integer", "description": "picks finished so far"},
        "busy_until": {"type": "number", "description": "end of the current action (s)"},
        "failed": {"type": "integer", "description": "moves the physics rejected so far"},
    },
    "required": ["arm", "clock", "state", "target", "zone_lo", "zone_hi", "picks", "busy_until"],
}

EPISODE_SCHEMA: dict[str, Any] = {
    "title": "marl_harvest.Episode",
    "description": "Episode header (status running) and summary (status complete or aborted)",
    "type": "object",
    "properties": {
        "status": {"type": "string", "enum": ["running", "complete", "aborted"]},
        "scenario": {"type": "string"},
        "method": {"type": "string"},
        "seed": {"type": ["integer", "null"]},
        "n": {"type": "integer"},
        "m": {"type": "integer"},
        "makespan": {"type": ["number", "null"]},
        "picks": {"type": "array", "items": {"type": "integer"}},
        "waits": {"type": "array", "items": {"type": "integer"}},
        "truncated": {"type": "boolean"},
        "plan_path": {"type": ["string", "null"]},
        "error": {"type": ["string", "null"]},
        "backend": {"type": "string", "enum": list(BACKENDS)},
        "rule_margin": {"type": "number", "description": "pybullet: the safety mask's margin"},
        "safety_mask": {"type": "boolean", "description": "pybullet: the analytic rule masked"},
        "dwell": {"type": "number", "description": "pybullet: grasp hold (s)"},
        "collision_penalty": {"type": "number", "description": "pybullet: hold after a contact"},
        "time_step": {"type": "number", "description": "pybullet: physics step (s)"},
        "collisions": {"type": "integer", "description": "pybullet: moves failed by a contact"},
        "failed": {"type": "integer", "description": "pybullet: moves failed, all reasons"},
    },
    "required": ["status", "scenario", "method", "seed", "n", "m", "makespan", "picks", "waits"],
}

INSTANCE_SCHEMA: dict[str, Any] = {
    "title": "marl_harvest.Instance",
    "description": "The instance played (docs/rules.md §6), plus the SCARA geometry drawn",
    "type": "object",
    "properties": {
        "homes": {"type": "array"},
        "targets": {"type": "array"},
        "velocity": {"type": "number"},
        "grasp_time": {"type": "number"},
        "margin": {"type": "number"},
        "skeleton": {"type": "array"},
        "links": {"type": "array", "items": {"type": "number"}},
        "rail_axes": {
            "type": "array",
            "description": "(x, y) of each arm's rail axis, its base frame (default: the homes)",
        },
    },
    "required": ["homes", "targets", "velocity", "grasp_time", "margin", "links"],
}

#: The schema Foxglove's URDF layer reads a topic of (``sourceType: "topic"``): its 3D panel
#: offers the topics whose schema is named ``std_msgs/String`` (or ``std_msgs/msg/String``)
#: and loads the message's ``data`` string. Here as JSON: ``{"data": "<?xml ..."}``.
URDF_SCHEMA: dict[str, Any] = {
    "title": "std_msgs/String",
    "description": "The URDF of the arms (XML text), for the 3D panel's URDF layers",
    "type": "object",
    "properties": {"data": {"type": "string", "description": "the URDF"}},
    "required": ["data"],
}

#: Schema name -> JSON schema, for every JSON topic.
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s for s in (ARM_STATUS_SCHEMA, EPISODE_SCHEMA, INSTANCE_SCHEMA, URDF_SCHEMA)
}
#: Foxglove protobuf schemas the log uses.
PROTOBUF_SCHEMAS = ("foxglove.FrameTransforms", "foxglove.SceneUpdate", "foxglove.Log")


def schema_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, sort_keys=True).encode()


# --------------------------------------------------------------------------- /events grammar
#
# Each /events message (foxglove.Log, ``name`` = "arm_k" or "episode") is one line
# ``<kind> key=value ...``. Times are Python float reprs, so a plan rebuilt from the log has the
# exact start times (the nanosecond log time alone would round them).
#
#   decide target=J t=T | decide target=WAIT t=T   every decision (level DEBUG)
#   wait t=T                                  the arm sleeps until some action ends
#   pick_start target=J t=T arrive=A end=E    the action towards target J begins (and succeeds)
#   grasp_start target=J t=A                  the gripper is at J; the grasp (g s) begins
#   pick_done target=J t=E                    J is picked
#   yield_start t=T z=Z end=E                 the arm slides along its rail to height Z, no pick
#                                             (docs/rules.md §5: a stall at margin > 0)
#   yield_done t=E                            it is there
#   episode_start scenario=S method=M seed=K n=N m=M
#   episode_done makespan=X                   | episode_aborted t=T error=...
#
# Physics logs (/episode backend=pybullet) add the moves PyBullet rejected. Their starts are
# not pick_start lines, so the plan rebuilt from pick_start lines holds the successful picks:
#
#   attempt_start target=J t=T failed_at=C end=E   a move towards J begins that will fail at C
#   collision target=J t=C other=arm_K        it touched arm K: the arm is put back where it
#                                             began and holds (state "holding") until E
#   rejected target=J t=C reason=R            it failed otherwise (R = timeout, or truncated:
#                                             the episode ended while it was still going)
#   pick_failed target=J t=E reason=R         the failed move ends (R = collision or as above);
#                                             J has been waiting again since C

EVENT_KINDS = (
    "decide", "wait", "pick_start", "grasp_start", "pick_done", "yield_start", "yield_done",
    "attempt_start", "collision", "rejected", "pick_failed",
    "episode_start", "episode_done", "episode_aborted",
)  # fmt: skip
#: The kinds only a physics log may hold.
PHYSICS_EVENT_KINDS = ("attempt_start", "collision", "rejected", "pick_failed")
#: The fields each kind must have, as above (the reader refuses a line without one):
#: ``target`` a target index (or WAIT in ``decide``), the :data:`EVENT_TIMES` times in
#: seconds, the others free tokens. ``episode_start`` is free text.
EVENT_FIELDS: dict[str, tuple[str, ...]] = {
    "decide": ("target", "t"),
    "wait": ("t",),
    "pick_start": ("target", "t", "arrive", "end"),
    "grasp_start": ("target", "t"),
    "pick_done": ("target", "t"),
    "yield_start": ("t", "z", "end"),
    "yield_done": ("t",),
    "attempt_start": ("target", "t", "failed_at", "end"),
    "collision": ("target", "t", "other"),
    "rejected": ("target", "t", "reason"),
    "pick_failed": ("target", "t", "reason"),
    "episode_done": ("makespan",),
    "episode_aborted": ("t",),
}
EVENT_TIMES = ("t", "arrive", "end", "failed_at", "makespan")
assert set(EVENT_FIELDS) <= set(EVENT_KINDS)


def format_event(kind: str, **fields: Any) -> str:
    parts = [kind]
    for k, v in fields.items():
        parts.append(f"{k}={v!r}" if isinstance(v, float) else f"{k}={v}")
    return " ".join(parts)


def parse_event(text: str) -> tuple[str, dict[str, str]]:
    """(kind, fields) of one /events line.

    ``error=`` (the last field of an abort) keeps the rest of the line, spaces included.
    """
    kind, _, rest = text.partition(" ")
    fields: dict[str, str] = {}
    while rest:
        if rest.startswith("error="):
            fields["error"] = rest[6:]
            break
        token, _, rest = rest.partition(" ")
        key, eq, value = token.partition("=")
        if eq:
            fields[key] = value
    return kind, fields


# --------------------------------------------------------------------------- the registry


@dataclass(frozen=True)
class Topic:
    """One topic of every log: ``name`` (with ``{k}`` for the arm when ``per_arm``), how its
    messages are encoded, the schema they carry, and what it is for."""

    name: str
    encoding: str  # "protobuf" (a Foxglove schema) or "json" (a JSON schema of this module)
    schema: str
    per_arm: bool
    purpose: str

    def names(self, m: int) -> list[str]:
        """The topic's names in a log of ``m`` arms."""
        return [self.name.format(k=k) for k in range(m)] if self.per_arm else [self.name]


TOPICS: tuple[Topic, ...] = (
    Topic(
        TF, "protobuf", "foxglove.FrameTransforms", False,
        "every arm's frames (the URDF's links, prefixed arm_k/): the changed ones while "
        "anything moves (30 Hz, or each PyBullet sample), all of them every second",
    ),
    Topic(
        SCENE, "protobuf", "foxglove.SceneUpdate", False,
        "rails, arm links, apples coloured by state, the tree, planned routes; on every change",
    ),
    Topic(
        EVENTS, "protobuf", "foxglove.Log", False,
        "decisions, waits, picks, collisions, rejections, the episode's start and end",
    ),
    Topic(
        EPISODE, "json", EPISODE_SCHEMA["title"], False,
        "the episode's header (running) and summary (complete or aborted, with counts)",
    ),
    Topic(
        INSTANCE, "json", INSTANCE_SCHEMA["title"], False,
        "the instance played and the arms' geometry (links, rail axes)",
    ),
    Topic(
        URDF, "json", URDF_SCHEMA["title"], False,
        "the arms' URDF (the links /tf poses; the PyBullet episode's own), once at the start: "
        "the layout's URDF layer of arm k draws it with frame prefix arm_k/",
    ),
    Topic(
        "/arm_{k}/status", "json", ARM_STATUS_SCHEMA["title"], True,
        "arm k's state, target, zone (zone_lo, zone_hi), picks; on every event and each second",
    ),
    Topic(
        "/arm_{k}/joints", "protobuf", "foxglove.JointStates", True,
        "arm k's rail height, shoulder, elbow, wrist and finger joints, with its /tf",
    ),
)  # fmt: skip
assert TOPICS[6].names(1) == [status_topic(0)] and TOPICS[7].names(1) == [joints_topic(0)]


def topic_names(m: int) -> dict[str, Topic]:
    """Every topic name of a log of ``m`` arms -> its registry entry."""
    return {name: t for t in TOPICS for name in t.names(m)}


def topics_markdown() -> str:
    """The README's topic list."""
    return "\n".join(f"- `{t.name.replace('{k}', 'k')}` ({t.schema}): {t.purpose}" for t in TOPICS)


#: Foxglove protobuf schemas the log uses.
PROTOBUF_SCHEMAS = tuple(t.schema for t in TOPICS if t.encoding == "protobuf")
