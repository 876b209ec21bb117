"""Read an episode log back: a summary for people and a check for machines.

The reader walks the file's records in order (``mcap``'s StreamReader) rather than through
its index, for two reasons: the check needs the messages in the order they were written
(time order is one of the rules), and a file whose writer never closed (a killed run) has no
index at all but its finished chunks still read. A closed file with a corrupt chunk is read
again through its summary's chunk index, chunk by chunk, so only that chunk's messages are
lost, and the check names its byte range.

Every message goes through one decoding layer, :func:`marl_harvest.logging.decoding.decode_message`
(Foxglove protobuf classes of ``foxglove-schemas-protobuf``, the JSON schemas of
:mod:`marl_harvest.logging.topics`, the reader's ranges), once, as it is read: a message that
does not decode or breaks its schema is a :class:`HarvestError` naming the file, the
message's index (in file order, from 0) and its topic, and so is a file beyond the reader's
limits (:data:`MAX_LOG_BYTES`, :data:`MAX_LOG_MESSAGES`, :data:`MAX_MESSAGE_BYTES`,
:data:`MAX_CHUNK_BYTES`). The summary, the check and the drawing then only meet valid
messages. Damage that only loses messages (a file cut short, a chunk whose CRC fails) is not
an error: the check reports it.
"""

from __future__ import annotations

import math
import os
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log as LogMsg
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk

from marl_harvest.logging import topics as tp
from marl_harvest.logging.decoding import (
    PROTOBUF_CLASSES,
    decode_message,
    logged_instance,
    plain_name,
    registry_entry,
)
from marl_harvest.problem import (
    MAKESPAN_RTOL,
    HarvestError,
    Instance,
    Pick,
    Plan,
    Yield,
    validate,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: The reader's limits: the largest file, and the most bytes all its messages hold together.
MAX_LOG_BYTES = 1 << 30
#: The most messages a log may hold.
MAX_LOG_MESSAGES = 2_000_000
#: The largest single message.
MAX_MESSAGE_BYTES = 64 << 20
#: The most bytes one chunk may inflate to.
MAX_CHUNK_BYTES = 256 << 20


@dataclass(frozen=True)
class LogMessage:
    topic: str
    schema: str
    encoding: str  # the channel's message encoding
    log_time: int
    publish_time: int
    data: bytes
    #: The decoded, checked message (None on a topic the registry does not know).
    value: Any = None
    schema_encoding: str = ""


@dataclass
class EpisodeLog:
    """Everything read from one file, in file order."""

    path: Path
    size: int
    library: str = ""
    #: topic -> (message encoding, schema name, schema encoding)
    channels: dict[str, tuple[str, str, str]] = field(default_factory=dict)
    messages: list[LogMessage] = field(default_factory=list)
    #: False when the file ends before its footer (the writer never closed it).
    has_footer: bool = False
    read_error: str | None = None
    #: topic -> message count, from the summary's statistics record (None without one).
    indexed_counts: dict[str, int] | None = None
    #: (first byte, end byte, error) of every chunk that could not be read, when the file was
    #: read through its summary's chunk index (a closed file with corrupt bytes).
    bad_chunks: list[tuple[int, int, str]] = field(default_factory=list)

    def counts(self) -> Counter[str]:
        return Counter(m.topic for m in self.messages)

    def on(self, topic: str) -> list[LogMessage]:
        return [m for m in self.messages if m.topic == topic]


class _Messages:
    """The messages of one file as they are read: each decoded and checked once
    (:func:`decode_message`), counted against the reader's limits; errors name the file, the
    message's index and its topic."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.items: list[LogMessage] = []
        self.bytes = 0
        self.seen: set[bytes] = set()  # parts of messages already checked (decode_message)

    def add(self, rec: Message, ch: Channel | None, sc: Schema | None) -> LogMessage:
        i = len(self.items)
        if ch is None:
            raise HarvestError(
                f"{self.path}: message {i}: on channel {rec.channel_id}, which the file never "
                "defines"
            )
        where = f"{self.path}: message {i} ({plain_name(ch.topic)})"
        if i >= MAX_LOG_MESSAGES:
            raise HarvestError(
                f"{self.path}: more than {MAX_LOG_MESSAGES} messages, the reader's limit"
            )
        size = len(rec.data)
        self.bytes += size
        if size > MAX_MESSAGE_BYTES or self.bytes > MAX_LOG_BYTES:
            raise HarvestError(
                f"{where}: {size} bytes; the reader's limits are {MAX_MESSAGE_BYTES} bytes per "
                f"message and {MAX_LOG_BYTES} bytes in all"
            )
        name, senc = (sc.name, sc.encoding) if sc is not None else ("", "")
        try:
            value = decode_message(ch.topic, ch.message_encoding, name, senc, rec.data, self.seen)
        except HarvestError as e:
            raise HarvestError(f"{where}: {e}") from None
        msg = LogMessage(
            ch.topic, name, ch.message_encoding, rec.log_time, rec.publish_time, rec.data,
            value, senc,
        )  # fmt: skip
        self.items.append(msg)
        return msg


def _records(chunk: Chunk, path: Path) -> list[Any]:
    """A chunk's records, once its inflated size is within the reader's limit."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise HarvestError(
            f"{path}: a chunk inflates to {chunk.uncompressed_size} bytes, more than the "
            f"reader's limit of {MAX_CHUNK_BYTES}"
        )
    return breakup_chunk(chunk, validate_crc=True)


