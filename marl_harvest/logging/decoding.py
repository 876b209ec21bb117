"""The one decoding layer of episode logs: every message that is read goes through it.

:func:`decode_message` turns a message's bytes into its value (a Foxglove protobuf object, or a
JSON dict) and checks it against its topic's entry in the registry
(:data:`marl_harvest.logging.topics.TOPICS`) and its schema, or raises
:class:`~marl_harvest.problem.HarvestError` saying what is wrong. The reader
(:func:`marl_harvest.logging.replay.read_log`) calls it once per message and adds the file,
the message's index and its topic, so ``replay``, ``replay --check`` and ``replay --png``
never meet a message they cannot use.

What a message must be, beyond decoding:

* its channel carries the encoding and schema the registry gives its topic (topics the
  registry does not know are left undecoded; ``--check`` reports them);
* JSON: UTF-8, nested at most :data:`MAX_JSON_DEPTH` deep, no NaN or Infinity, no number
  longer than :data:`marl_harvest.inputs.MAX_NUMBER_LENGTH`, of the schema's types (a bool
  is not a number), enums and required keys, and within the reader's ranges (:data:`RANGES`,
  checked by the bounded-number parser :func:`marl_harvest.inputs.number`): times in
  ``[0, MAX_TIME_S]``, counts ``>= 0``, at most ``MAX_ARMS`` arms; the instance
  as the instances file format demands (``docs/rules.md`` §6, with the documented limits),
  with its SCARA links and rail axes; an arm's status on its own topic;
* protobuf: every float finite, every enum a value of its enum, every timestamp inside
  ``[0, MAX_TIME_S]`` with nanoseconds in ``[0, 1e9)``; /tf frames are the registry's frames
  with their own parents (so a frame tree cannot loop); /events names ``episode`` or an arm,
  and each line follows the grammar of :data:`marl_harvest.logging.topics.EVENT_FIELDS`.

The reader's own limits on a file (:data:`MAX_LOG_BYTES` and friends) live in
:mod:`marl_harvest.logging.replay`.
"""

from __future__ import annotations

import json
import math
import operator
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log as LogMsg
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError

from marl_harvest.errors import HarvestError
from marl_harvest.inputs import MAX_ARMS, MAX_NUMBER_LENGTH, MAX_TARGETS, number
from marl_harvest.logging import topics as tp
from marl_harvest.problem import Instance, instance_from_json

#: Protobuf schema name -> the Foxglove class that decodes it.
PROTOBUF_CLASSES: dict[str, Any] = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": LogMsg,
    "foxglove.JointStates": JointStates,
}
assert set(PROTOBUF_CLASSES) == set(tp.PROTOBUF_SCHEMAS)

#: The latest time a log may hold, in seconds: its nanoseconds (plus START_NS) fit an int64.
MAX_TIME_S = (2**63 - 1 - tp.START_NS) // 10**9
#: The deepest JSON nesting of any message (an instance's skeleton is 3 deep).
MAX_JSON_DEPTH = 16
_MAX_COUNT = 2**53  # counts of picks, waits and failures

#: Every topic name of a log with up to MAX_ARMS arms -> its registry entry.
_REGISTRY = tp.topic_names(MAX_ARMS)
#: Schema encoding of each message encoding, as the recorder writes them.
_SCHEMA_ENCODING = {"json": "jsonschema", "protobuf": "protobuf"}


def registry_entry(topic: str) -> tp.Topic | None:
    """The registry's entry of a topic name (any arm up to MAX_ARMS), or None."""
    return _REGISTRY.get(topic)


def show(text: str, limit: int = 60) -> str:
    """A name or value from a file, quoted on one short line (newlines and controls escaped)."""
    out = repr(text)
    return out if len(out) <= limit else out[: limit - 4] + "...'"


def plain_name(text: str, limit: int = 80) -> str:
    """A topic name from a file: as it is when printable and short, else as :func:`show`."""
    return text if text.isprintable() and len(text) <= limit else show(text, limit)


# --------------------------------------------------------------------------- the entry point


