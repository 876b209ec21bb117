"""Protobuf wire encoding of the Foxglove messages the recorder writes on every tick.

Building a foxglove-sdk message object costs about a microsecond per nested object and the
recorder would build thousands per episode (issue #6: writing must stay cheap next to the
episode's compute), so the hot messages (FrameTransforms, SceneUpdate, Log, JointStates) are
encoded here directly, to the bytes the SDK's own ``encode()`` gives (proto3 canonical form:
fields in number order, zero scalars left out, an unset message field absent, a set one present even
when empty). ``tests/test_logging.py`` compares both byte for byte, and every message of a log
decodes with the ``foxglove-schemas-protobuf`` classes. The schemas themselves still come from
the SDK (``fm.FrameTransforms.get_schema()``), so Foxglove sees exactly the channels it knows.

Field numbers are read from those classes' descriptors, not typed in.
"""

from __future__ import annotations

import struct
from itertools import chain

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform as _FT
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms as _FTs
from foxglove_schemas_protobuf.JointState_pb2 import JointState as _JS
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates as _JSs
from foxglove_schemas_protobuf.Log_pb2 import Log as _Log
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity as _SE
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate as _SU

_LEN, _I64, _VARINT = 2, 1, 0
_chain = chain.from_iterable
_double = struct.Struct("<d").pack


def _num(cls: type, name: str) -> int:
    return cls.DESCRIPTOR.fields_by_name[name].number  # type: ignore[attr-defined]


_SMALL = [bytes((i,)) for i in range(128)]


def varint(n: int) -> bytes:
    """``n`` >= 0 as a protobuf varint."""
    if n < 128:
        return _SMALL[n]
    if n < 16384:
        return bytes((n & 0x7F | 0x80, n >> 7))
    out = bytearray()
    while n > 0x7F:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


def length_delimited(field: int, data: bytes) -> bytes:
    """A string, bytes or nested-message field."""
    return tag(field, _LEN) + varint(len(data)) + data


def doubles(values: tuple[float, ...]) -> bytes:
    """A message of double fields 1, 2, ... (Vector3, Quaternion), zeros left out."""
    return b"".join(tag(i, _I64) + _double(v) for i, v in enumerate(values, start=1) if v != 0.0)


_TS_FIELD = tag(1, _LEN)  # every message here has its timestamp as field 1


def timestamp_field(ns: int) -> bytes:
    """Field 1 (``timestamp``, a google.protobuf.Timestamp) of the instant ``ns``."""
    sec, nsec = divmod(ns, 1_000_000_000)
    body = (tag(1, _VARINT) + varint(sec) if sec else b"") + (
        tag(2, _VARINT) + varint(nsec) if nsec else b""
    )
    return _TS_FIELD + varint(len(body)) + body


# --------------------------------------------------------------------------- FrameTransforms

_FT_PARENT = _num(_FT, "parent_frame_id")
_FT_CHILD = _num(_FT, "child_frame_id")
_FT_TRANSLATION = _num(_FT, "translation")
_FT_ROTATION = _num(_FT, "rotation")
_FTS_TRANSFORMS = _num(_FTs, "transforms")
assert _num(_FT, "timestamp") == _num(_SE, "timestamp") == _num(_Log, "timestamp") == 1
assert _num(_JSs, "timestamp") == 1


def frame_prefix(parent: str, child: str) -> bytes:
    """The constant part of a FrameTransform between two frames (after its timestamp)."""
    return length_delimited(_FT_PARENT, parent.encode()) + length_delimited(
        _FT_CHILD, child.encode()
    )


def frame_transform(
    ts: bytes,
    prefix: bytes,
    translation: tuple[float, float, float],
    rotation: tuple[float, float, float, float],
) -> bytes:
    """One FrameTransform: ``ts`` from :func:`timestamp_field`, ``prefix`` from
    :func:`frame_prefix`; the rotation is (x, y, z, w)."""
    return (
        ts
        + prefix
        + length_delimited(_FT_TRANSLATION, doubles(translation))
        + length_delimited(_FT_ROTATION, doubles(rotation))
    )


_FTS_TAG = tag(_FTS_TRANSFORMS, _LEN)


def frame_transforms_tag() -> bytes:
    """The tag of FrameTransforms' ``transforms`` field: an encoded FrameTransform ``body`` is
    the entry ``tag + varint(len(body)) + body``, and entries joined are one message."""
    return _FTS_TAG


def frame_transforms(transforms: list[bytes]) -> bytes:
    """A FrameTransforms message of encoded FrameTransform bodies."""
    t = _FTS_TAG
    return b"".join([t + varint(len(body)) + body for body in transforms])


# --------------------------------------------------------------------------- SceneUpdate

_SU_TAG = tag(_num(_SU, "entities"), _LEN)


def scene_update(ts: bytes, entity_bodies: list[bytes]) -> bytes:
    """A SceneUpdate whose entities are ``ts`` + each body, a body being the SDK's encoding of a
    SceneEntity without its timestamp (field 1 goes first, so the bytes stay canonical)."""
    t, n = _SU_TAG, len(ts)
    return b"".join([t + varint(n + len(body)) + ts + body for body in entity_bodies])


# --------------------------------------------------------------------------- Log

_LOG_LEVEL = _num(_Log, "level")
_LOG_MESSAGE = _num(_Log, "message")
_LOG_NAME = _num(_Log, "name")


def log(ts: bytes, level: int, message: str, name: str) -> bytes:
    """A foxglove.Log (``level`` as the LogLevel enum's number)."""
    return (
        ts
        + (tag(_LOG_LEVEL, _VARINT) + varint(level) if level else b"")
        + (length_delimited(_LOG_MESSAGE, message.encode()) if message else b"")
        + (length_delimited(_LOG_NAME, name.encode()) if name else b"")
    )


# --------------------------------------------------------------------------- JointStates

_JSS_TAG = tag(_num(_JSs, "joints"), _LEN)
_JS_NAME = _num(_JS, "name")
_JS_POSITION = tag(_num(_JS, "position"), _I64)  # an optional double: written even when 0


class JointStatesEncoder:
    """foxglove.JointStates of fixed joint names: each JointState's bytes up to its position
    never change, so one ``struct`` packs the whole message body after its timestamp."""

    def __init__(self, names: tuple[str, ...]) -> None:
        heads = [length_delimited(_JS_NAME, n.encode()) + _JS_POSITION for n in names]
        prefixes = [_JSS_TAG + varint(len(h) + 8) + h for h in heads]
        self._prefixes = prefixes
        self._struct = struct.Struct("<" + "".join(f"{len(p)}sd" for p in prefixes))

        if len(names) == 6:  # an arm's joints: the arguments spelled out pack 4x faster
            self.encode = self._encode6  # type: ignore[method-assign]

    def encode(self, ts: bytes, positions: tuple[float, ...]) -> bytes:
        """The message at ``ts`` (:func:`timestamp_field`) with the joints at ``positions``."""
        return ts + self._struct.pack(*_chain(zip(self._prefixes, positions, strict=True)))

    def _encode6(self, ts: bytes, positions: tuple[float, ...]) -> bytes:
        p = self._prefixes
        q0, q1, q2, q3, q4, q5 = positions
        return ts + self._struct.pack(p[0], q0, p[1], q1, p[2], q2, p[3], q3, p[4], q4, p[5], q5)