def read_log(path: str | os.PathLike) -> EpisodeLog:
    """Read every record and decode every message; HarvestError (one line, naming the file,
    and for a message its index and topic) if it is not an MCAP file, exceeds the reader's
    limits or holds a message that breaks its schema."""
    p = Path(path)
    if not p.exists():
        raise HarvestError(f"{p}: file not found")
    if not p.is_file():
        raise HarvestError(f"{p}: not a file")
    size = p.stat().st_size
    if size > MAX_LOG_BYTES:
        raise HarvestError(f"{p}: {size} bytes, more than the reader's limit of {MAX_LOG_BYTES}")
    log = EpisodeLog(path=p, size=size)
    schemas: dict[int, Schema] = {}
    chans: dict[int, Channel] = {}
    out = _Messages(p)
    with open(p, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise HarvestError(f"{p}: not an MCAP file (it does not start with the MCAP magic)")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size)
        try:
            for top in reader.records:
                for rec in _records(top, p) if isinstance(top, Chunk) else (top,):
                    if isinstance(rec, Message):
                        ch = chans.get(rec.channel_id)
                        out.add(rec, ch, schemas.get(ch.schema_id) if ch else None)
                    elif isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        chans[rec.id] = rec
                        sc = schemas.get(rec.schema_id)
                        log.channels[rec.topic] = (
                            rec.message_encoding,
                            sc.name if sc else "",
                            sc.encoding if sc else "",
                        )
                    elif isinstance(rec, Header):
                        log.library = rec.library
                    elif isinstance(rec, Statistics):
                        log.indexed_counts = {
                            chans[c].topic: k
                            for c, k in rec.channel_message_counts.items()
                            if c in chans
                        }
                    elif isinstance(rec, Footer):
                        log.has_footer = True
        except HarvestError:
            raise
        except Exception as e:  # noqa: BLE001 - a cut-off or corrupt tail: keep what was read
            log.read_error = _why(e)
    log.messages = out.items
    if log.read_error is not None and _closed(p):
        _read_indexed(p, log)  # corrupt, not cut: read on through the index
    if not log.has_footer and log.read_error is None:
        log.read_error = "the file ends before its footer"
    return log


def _why(e: BaseException) -> str:
    """An error of the mcap reader, on one line."""
    return " ".join(f"{type(e).__name__}: {e}".split())[:300]


def _closed(p: Path) -> bool:
    """The file ends with the MCAP magic: its writer closed it (footer and summary written)."""
    size = p.stat().st_size
    if size < 2 * len(MCAP_MAGIC):
        return False
    with open(p, "rb") as f:
        f.seek(size - len(MCAP_MAGIC))
        return f.read() == MCAP_MAGIC


def _read_indexed(p: Path, log: EpisodeLog) -> None:
    """Read a closed file chunk by chunk through its summary's chunk index, so a corrupt chunk
    costs its own messages only; each unreadable chunk goes to ``log.bad_chunks`` with its
    byte range. Leaves ``log`` as the stream read it when there is no usable summary."""
    try:
        with open(p, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - no summary to read through: the stream's result stands
        return
    if summary is None or not summary.chunk_indexes:
        return
    out = _Messages(p)
    bad: list[tuple[int, int, str]] = []
    chans, schemas = summary.channels, summary.schemas
    with open(p, "rb") as f:
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset)
            try:
                reader = StreamReader(
                    f, skip_magic=True, emit_chunks=True, validate_crcs=True,
                    record_size_limit=log.size,
                )  # fmt: skip
                chunk = next(iter(reader.records))
                if not isinstance(chunk, Chunk):
                    raise McapError(f"no chunk record at byte {ci.chunk_start_offset}")
                got = [r for r in _records(chunk, p) if isinstance(r, Message)]
            except HarvestError:
                raise
            except Exception as e:  # noqa: BLE001 - any way a chunk is unreadable
                end = ci.chunk_start_offset + ci.chunk_length
                bad.append((ci.chunk_start_offset, end, _why(e)))
                continue
            for rec in got:
                ch = chans.get(rec.channel_id)
                out.add(rec, ch, schemas.get(ch.schema_id) if ch else None)
    for ch in chans.values():
        sc = schemas.get(ch.schema_id)
        log.channels[ch.topic] = (
            ch.message_encoding, sc.name if sc else "", sc.encoding if sc else ""
        )  # fmt: skip
    if summary.statistics is not None:
        counts = summary.statistics.channel_message_counts
        log.indexed_counts = {chans[c].topic: k for c, k in counts.items() if c in chans}
    log.messages, log.bad_chunks = out.items, bad
    log.has_footer, log.read_error = True, None