def decode_message(
    topic: str,
    encoding: str,
    schema: str,
    schema_encoding: str,
    data: bytes,
    seen: set[bytes] | None = None,
) -> Any:
    """The value of one message of ``topic``, checked; None for a topic not in the registry.

    ``seen``: one set per file, where the parts already checked are kept (a /scene message
    repeats most entities of the previous one), so each is checked once. Raises HarvestError
    (without the file and index, which the caller adds)."""
    entry = registry_entry(topic)
    if entry is None:
        return None
    if (encoding, schema, schema_encoding) != (
        entry.encoding,
        entry.schema,
        _SCHEMA_ENCODING[entry.encoding],
    ):
        raise HarvestError(
            f"its channel is {show(encoding)} with schema {show(schema)} "
            f"({show(schema_encoding or 'none')}); the topic registry says {entry.encoding} "
            f"{entry.schema!r}"
        )
    if entry.encoding == "json":
        value = loads(data)
        _check_json(value, tp.JSON_SCHEMAS[schema])
        check = _JSON_CHECKS.get(entry.name)
    else:
        value = _parse_protobuf(PROTOBUF_CLASSES[schema], data)
        check = _PROTOBUF_CHECKS.get(schema, _check_any_protobuf)
    if check is not None:
        check(topic, value, set() if seen is None else seen)
    return value


# --------------------------------------------------------------------------- JSON


def _no_constant(name: str) -> Any:
    raise HarvestError(f"{name} is not a number (JSON numbers must be finite)")


def _literal(text: str) -> None:
    if len(text) > MAX_NUMBER_LENGTH:
        raise HarvestError(f"a number of {len(text)} characters (at most {MAX_NUMBER_LENGTH})")


def _parse_int(text: str) -> int:
    _literal(text)
    return int(text)


def _parse_float(text: str) -> float:
    _literal(text)
    value = float(text)
    if not math.isfinite(value):
        raise HarvestError(f"the number {show(text, 30)} is not finite")
    return value


def _depth(value: Any) -> int:
    """How deeply ``value`` nests lists and dicts (iteratively: no recursion to exhaust)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, list | dict):
            deepest = max(deepest, d)
            if d <= MAX_JSON_DEPTH:
                stack.extend((x, d + 1) for x in (v.values() if isinstance(v, dict) else v))
    return deepest


def loads(data: bytes) -> Any:
    """Strict JSON: UTF-8, finite numbers of at most MAX_NUMBER_LENGTH characters, shallow
    nesting."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise HarvestError(f"not UTF-8 JSON ({e.reason} at byte {e.start})") from None
    try:
        value = json.loads(
            text, parse_int=_parse_int, parse_float=_parse_float, parse_constant=_no_constant
        )
    except json.JSONDecodeError as e:
        raise HarvestError(f"not valid JSON ({e.msg} at char {e.pos})") from None
    except RecursionError:
        raise HarvestError(f"JSON nested more than {MAX_JSON_DEPTH} deep") from None
    if _depth(value) > MAX_JSON_DEPTH:
        raise HarvestError(f"JSON nested more than {MAX_JSON_DEPTH} deep")
    return value


_TYPES: dict[str, Callable[[Any], bool]] = {
    "string": lambda v: isinstance(v, str),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
    "array": lambda v: isinstance(v, list),
    "object": lambda v: isinstance(v, dict),
}

#: The reader's ranges, which the schemas written into every log do not state (changing those
#: would change the files): schema title -> key -> (low, high) of the number, or of each item
#: of an array, and for an array the most items.
RANGES: dict[str, dict[str, tuple[float, float] | tuple[float, float, int]]] = {
    tp.ARM_STATUS_SCHEMA["title"]: {
        "clock": (0, MAX_TIME_S),
        "busy_until": (0, MAX_TIME_S),
        "target": (0, MAX_TARGETS - 1),
        "picks": (0, MAX_TARGETS),
        "failed": (0, _MAX_COUNT),
        "zone_lo": (-math.inf, math.inf),
        "zone_hi": (-math.inf, math.inf),
    },
    tp.EPISODE_SCHEMA["title"]: {
        "n": (1, MAX_TARGETS),
        "m": (1, MAX_ARMS),
        "makespan": (0, MAX_TIME_S),
        "picks": (0, MAX_TARGETS, MAX_ARMS),
        "waits": (0, _MAX_COUNT, MAX_ARMS),
        "rule_margin": (0, math.inf),
        "dwell": (0, math.inf),
        "collision_penalty": (0, math.inf),
        "time_step": (0, math.inf),
        "collisions": (0, _MAX_COUNT),
        "failed": (0, _MAX_COUNT),
    },
}


def _type_ok(value: Any, prop: dict[str, Any]) -> bool:
    kinds = prop.get("type")
    if kinds is None:
        return True
    return any(_TYPES[k](value) for k in ([kinds] if isinstance(kinds, str) else kinds))


