"""Read an episode log back: a summary for people and a check for machines.

The reader walks the file's records in order (``mcap``'s StreamReader) rather than through
its index, for two reasons: the check needs the messages in the order they were written
(time order is one of the rules), and a file whose writer never closed (a killed run) has no
index at all but its finished chunks still read. Protobuf messages are decoded with the
Foxglove schema classes of ``foxglove-schemas-protobuf``; JSON messages against the schemas
of :mod:`marl_harvest.logging.topics`.
"""

from __future__ import annotations

import json
import math
import os
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log as LogMsg
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Header, Message, Schema, Statistics
from mcap.stream_reader import StreamReader

from marl_harvest.logging import topics as tp
from marl_harvest.problem import (
    MAKESPAN_RTOL,
    HarvestError,
    Instance,
    Pick,
    Plan,
    instance_from_json,
    validate,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Protobuf schema name -> the Foxglove class that decodes it.
PROTOBUF_CLASSES: dict[str, Any] = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": LogMsg,
}


@dataclass(frozen=True)
class LogMessage:
    topic: str
    schema: str
    encoding: str  # the channel's message encoding
    log_time: int
    publish_time: int
    data: bytes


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

    def counts(self) -> Counter[str]:
        return Counter(m.topic for m in self.messages)

    def on(self, topic: str) -> list[LogMessage]:
        return [m for m in self.messages if m.topic == topic]