def decode(msg: LogMessage) -> Any:
    """The message as a Foxglove protobuf object or a JSON dict, checked against its schema
    (as :func:`read_log` decoded it; a message made by hand is decoded now). HarvestError if
    it cannot be, or if its topic is not in the registry."""
    if msg.value is not None:
        return msg.value
    value = decode_message(msg.topic, msg.encoding, msg.schema, msg.schema_encoding, msg.data)
    if value is None:
        raise HarvestError(f"{plain_name(msg.topic)}: not a topic of the registry")
    return value


# --------------------------------------------------------------------------- the episode


@dataclass
class Event:
    t_ns: int
    name: str  # arm_k or episode
    kind: str
    fields: dict[str, str]

    def arm(self) -> int:
        return int(self.name.removeprefix("arm_")) if self.name.startswith("arm_") else -1


@dataclass
class LoggedEpisode:
    """The episode a log tells: instance, header and summary, events, and the plan they make."""

    instance: Instance | None
    links: tuple[float, float] | None
    header: dict[str, Any] | None
    summary: dict[str, Any] | None  # the last /episode message, unless it says "running"
    events: list[Event]
    problems: list[str]  # what could not be read
    #: (m, 2) rail axes the arms' base frames stand on (the homes' x, y in analytic logs).
    rails: np.ndarray | None = None

    @property
    def backend(self) -> str:
        """``analytic`` (the duration model) or ``pybullet`` (times measured in physics)."""
        return str(self.meta.get("backend") or "analytic")

    @property
    def complete(self) -> bool:
        return self.summary is not None and self.summary.get("status") == "complete"

    @property
    def meta(self) -> dict[str, Any]:
        return self.summary or self.header or {}

    def cut_short(self) -> str | None:
        """Why the episode is incomplete, or None when it finished."""
        if self.complete:
            return None
        if self.summary is not None and self.summary.get("status") == "aborted":
            return f"aborted: {self.summary.get('error') or 'no reason given'}"
        return "no final /episode summary (the run stopped before it finished)"

    def picks(self) -> list[Event]:
        return [e for e in self.events if e.kind == "pick_start"]

    def plan(self) -> Plan:
        """The plan the /events pick_start lines make (exact start times): in a physics log the
        successful picks (a failed move starts with ``attempt_start``)."""
        m = (
            self.instance.n_arms
            if self.instance is not None
            else 1 + max((e.arm() for e in self.events), default=0)
        )
        routes: list[list[Pick]] = [[] for _ in range(m)]
        yields: list[list[Yield]] = [[] for _ in range(m)]
        ends = []
        for e in self.events:
            k = e.arm()
            if not 0 <= k < m or e.kind not in ("pick_start", "yield_start"):
                continue
            if e.kind == "pick_start":
                routes[k].append(Pick(int(e.fields["target"]), float(e.fields["t"])))
            else:  # a yield (docs/rules.md §5)
                t, z = float(e.fields["t"]), float(e.fields["z"])
                yields[k].append(Yield(len(routes[k]), t, z))
            ends.append(float(e.fields["end"]))
        ms = self.meta.get("makespan")
        plan = Plan(routes=routes, makespan=float(ms) if ms is not None else max(ends, default=0.0))
        if any(yields):
            plan.yields = yields
        return plan


