"""The log's contract: topic names, JSON schemas, the /events grammar and the time base.

The recorder writes and the replay checker reads exactly these, so the two cannot drift.
"""

from __future__ import annotations

import json
from typing import Any

#: Log time = publish time = START_NS + sim time. Zero, so a log's timestamps read directly as
#: simulated seconds in Foxglove and in ``mcap info``; fixed, so two runs give identical files.
START_NS = 0
#: Rate of /tf and of the periodic /arm_k/status messages, in Hz of simulated time. Status goes
#: out at this rate *and* at every change: Foxglove's Plot joins samples with straight lines, so
#: on-change messages alone would draw ramps between picks, and the change messages give State
#: Transitions the exact switch times.
RATE_HZ = 30.0
#: The one root frame.
WORLD = "world"

TF = "/tf"
SCENE = "/scene"
EVENTS = "/events"
EPISODE = "/episode"
INSTANCE = "/instance"


def status_topic(arm: int) -> str:
    return f"/arm_{arm}/status"


def arm_name(arm: int) -> str:
    return f"arm_{arm}"


#: Frames of arm k, parent first: world -> base -> carriage -> shoulder -> elbow -> gripper.
FRAMES = ("base", "carriage", "shoulder", "elbow", "gripper")


def frame(arm: int, part: str) -> str:
    return f"arm_{arm}/{part}"


ARM_STATES = ("idle", "moving", "grasping", "waiting")

ARM_STATUS_SCHEMA: dict[str, Any] = {
    "title": "marl_harvest.ArmStatus",
    "description": "One arm at one instant of simulated time",
    "type": "object",
    "properties": {
        "arm": {"type": "string"},
        "clock": {"type": "number", "description": "simulated time (s)"},
        "state": {"type": "string", "enum": list(ARM_STATES)},
        "target": {"type": ["integer", "null"], "description": "target of the current action"},
        "zone_lo": {"type": "number", "description": "SPEC section 4 zone, low end (m)"},
        "zone_hi": {"type": "number", "description": "SPEC section 4 zone, high end (m)"},
        "picks": {"type": "integer", "description": "picks finished so far"},
        "busy_until": {"type": "number", "description": "end of the current action (s)"},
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
    },
    "required": ["status", "scenario", "method", "seed", "n", "m", "makespan", "picks", "waits"],
}

INSTANCE_SCHEMA: dict[str, Any] = {
    "title": "marl_harvest.Instance",
    "description": "The SPEC section 5 instance played, plus the SCARA link lengths drawn",
    "type": "object",
    "properties": {
        "homes": {"type": "array"},
        "targets": {"type": "array"},
        "velocity": {"type": "number"},
        "grasp_time": {"type": "number"},
        "margin": {"type": "number"},
        "skeleton": {"type": "array"},
        "links": {"type": "array", "items": {"type": "number"}},
    },
    "required": ["homes", "targets", "velocity", "grasp_time", "margin", "links"],
}

#: Schema name -> JSON schema, for every JSON topic.
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    s["title"]: s for s in (ARM_STATUS_SCHEMA, EPISODE_SCHEMA, INSTANCE_SCHEMA)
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
#   pick_start target=J t=T arrive=A end=E    the action towards target J begins
#   grasp_start target=J t=A                  the gripper is at J; the grasp (g s) begins
#   pick_done target=J t=E                    J is picked
#   episode_start scenario=S method=M seed=K n=N m=M
#   episode_done makespan=X                   | episode_aborted t=T error=...

EVENT_KINDS = (
    "decide", "wait", "pick_start", "grasp_start", "pick_done",
    "episode_start", "episode_done", "episode_aborted",
)  # fmt: skip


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