def read_log(path: str | os.PathLike) -> EpisodeLog:
    """Read every record; HarvestError (one line, naming the file) if it is not an MCAP file."""
    p = Path(path)
    if not p.exists():
        raise HarvestError(f"{p}: file not found")
    if not p.is_file():
        raise HarvestError(f"{p}: not a file")
    log = EpisodeLog(path=p, size=p.stat().st_size)
    schemas: dict[int, Schema] = {}
    chans: dict[int, Channel] = {}
    with open(p, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise HarvestError(f"{p}: not an MCAP file (it does not start with the MCAP magic)")
        f.seek(0)
        try:
            for rec in StreamReader(f, record_size_limit=1 << 30).records:
                if isinstance(rec, Message):
                    ch = chans.get(rec.channel_id)
                    if ch is None:
                        raise McapError(f"message on unknown channel {rec.channel_id}")
                    sc = schemas.get(ch.schema_id)
                    log.messages.append(
                        LogMessage(
                            ch.topic,
                            sc.name if sc else "",
                            ch.message_encoding,
                            rec.log_time,
                            rec.publish_time,
                            rec.data,
                        )
                    )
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
        except Exception as e:  # a cut-off or corrupt tail: keep what was read
            log.read_error = f"{type(e).__name__}: {e}".strip()
    if not log.has_footer and log.read_error is None:
        log.read_error = "the file ends before its footer"
    return log


def decode(msg: LogMessage) -> Any:
    """The message as a Foxglove protobuf object or a JSON dict; ValueError if it cannot be."""
    if msg.encoding == "protobuf":
        cls = PROTOBUF_CLASSES.get(msg.schema)
        if cls is None:
            raise ValueError(f"unknown protobuf schema {msg.schema!r}")
        return cls.FromString(msg.data)
    if msg.encoding == "json":
        d = json.loads(msg.data)
        schema = tp.JSON_SCHEMAS.get(msg.schema)
        if schema is None:
            raise ValueError(f"unknown JSON schema {msg.schema!r}")
        if not isinstance(d, dict):
            raise ValueError("expected a JSON object")
        missing = [k for k in schema["required"] if k not in d]
        if missing:
            raise ValueError(f"missing keys {missing}")
        return d
    raise ValueError(f"unknown message encoding {msg.encoding!r}")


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
class Episode:
    """The episode a log tells: instance, header and summary, events, and the plan they make."""

    instance: Instance | None
    links: tuple[float, float] | None
    header: dict[str, Any] | None
    summary: dict[str, Any] | None  # the last /episode message, unless it says "running"
    events: list[Event]
    problems: list[str]  # what could not be read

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
        """The plan the /events pick_start lines make (exact start times)."""
        m = (
            self.instance.n_arms
            if self.instance is not None
            else 1 + max((e.arm() for e in self.events), default=0)
        )
        routes: list[list[Pick]] = [[] for _ in range(m)]
        ends = []
        for e in self.picks():
            k = e.arm()
            if 0 <= k < m:
                routes[k].append(Pick(int(e.fields["target"]), float(e.fields["t"])))
                ends.append(float(e.fields["end"]))
        ms = self.meta.get("makespan")
        return Plan(routes=routes, makespan=float(ms) if ms is not None else max(ends, default=0.0))


def episode_of(log: EpisodeLog) -> Episode:
    problems: list[str] = []
    inst, links, header, summary = None, None, None, None
    inst_msgs = log.on(tp.INSTANCE)
    if len(inst_msgs) != 1:
        problems.append(f"{tp.INSTANCE}: expected 1 message, found {len(inst_msgs)}")
    if inst_msgs:
        try:
            d = decode(inst_msgs[0])
            inst = instance_from_json(d, f"{log.path}: {tp.INSTANCE}")
            links = (float(d["links"][0]), float(d["links"][1]))
        except (ValueError, HarvestError, KeyError, IndexError, TypeError) as e:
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
    return Episode(inst, links, header, summary, events, problems)


# --------------------------------------------------------------------------- check


def _close(a: float, b: float, rtol: float = 1e-9) -> bool:
    return abs(a - b) <= rtol * max(1.0, abs(a), abs(b))


def check_log(log: EpisodeLog, ep: Episode | None = None) -> list[str]:
    """Every way the log breaks its contract (empty when it is a complete, valid episode)."""
    ep = episode_of(log) if ep is None else ep
    out: list[str] = []
    if log.read_error:
        out.append(f"file cut short: {log.read_error} (its writer never closed it)")
    # Every schema known, every message decodes, timestamps in order.
    for topic, (enc, name, senc) in sorted(log.channels.items()):
        ok = (enc == "protobuf" and senc == "protobuf" and name in PROTOBUF_CLASSES) or (
            enc == "json" and senc == "jsonschema" and name in tp.JSON_SCHEMAS
        )
        if not ok:
            out.append(f"{topic}: unknown schema {name!r} ({senc or 'none'}, messages {enc})")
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
        try:
            obj = decode(msg)
        except Exception as e:  # protobuf's DecodeError, JSON errors, missing keys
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
    if log.indexed_counts is not None:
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
    needed = [tp.TF, tp.SCENE, tp.EVENTS, tp.EPISODE, tp.INSTANCE]
    needed += [tp.status_topic(k) for k in range(inst.n_arms)]
    for topic in needed:
        if topic not in log.channels:
            out.append(f"{topic}: topic missing")
    why = ep.cut_short()
    if why is not None:
        out.append(f"episode cut short: {why}")
    out += _check_events(inst, ep)
    if ep.complete:
        out += _check_final(log, inst, ep)
    return out


def _stamps(topic: str, obj: Any) -> list[int]:
    """The header timestamps inside a decoded message (ns since the epoch)."""
    if isinstance(obj, FrameTransforms):
        return [t.timestamp.ToNanoseconds() for t in obj.transforms]
    if isinstance(obj, SceneUpdate):
        return [e.timestamp.ToNanoseconds() for e in obj.entities]
    if isinstance(obj, LogMsg):
        return [obj.timestamp.ToNanoseconds()]
    if isinstance(obj, dict) and "clock" in obj:
        return [tp.START_NS + round(float(obj["clock"]) * 1e9)]
    return []


def _check_events(inst: Instance, ep: Episode) -> list[str]:
    out: list[str] = []
    n = inst.n_targets
    starts: dict[int, list[Event]] = defaultdict(list)
    dones: dict[int, list[Event]] = defaultdict(list)
    for e in ep.events:
        if e.kind not in tp.EVENT_KINDS:
            out.append(f"/events: unknown event kind {e.kind!r}")
        if e.kind in ("pick_start", "pick_done"):
            try:
                j = int(e.fields["target"])
                float(e.fields["t"])
            except (KeyError, ValueError):
                out.append(f"/events: malformed {e.kind} line {e.fields}")
                continue
            (starts if e.kind == "pick_start" else dones)[j].append(e)
    for j in range(n):
        s, d = starts.get(j, []), dones.get(j, [])
        if len(s) != 1 or len(d) != 1:
            out.append(f"apple {j}: {len(s)} pick_start and {len(d)} pick_done events, need 1 each")
            continue
        s0, d0 = s[0], d[0]
        if s0.name != d0.name:
            out.append(f"apple {j}: started by {s0.name}, finished by {d0.name}")
        end = float(s0.fields["end"])
        if not _close(float(d0.fields["t"]), end):
            out.append(f"apple {j}: pick_done at {d0.fields['t']}, pick_start said end={end!r}")
    extra = sorted(set(starts) - set(range(n)))
    if extra:
        out.append(f"/events: picks of targets not in the instance: {extra}")
    # Ends follow from the instance (SPEC section 3), and the plan obeys every rule.
    plan = ep.plan()
    for k, route in enumerate(plan.routes):
        p = inst.homes[k]
        for pick in route:
            if not 0 <= pick.target < n:
                break
            q = inst.targets[pick.target]
            said = float(starts[pick.target][0].fields["end"])
            if not _close(pick.start + inst.duration(p, q), said):
                out.append(f"apple {pick.target}: end {said!r} is not start + |p-q|/v + g")
            p = q
    if not out:
        out += [f"plan rebuilt from /events: {v}" for v in validate(inst, plan)]
    return out


def _check_final(log: EpisodeLog, inst: Instance, ep: Episode) -> list[str]:
    """The final state agrees with the summary's makespan and pick counts."""
    out: list[str] = []
    summary = ep.summary or {}
    ms = summary.get("makespan")
    if not isinstance(ms, int | float) or not math.isfinite(ms):
        return [f"/episode: makespan {ms!r} is not a number"]
    done_t = [float(e.fields["t"]) for e in ep.events if e.kind == "pick_done"]
    if done_t and abs(max(done_t) - ms) > MAKESPAN_RTOL * max(ms, 1e-12):
        out.append(f"/episode makespan {ms!r}, but the last pick_done is at {max(done_t)!r}")
    end_ns = tp.START_NS + round(ms * 1e9)
    tf = log.on(tp.TF)
    if not tf or tf[-1].log_time != end_ns:
        got = tf[-1].log_time if tf else None
        out.append(f"{tp.TF}: last message at {got} ns, makespan is at {end_ns} ns")
    if log.messages and max(m.log_time for m in log.messages) != end_ns:
        out.append(f"messages after the makespan ({end_ns} ns)")
    per_arm = Counter(e.name for e in ep.events if e.kind == "pick_done")
    waits = Counter(e.name for e in ep.events if e.kind == "wait")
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


def format_summary(log: EpisodeLog, ep: Episode | None = None) -> str:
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
        )
    per_arm = Counter(e.name for e in ep.events if e.kind == "pick_done")
    waits = Counter(e.name for e in ep.events if e.kind == "wait")
    m = ep.instance.n_arms if ep.instance is not None else 0
    for k in range(m):
        name = tp.arm_name(k)
        lines.append(f"  {name}: {per_arm.get(name, 0)} picks, {waits.get(name, 0)} waits")
    if meta.get("plan_path"):
        lines.append(f"  plan file: {meta['plan_path']}")
    why = ep.cut_short()
    lines.append("complete" if why is None else f"INCOMPLETE: cut short ({why})")
    return "\n".join(lines)