def episode_of(log: EpisodeLog) -> LoggedEpisode:
    problems: list[str] = []
    inst, links, header, summary, rails = None, None, None, None, None
    inst_msgs = log.on(tp.INSTANCE)
    if len(inst_msgs) != 1:
        problems.append(f"{tp.INSTANCE}: expected 1 message, found {len(inst_msgs)}")
    if inst_msgs:
        try:  # read_log checked it (decoding.logged_instance); a hand-made log may fail here
            inst, links, rails = logged_instance(decode(inst_msgs[0]))
        except HarvestError as e:
            problems.append(f"{tp.INSTANCE}: {e}")
    eps = []
    for msg in log.on(tp.EPISODE):
        try:
            eps.append(decode(msg))
        except ValueError as e:
            problems.append(f"{tp.EPISODE}: {e}")
    if eps:
        header = eps[0]
        if eps[-1].get("status") != "running":
            summary = eps[-1]
    events = []
    for msg in log.on(tp.EVENTS):
        try:
            lm = decode(msg)
        except ValueError as e:
            problems.append(f"{tp.EVENTS}: {e}")
            continue
        kind, fields = tp.parse_event(lm.message)
        events.append(Event(msg.log_time, lm.name, kind, fields))
    return LoggedEpisode(inst, links, header, summary, events, problems, rails)


# --------------------------------------------------------------------------- check


def _close(a: float, b: float, rtol: float = 1e-9) -> bool:
    return abs(a - b) <= rtol * max(1.0, abs(a), abs(b))


def check_log(log: EpisodeLog, ep: LoggedEpisode | None = None) -> list[str]:
    """Every way the log breaks its contract (empty when it is a complete, valid episode).

    A file with corrupt chunks gets one line per chunk (its byte range), one with the count of
    messages lost, and one counting what follows from the loss (with the first of them).

    An analytic log's plan must follow the rules (ends at ``start + |p - q| / v + g``, ``validate``
    clean). A physics log (``/episode`` backend ``pybullet``) has measured times and its safety
    mask's own margin, so instead: every apple picked once, each arm's moves in sequence,
    every failed move failing and ending as announced with its apple free again, a collision
    naming another arm, and the summary's collision and failure counts."""
    out = _check_log(log, ep)
    if not log.bad_chunks:
        return out
    causes = 1 + len(log.bad_chunks)
    rest = out[causes:]
    if rest:
        return out[:causes] + [f"{len(rest)} problems follow from the lost messages ({rest[0]})"]
    return out


def _check_log(log: EpisodeLog, ep: LoggedEpisode | None) -> list[str]:
    ep = episode_of(log) if ep is None else ep
    out: list[str] = []
    if log.read_error:
        out.append(f"file cut short: {log.read_error} (its writer never closed it)")
    for a, b, why in log.bad_chunks:
        out.append(f"corrupt chunk at bytes {a}..{b} ({why}): its messages are lost")
    if log.bad_chunks:
        lost = sum((log.indexed_counts or {}).values()) - len(log.messages)
        out.append(
            f"read on through the index past {len(log.bad_chunks)} corrupt chunk(s): "
            f"{len(log.messages)} messages read, {lost} lost"
        )
    # Every channel as the registry says (for the instance's arm count), every message
    # decodes, timestamps in order.
    registry = tp.topic_names(ep.instance.n_arms) if ep.instance is not None else {}
    for topic, (enc, name, senc) in sorted(log.channels.items()):
        entry = registry.get(topic)
        want = "jsonschema" if enc == "json" else enc
        known = name in (PROTOBUF_CLASSES if enc == "protobuf" else tp.JSON_SCHEMAS)
        shown = plain_name(topic)  # (names from the file: one line each)
        if entry is None and registry:
            out.append(f"{shown}: not a topic of the registry (logging/topics.py)")
        elif entry is not None and (entry.encoding, entry.schema) != (enc, name):
            out.append(
                f"{shown}: {enc!r:.40} {name!r:.60}, the registry says {entry.encoding} "
                f"{entry.schema!r}"
            )
        elif not known or senc != want:
            out.append(
                f"{shown}: unknown schema {name!r:.60} ({senc or 'none'!r:.40}, messages "
                f"{enc!r:.40})"
            )
    last, bad_order, bad_stamp, bad_decode = -1, 0, 0, 0
    first_problem: dict[str, str] = {}
    for msg in log.messages:
        if msg.log_time < last:
            bad_order += 1
            first_problem.setdefault("order", f"{msg.topic} at {msg.log_time} ns after {last} ns")
        last = max(last, msg.log_time)
        if msg.publish_time != msg.log_time:
            bad_stamp += 1
            first_problem.setdefault("stamp", f"{msg.topic}: publish time != log time")
        if msg.value is None and registry_entry(msg.topic) is None:
            continue  # not decoded: its topic is reported above
        try:
            obj = decode(msg)  # decoded by read_log already, unless the log was made by hand
        except HarvestError as e:
            bad_decode += 1
            first_problem.setdefault("decode", f"{msg.topic}: {e}")
            continue
        stamps = _stamps(msg.topic, obj)
        if any(s != msg.log_time for s in stamps):
            bad_stamp += 1
            first_problem.setdefault("stamp", f"{msg.topic}: a header time != log time")
    for key, count, what in (
        ("order", bad_order, "out of time order"),
        ("stamp", bad_stamp, "with inconsistent timestamps"),
        ("decode", bad_decode, "that do not decode"),
    ):
        if count:
            out.append(f"{count} messages {what} (first: {first_problem[key]})")
    counts = log.counts()
    if log.indexed_counts is not None and not log.bad_chunks:  # else: counted above
        for topic in sorted(set(counts) | set(log.indexed_counts)):
            if counts.get(topic, 0) != log.indexed_counts.get(topic, 0):
                out.append(
                    f"{topic}: {counts.get(topic, 0)} messages in the file, "
                    f"{log.indexed_counts.get(topic, 0)} in its summary statistics"
                )
    out += ep.problems
    inst = ep.instance
    if inst is None:
        out.append("no instance in the log: cannot check the plan")
        return out
    for topic in registry:
        if topic not in log.channels:
            out.append(f"{topic}: topic missing")
    why = ep.cut_short()
    if why is not None:
        out.append(f"episode cut short: {why}")
    out += _check_events(inst, ep, log)
    if ep.complete:
        out += _check_final(log, inst, ep)
    return out