def _check_json(d: Any, schema: dict[str, Any]) -> None:
    """``d`` against a schema of :mod:`~marl_harvest.logging.topics` (types, enums, required
    keys, item types) and the reader's :data:`RANGES`. Unknown keys are ignored."""
    if not isinstance(d, dict):
        raise HarvestError(f"expected a JSON object ({schema['title']}), got {type(d).__name__}")
    missing = [k for k in schema["required"] if k not in d]
    if missing:
        raise HarvestError(f"missing key {missing[0]!r} ({schema['title']})")
    ranges = RANGES.get(schema["title"], {})
    for key, prop in schema["properties"].items():
        if key not in d:
            continue
        value = d[key]
        if not _type_ok(value, prop):
            raise HarvestError(f"key {key!r}: {_shown(value)} is not of type {prop['type']}")
        if "enum" in prop and value not in prop["enum"]:
            raise HarvestError(f"key {key!r}: {_shown(value)} is not one of {prop['enum']}")
        items = prop.get("items")
        if items is not None and isinstance(value, list):
            for i, x in enumerate(value):
                if not _type_ok(x, items):
                    raise HarvestError(
                        f"key {key!r}: item {i} {_shown(x)} is not of type {items['type']}"
                    )
        bound = ranges.get(key)
        if bound is not None and value is not None:
            _in_range(key, value, bound)


def _shown(value: Any) -> str:
    """A JSON value on one short line (a string quoted, see :func:`show`)."""
    return show(value) if isinstance(value, str) else f"{value!r:.60}"


def _in_range(key: str, value: Any, bound: tuple) -> None:
    lo, hi = bound[0], bound[1]
    values = value if isinstance(value, list) else [value]
    if isinstance(value, list) and len(bound) > 2 and len(value) > bound[2]:
        raise HarvestError(f"key {key!r}: {len(value)} items, at most {bound[2]}")
    for i, x in enumerate(values):
        if lo <= x <= hi and (x * 0 == 0):  # the usual case; else number() says what is wrong
            continue
        what = f"key {key!r}" + (f": item {i}" if isinstance(value, list) else "")
        number(x, what, integer=isinstance(x, int), low=lo, high=hi)


def logged_instance(
    d: dict[str, Any], where: str = tp.INSTANCE
) -> tuple[Instance, tuple[float, float], np.ndarray]:
    """The instance, the SCARA links and the (m, 2) rail axes of an /instance message."""
    inst = instance_from_json(d, where)  # with the documented limits (MAX_ARMS, MAX_TARGETS)
    links = d["links"]
    if len(links) != 2 or not all(math.isfinite(x) and x > 0 for x in links):
        raise HarvestError(f"{where}: key 'links': expected two lengths > 0, got {links!r:.60}")
    axes = d.get("rail_axes")
    if axes is None:
        rails = inst.homes[:, :2].copy()
    else:
        ok = all(isinstance(p, list) and len(p) == 2 for p in axes) and len(axes) == inst.n_arms
        if not ok or not all(_TYPES["number"](x) for p in axes for x in p):
            raise HarvestError(
                f"{where}: key 'rail_axes': expected {inst.n_arms} (x, y) pairs of numbers"
            )
        rails = np.asarray(axes, dtype=float).reshape(inst.n_arms, 2)
    return inst, (float(links[0]), float(links[1])), rails


def _check_instance(topic: str, d: dict[str, Any], seen: set[bytes]) -> None:
    logged_instance(d, "instance")


def _check_status(topic: str, d: dict[str, Any], seen: set[bytes]) -> None:
    arm = topic.split("/")[1]
    if d["arm"] != arm:
        raise HarvestError(f"key 'arm': {show(d['arm'])} on the topic of {arm}")


_JSON_CHECKS: dict[str, Callable[[str, Any, set[bytes]], None]] = {
    tp.INSTANCE: _check_instance,
    "/arm_{k}/status": _check_status,
}


# --------------------------------------------------------------------------- protobuf

_FLOATS = (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT)
_MESSAGE, _ENUM = FieldDescriptor.TYPE_MESSAGE, FieldDescriptor.TYPE_ENUM
_TIMESTAMP = "google.protobuf.Timestamp"


def _parse_protobuf(cls: Any, data: bytes) -> Any:
    try:
        return cls.FromString(data)
    except (DecodeError, RecursionError, ValueError):
        raise HarvestError(f"not a valid {cls.DESCRIPTOR.full_name} protobuf message") from None