def _stamps(topic: str, obj: Any) -> list[int]:
    """The header timestamps inside a decoded message (ns since the epoch)."""
    if isinstance(obj, FrameTransforms):
        return [t.timestamp.ToNanoseconds() for t in obj.transforms]
    if isinstance(obj, SceneUpdate):
        return [e.timestamp.ToNanoseconds() for e in obj.entities]
    if isinstance(obj, LogMsg | JointStates):
        return [obj.timestamp.ToNanoseconds()]
    if isinstance(obj, dict) and "clock" in obj:
        return [tp.START_NS + round(float(obj["clock"]) * 1e9)]
    return []


def _check_events(inst: Instance, ep: LoggedEpisode, log: EpisodeLog) -> list[str]:
    out: list[str] = []
    n = inst.n_targets
    physics = ep.backend == "pybullet"
    # One cause often breaks every apple (a run cut short): per kind of problem, a few lines
    # as they are, else one line with the count and the first (see _once).
    unknown, misplaced, malformed, counts, names, ends = [], [], [], [], [], []
    starts: dict[int, list[Event]] = defaultdict(list)
    dones: dict[int, list[Event]] = defaultdict(list)
    for e in ep.events:
        if e.kind not in tp.EVENT_KINDS:
            unknown.append(f"/events: unknown event kind {e.kind!r}")
        elif e.kind in tp.PHYSICS_EVENT_KINDS and not physics:
            misplaced.append(f"/events: {e.kind} (a failed physics move) in an {ep.backend} log")
        if e.kind in ("pick_start", "pick_done"):
            try:
                j = int(e.fields["target"])
                float(e.fields["t"])
            except (KeyError, ValueError):
                malformed.append(f"/events: malformed {e.kind} line {e.fields}")
                continue
            (starts if e.kind == "pick_start" else dones)[j].append(e)
    for j in range(n):
        s, d = starts.get(j, []), dones.get(j, [])
        if len(s) != 1 or len(d) != 1:
            counts.append(
                f"apple {j}: {len(s)} pick_start and {len(d)} pick_done events, need 1 each"
            )
            continue
        s0, d0 = s[0], d[0]
        if s0.name != d0.name:
            names.append(f"apple {j}: started by {s0.name}, finished by {d0.name}")
        end = float(s0.fields["end"])
        if not _close(float(d0.fields["t"]), end):
            ends.append(f"apple {j}: pick_done at {d0.fields['t']}, pick_start said end={end!r}")
    out += _once(unknown, "unknown event kinds")
    out += _once(misplaced, "physics events in a non-physics log")
    out += _once(malformed, "malformed pick events")
    out += _once(counts, "apples without exactly one pick_start and one pick_done")
    out += _once(names, "apples started and finished by different arms")
    out += _once(ends, "apples whose pick_done is not at the end their pick_start said")
    extra = sorted(set(starts) - set(range(n)))
    if extra:
        out.append(f"/events: picks of targets not in the instance: {extra}")
    if physics:
        # Measured times: no d / v + g to check, and the analytic rule was only the safety
        # mask (with its own margin); check the physics' own promises instead.
        return out + _check_physics(inst, ep, log)
    # Ends follow from the instance (docs/rules.md §3), and the plan obeys every rule.
    plan = ep.plan()
    wrong_end = []
    for k, route in enumerate(plan.routes):
        p = inst.homes[k]
        for pick in route:
            if not 0 <= pick.target < n:
                break
            q = inst.targets[pick.target]
            said = float(starts[pick.target][0].fields["end"])
            if not _close(pick.start + inst.duration(p, q), said):
                wrong_end.append(f"apple {pick.target}: end {said!r} is not start + |p-q|/v + g")
            p = q
    out += _once(wrong_end, "apples whose end is not start + |p-q|/v + g")
    if not out:
        broken = [f"plan rebuilt from /events: {v}" for v in validate(inst, plan)]
        out += _once(broken, "rules the plan rebuilt from /events breaks")
    return out


def _once(lines: list[str], what: str, keep: int = 3) -> list[str]:
    """Up to ``keep`` problems as they are; more, as one line: how many, and the first."""
    if len(lines) <= keep:
        return lines
    return [f"{len(lines)} {what} (first: {lines[0]})"]


@dataclass
class _Move:
    """One move of a physics log, rebuilt from its /events lines."""

    arm: int
    target: int
    start: float
    end: float
    failed_at: float | None  # None: a successful pick
    stop: float  # arrival (pick) or failure (attempt)

    @property
    def free_at(self) -> float:
        """When its apple is free for another move (never again after a pick)."""
        return math.inf if self.failed_at is None else self.failed_at


def _floats(e: Event, *keys: str) -> list[float]:
    return [float(e.fields[k]) for k in keys]


def _check_physics(inst: Instance, ep: LoggedEpisode, log: EpisodeLog) -> list[str]:
    """A physics log: each arm's moves never overlap; every failed move is followed by its
    failure (at ``failed_at``) and its end (``pick_failed`` at ``end``), and its apple is free
    again from the failure on (in /events and in /scene); a collision names another arm."""
    out: list[str] = []
    n, m = inst.n_targets, inst.n_arms
    moves: list[_Move] = []
    fails: dict[tuple[int, int], list[Event]] = defaultdict(list)
    ended: dict[tuple[int, int], list[Event]] = defaultdict(list)
    grasps: dict[tuple[int, int], list[float]] = defaultdict(list)
    for e in ep.events:
        try:
            if e.kind == "pick_start":
                t, arrive, end = _floats(e, "t", "arrive", "end")
                moves.append(_Move(e.arm(), int(e.fields["target"]), t, end, None, arrive))
                if not t - 1e-9 <= arrive <= end + 1e-9:
                    out.append(f"{e.name}: pick of {e.fields['target']} arrives outside [t, end]")
            elif e.kind == "attempt_start":
                t, at, end = _floats(e, "t", "failed_at", "end")
                moves.append(_Move(e.arm(), int(e.fields["target"]), t, end, at, at))
                if not t - 1e-9 <= at <= end + 1e-9:
                    out.append(f"{e.name}: attempt at {e.fields['target']} fails outside [t, end]")
            elif e.kind in ("collision", "rejected"):
                float(e.fields["t"])
                fails[e.arm(), int(e.fields["target"])].append(e)
            elif e.kind == "pick_failed":
                float(e.fields["t"])
                ended[e.arm(), int(e.fields["target"])].append(e)
            elif e.kind == "grasp_start":
                grasps[e.arm(), int(e.fields["target"])].append(float(e.fields["t"]))
        except (KeyError, ValueError):
            out.append(f"/events: malformed {e.kind} line {e.fields}")
    bad = sorted(
        {(mv.arm, mv.target) for mv in moves if not (0 <= mv.arm < m and 0 <= mv.target < n)}
    )
    if bad:
        return out + [f"/events: moves of arms or targets not in the instance: {bad[:5]}"]

    by_arm: dict[int, list[_Move]] = defaultdict(list)
    by_apple: dict[int, list[_Move]] = defaultdict(list)
    attempts: dict[tuple[int, int], list[_Move]] = defaultdict(list)
    for mv in moves:
        by_arm[mv.arm].append(mv)
        by_apple[mv.target].append(mv)
        if mv.failed_at is not None:
            attempts[mv.arm, mv.target].append(mv)
        elif grasps.get((mv.arm, mv.target)) != [mv.stop]:
            out.append(f"apple {mv.target}: no grasp_start of {tp.arm_name(mv.arm)} at its arrival")
    for k, ms in sorted(by_arm.items()):
        ms.sort(key=lambda mv: mv.start)
        for a, b in zip(ms, ms[1:], strict=False):
            if b.start < a.end and not _close(b.start, a.end):
                out.append(
                    f"{tp.arm_name(k)}: the move to {b.target} at t={b.start!r} starts before the "
                    f"move to {a.target} ends (t={a.end!r})"
                )
    for key in sorted(set(attempts) | set(fails) | set(ended)):
        att, fl, en = attempts.get(key, []), fails.get(key, []), ended.get(key, [])
        who = f"{tp.arm_name(key[0])}, apple {key[1]}"
        if not len(att) == len(fl) == len(en):
            out.append(
                f"{who}: {len(att)} attempt_start, {len(fl)} collision/rejected and {len(en)} "
                "pick_failed events, need as many of each"
            )
            continue
        for mv, f, d in zip(att, fl, en, strict=True):
            if not _close(float(f.fields["t"]), mv.stop):
                out.append(f"{who}: {f.kind} at {f.fields['t']}, attempt_start said {mv.stop!r}")
            if not _close(float(d.fields["t"]), mv.end):
                out.append(f"{who}: pick_failed at {d.fields['t']}, attempt_start said {mv.end!r}")
            if f.kind == "collision":  # (the other arm may stand still: idle arms collide too)
                other = f.fields.get("other", "")
                j = int(other.removeprefix("arm_")) if other.removeprefix("arm_").isdigit() else -1
                if not (0 <= j < m and j != key[0]):
                    out.append(f"{who}: collision with {other!r}, not another arm")
    # One move at a time per apple: the next starts once the previous failed; none after the
    # pick. And /scene shows the apple waiting again when its move failed.
    scenes = _scene_states(log)
    for j, ms in sorted(by_apple.items()):
        ms.sort(key=lambda mv: mv.start)
        for a, b in zip(ms, ms[1:], strict=False):
            if b.start < a.free_at and not _close(b.start, a.free_at):
                what = "was picked" if a.failed_at is None else f"was free again (t={a.free_at!r})"
                out.append(
                    f"apple {j}: {tp.arm_name(b.arm)} starts on it at t={b.start!r} before it "
                    f"{what} by {tp.arm_name(a.arm)}'s move"
                )
        for i, mv in enumerate(ms):
            if mv.failed_at is None or (i + 1 < len(ms) and _close(ms[i + 1].start, mv.stop)):
                continue  # retaken at that very instant: the scene shows it claimed again
            state = _state_at(scenes, j, tp.START_NS + round(mv.stop * 1e9))
            if state != "waiting":
                out.append(
                    f"apple {j}: /scene shows it {state!r} after its move failed at {mv.stop!r}"
                )
    return out