_FLAT_ITEMS, _NESTED, _FLOAT_ITEMS, _ENUM_VALUE, _TIME = range(5)


@dataclass(frozen=True)
class _Plan:
    """What :func:`_check_protobuf` checks in one message type.

    ``paths``: the dotted names of every float reached through singular fields only (a Pose's
    seven), read in one ``getter`` call; ``steps``: (kind, field, repeated, extra) for the rest:
    repeated messages of such floats only (``extra``: their plan), other nested messages,
    repeated floats, enums (``extra``: the enum), timestamps. Fields that can hold no wrong
    value (strings, integers, bools, bytes) are not visited."""

    paths: tuple[str, ...]
    getter: Callable[[Any], tuple[float, ...]] | None
    steps: tuple[tuple[int, str, bool, Any], ...]

    @property
    def empty(self) -> bool:
        return not self.paths and not self.steps


_PLANS: dict[str, _Plan] = {}


def _getter(paths: list[str]) -> Callable[[Any], tuple[float, ...]] | None:
    if not paths:
        return None
    if len(paths) == 1:
        one = operator.attrgetter(paths[0])
        return lambda m: (one(m),)
    return operator.attrgetter(*paths)


def _plan(desc: Any) -> _Plan:
    """The (cached) :class:`_Plan` of a message type."""
    plan = _PLANS.get(desc.full_name)
    if plan is not None:
        return plan
    paths: list[str] = []
    steps: list[tuple[int, str, bool, Any]] = []
    for fd in desc.fields:
        name, repeated = fd.name, fd.is_repeated
        if fd.type in _FLOATS:
            if repeated:
                steps.append((_FLOAT_ITEMS, name, True, None))
            else:
                paths.append(name)
        elif fd.type == _ENUM:
            steps.append((_ENUM_VALUE, name, repeated, fd.enum_type))
        elif fd.type == _MESSAGE:
            if fd.message_type.full_name == _TIMESTAMP:
                steps.append((_TIME, name, repeated, None))
                continue
            sub = _plan(fd.message_type)
            if sub.empty:
                continue
            if sub.steps:
                steps.append((_NESTED, name, repeated, None))
            elif repeated:
                steps.append((_FLAT_ITEMS, name, True, sub))
            else:
                paths += [f"{name}.{p}" for p in sub.paths]
    plan = _PLANS[desc.full_name] = _Plan(tuple(paths), _getter(paths), tuple(steps))
    return plan


def _finite(values: tuple[float, ...], paths: tuple[str, ...], where: str, field: str) -> None:
    # A sum of finite numbers is finite unless it overflows: only then look at each one.
    if math.isfinite(sum(values)):
        return
    for path, x in zip(paths, values, strict=True):
        if not math.isfinite(x):
            raise HarvestError(f"{where}{field}.{path} is {x!r}, not a finite number")


def _check_protobuf(msg: Any, where: str) -> None:
    """Every float finite, every enum known, every timestamp in range, recursively (the
    Foxglove schemas do not nest themselves, so the depth is the schema's). ``where`` names
    the message in errors (built into a field's name only when one is wrong)."""
    plan = _plan(msg.DESCRIPTOR)
    if plan.getter is not None:
        _finite(plan.getter(msg), plan.paths, where, "")
    for kind, name, repeated, extra in plan.steps:
        value = getattr(msg, name)
        if repeated:
            if not value:
                continue
            items = value
        else:
            items = (value,)
        if kind == _FLAT_ITEMS:
            getter, paths = extra.getter, extra.paths
            for item in items:
                _finite(getter(item), paths, where, "." + name)
        elif kind == _NESTED:
            for item in items:
                _check_protobuf(item, f"{where}.{name}")
        elif kind == _TIME:
            for item in items:
                if not _time_ok(item):
                    _check_timestamp(item, f"{where}.{name}")
        elif kind == _FLOAT_ITEMS:
            _finite(tuple(items), (name,) * len(items), where, "")
        else:
            for x in items:
                if x not in extra.values_by_number:
                    raise HarvestError(f"{where}.{name} {x} is not a {extra.name}")


def _check_timestamp(ts: Any, where: str) -> None:
    if not _time_ok(ts):
        raise HarvestError(
            f"{where} ({ts.seconds} s, {ts.nanos} ns) is not a time in [0, {MAX_TIME_S}] s"
        )