def _scene_states(log: EpisodeLog) -> list[tuple[int, dict[str, str]]]:
    """(log time, apple id -> state) of every /scene message."""
    out = []
    for msg in log.on(tp.SCENE):
        try:
            s = decode(msg)
        except Exception:  # counted by check_log already
            continue
        out.append(
            (
                msg.log_time,
                {
                    e.id: {kv.key: kv.value for kv in e.metadata}.get("state", "")
                    for e in s.entities
                    if e.id.startswith("apple_")
                },
            )
        )
    return out


def _state_at(scenes: list[tuple[int, dict[str, str]]], j: int, ns: int) -> str | None:
    """Apple j's state in the /scene message in force at ``ns`` (the last at or before it)."""
    state = None
    for t, states in scenes:
        if t > ns:
            break
        state = states.get(f"apple_{j}")
    return state


def _check_final(log: EpisodeLog, inst: Instance, ep: LoggedEpisode) -> list[str]:
    """The final state agrees with the summary's makespan, pick (and physics failure) counts."""
    out: list[str] = []
    summary = ep.summary or {}
    ms = summary.get("makespan")
    if not isinstance(ms, int | float) or not math.isfinite(ms):
        return [f"/episode: makespan {ms!r} is not a number"]
    physics = ep.backend == "pybullet"
    ending = ("pick_done", "pick_failed") if physics else ("pick_done",)
    done_t = [float(e.fields["t"]) for e in ep.events if e.kind in ending]
    if done_t and abs(max(done_t) - ms) > MAKESPAN_RTOL * max(ms, 1e-12):
        out.append(
            f"/episode makespan {ms!r}, but the last {'/'.join(ending)} is at {max(done_t)!r}"
        )
    end_ns = tp.START_NS + round(ms * 1e9)
    tf = log.on(tp.TF)
    if not tf or tf[-1].log_time != end_ns:
        got = tf[-1].log_time if tf else None
        out.append(f"{tp.TF}: last message at {got} ns, makespan is at {end_ns} ns")
    if log.messages and max(m.log_time for m in log.messages) != end_ns:
        out.append(f"messages after the makespan ({end_ns} ns)")
    per_arm = Counter(e.name for e in ep.events if e.kind == "pick_done")
    waits = Counter(e.name for e in ep.events if e.kind == "wait")
    if physics:
        kinds = Counter(e.kind for e in ep.events)
        for key, kind in (("collisions", "collision"), ("failed", "pick_failed")):
            if summary.get(key) != kinds.get(kind, 0):
                out.append(
                    f"/episode {key} {summary.get(key)!r} disagree with /events "
                    f"({kinds.get(kind, 0)} {kind})"
                )
    for k in range(inst.n_arms):
        name = tp.arm_name(k)
        if list(summary.get("picks", []))[k : k + 1] != [per_arm.get(name, 0)]:
            out.append(f"/episode picks {summary.get('picks')} disagree with /events for {name}")
        if list(summary.get("waits", []))[k : k + 1] != [waits.get(name, 0)]:
            out.append(f"/episode waits {summary.get('waits')} disagree with /events for {name}")
        st = log.on(tp.status_topic(k))
        if st:
            last = decode(st[-1])
            if last["state"] != "idle" or last["picks"] != per_arm.get(name, 0):
                out.append(
                    f"{tp.status_topic(k)}: final status {last} is not idle with "
                    f"{per_arm.get(name, 0)} picks"
                )
    scene = log.on(tp.SCENE)
    if scene:
        last_scene = decode(scene[-1])
        states = {
            e.id: {kv.key: kv.value for kv in e.metadata}.get("state")
            for e in last_scene.entities
            if e.id.startswith("apple_")
        }
        unpicked = sorted(k for k, v in states.items() if v != "picked")
        if len(states) != inst.n_targets or unpicked:
            out.append(f"{tp.SCENE}: final scene has apples not picked: {unpicked[:5]}")
    return out


# --------------------------------------------------------------------------- summary


def format_summary(log: EpisodeLog, ep: LoggedEpisode | None = None) -> str:
    ep = episode_of(log) if ep is None else ep
    counts = log.counts()
    lines = [f"{log.path}: {log.size / 1024:.1f} KiB, written by {log.library or 'unknown'}"]
    if log.messages:
        t0 = min(m.log_time for m in log.messages) - tp.START_NS
        t1 = max(m.log_time for m in log.messages) - tp.START_NS
        lines.append(
            f"  {sum(counts.values())} messages, sim time {t0 / 1e9:.3f} .. {t1 / 1e9:.3f} s"
        )
    width = max([len(t) for t in log.channels] + [5])
    lines.append(f"  {'topic':<{width}}  {'schema':<26} messages")
    for topic, (_, name, _) in sorted(log.channels.items()):
        lines.append(f"  {topic:<{width}}  {name:<26} {counts.get(topic, 0)}")
    meta = ep.meta
    if meta:
        ms = meta.get("makespan")
        lines.append(
            f"episode: scenario {meta.get('scenario') or '-'}, method {meta.get('method') or '-'}, "
            f"seed {meta.get('seed')}, n {meta.get('n')}, m {meta.get('m')}, makespan "
            + (f"{ms:.6g} s" if isinstance(ms, int | float) else "unknown")
            + f", backend {ep.backend}"
        )
        if ep.backend == "pybullet":
            lines.append(
                f"  physics: {meta.get('collisions', '?')} collisions, {meta.get('failed', '?')} "
                f"failed moves; safety mask {'on' if meta.get('safety_mask') else 'off'} "
                f"(rule margin {meta.get('rule_margin')} m), dwell {meta.get('dwell')} s, "
                f"collision penalty {meta.get('collision_penalty')} s"
            )
    per_arm = Counter(e.name for e in ep.events if e.kind == "pick_done")
    waits = Counter(e.name for e in ep.events if e.kind == "wait")
    failed = Counter(e.name for e in ep.events if e.kind == "pick_failed")
    m = ep.instance.n_arms if ep.instance is not None else 0
    for k in range(m):
        name = tp.arm_name(k)
        line = f"  {name}: {per_arm.get(name, 0)} picks, {waits.get(name, 0)} waits"
        if ep.backend == "pybullet":
            line += f", {failed.get(name, 0)} failed moves"
        lines.append(line)
    if meta.get("plan_path"):
        lines.append(f"  plan file: {meta['plan_path']}")
    why = ep.cut_short()
    lines.append("complete" if why is None else f"INCOMPLETE: cut short ({why})")
    return "\n".join(lines)