def _time_ok(ts: Any) -> bool:
    return 0 <= ts.seconds <= MAX_TIME_S and 0 <= ts.nanos < 10**9


#: Every frame the registry's /tf may hold -> its parent.
_FRAME_PARENTS = {
    tp.frame(k, part): tp.WORLD if parent == tp.WORLD else tp.frame(k, parent)
    for k in range(MAX_ARMS)
    for part, parent in tp.FRAME_PARENTS.items()
}


def _check_any_protobuf(topic: str, msg: Any, seen: set[bytes]) -> None:
    _check_protobuf(msg, msg.DESCRIPTOR.full_name)


def _check_tf(topic: str, msg: Any, seen: set[bytes]) -> None:
    """FrameTransforms, the most frequent message, checked field by field (what
    :func:`_check_protobuf` checks, faster), and each frame the registry's, with its parent."""
    for t in msg.transforms:
        ts, tr, r = t.timestamp, t.translation, t.rotation
        # A sum of finite numbers is finite unless it overflows: then look at each one.
        if not (_time_ok(ts) and math.isfinite(tr.x + tr.y + tr.z + r.x + r.y + r.z + r.w)):
            _check_protobuf(t, "foxglove.FrameTransforms.transforms")
        parent = _FRAME_PARENTS.get(t.child_frame_id)
        if parent is None:
            raise HarvestError(f"frame {show(t.child_frame_id)} is not a frame of an arm")
        if t.parent_frame_id != parent:
            raise HarvestError(
                f"frame {t.child_frame_id!r} has parent {show(t.parent_frame_id)}; its parent "
                f"frame is {parent!r}"
            )


def _check_scene(topic: str, msg: Any, seen: set[bytes]) -> None:
    """SceneUpdate: each entity as :func:`_check_protobuf` checks it, once per distinct entity
    (all but its timestamp, which is checked every time): a scene update repeats every apple,
    so checking each again would make reading a log quadratic in its apples."""
    where = "foxglove.SceneUpdate.entities"
    for d in msg.deletions:
        _check_protobuf(d, "foxglove.SceneUpdate.deletions")
    for e in msg.entities:
        if not _time_ok(e.timestamp):
            _check_timestamp(e.timestamp, f"{where}.timestamp")
        body = e.SerializeToString()
        # The encoding is canonical: the timestamp (field 1, under 128 bytes) comes first.
        key = body[2 + body[1] :] if body[:1] == b"\x0a" else body
        if key not in seen:
            _check_protobuf(e, where)
            seen.add(key)


def _check_joints(topic: str, msg: Any, seen: set[bytes]) -> None:
    """JointStates (one per /tf update of an arm), as :func:`_check_protobuf` would."""
    total = sum(j.position + j.velocity + j.acceleration + j.effort for j in msg.joints)
    if not (_time_ok(msg.timestamp) and math.isfinite(total)):
        _check_protobuf(msg, "foxglove.JointStates")


_ARM_NAMES = {tp.arm_name(k) for k in range(MAX_ARMS)}


def _event_value(kind: str, key: str, text: str) -> None:
    """One field of an /events line, by its key (see topics.EVENT_FIELDS)."""
    if key == "target" and not (kind == "decide" and text == "WAIT"):
        number(text, f"{kind}: 'target'", integer=True, low=0, high=MAX_TARGETS - 1, text=True)
    elif key in tp.EVENT_TIMES:
        number(text, f"{kind}: {key!r}", low=0, high=MAX_TIME_S, text=True)
    elif key == "z":  # a yield's height: any finite number
        number(text, f"{kind}: 'z'", text=True)


def _check_events(topic: str, msg: Any, seen: set[bytes]) -> None:
    _check_protobuf(msg, "foxglove.Log")
    if msg.name != "episode" and msg.name not in _ARM_NAMES:
        raise HarvestError(f"name {show(msg.name)} is neither 'episode' nor an arm")
    kind, fields = tp.parse_event(msg.message)
    for key in tp.EVENT_FIELDS.get(kind, ()):
        if key not in fields:
            raise HarvestError(f"{kind} without {key!r}: {show(msg.message, 100)}")
        _event_value(kind, key, fields[key])


_PROTOBUF_CHECKS: dict[str, Callable[[str, Any, set[bytes]], None]] = {
    "foxglove.FrameTransforms": _check_tf,
    "foxglove.JointStates": _check_joints,
    "foxglove.Log": _check_events,
    "foxglove.SceneUpdate": _check_scene,
}
