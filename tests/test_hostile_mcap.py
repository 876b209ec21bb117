"""Hostile episode logs: real logs from the project's own recorder, corrupted message by message
(rewritten with the official ``mcap`` writer) and byte by byte, then read by ``replay``,
``replay --check`` and ``replay --png``.

Every row of :data:`CASES` is bad input: each of the three commands exits 2 with one line on
stderr naming the file (and, for a bad message, its topic and index in the file), prints no
traceback and writes nothing. The byte-level fuzz below may also give a log that reads (exit 0
or, with ``--check``, 1: a run cut short, a corrupt chunk), but never a traceback.
"""

from __future__ import annotations

import dataclasses
import json
import random
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from helpers import SCENARIOS_DIR
from mcap.reader import make_reader
from mcap.writer import Writer

from marl_harvest.cli import main
from marl_harvest.logging import MeasuredMove, Recorder, record_plan, replay
from marl_harvest.problem import Instance
from marl_harvest.scenario import load_scenario
from marl_harvest.solvers import get_solver

PROTOBUF = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
    "foxglove.JointStates": JointStates,
}


# --------------------------------------------------------------------------- real logs


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, bytes]:
    """The bytes of an analytic log (the recorder, a solved tree instance) and of a physics
    log (hand-made PyBullet moves, one of them failing on a collision)."""
    root = tmp_path_factory.mktemp("logs")
    scenario = load_scenario(SCENARIOS_DIR / "tree_2arm.toml")
    inst = scenario.generate(1, 0)[0]
    inst = dataclasses.replace(inst, targets=inst.targets[:6])  # a short episode
    plan = get_solver("nearest_neighbour").solve([inst], seed=0)[0]
    analytic = record_plan(root / "a.mcap", inst, plan, method="nearest_neighbour", seed=0)
    two = Instance(
        homes=[[0.5, 0, 0.25], [0.5, 0, 0.75]], targets=[[0.5, 0.3, 0.3], [0.5, 0.3, 0.7]]
    )
    physics = root / "p.mcap"
    with Recorder(physics, two, backend="pybullet") as rec:
        rec.decide(0, 0, 0.0, MeasuredMove(2.0, failed_at=1.0, reason="x", other_arm=1))
        rec.decide(1, 1, 0.0, MeasuredMove(1.5, arrive=0.5))
        rec.decide(1, 2, 1.5)  # WAIT
        rec.decide(0, 0, 2.0, MeasuredMove(3.5, arrive=2.5))
        rec.finish()
    return {"analytic": analytic.read_bytes(), "physics": physics.read_bytes()}


@dataclass
class Msg:
    """One message of a log, with its channel and schema, as the rewriter writes it."""

    topic: str
    encoding: str
    schema: str
    schema_encoding: str
    schema_data: bytes
    log_time: int
    publish_time: int
    data: bytes


def messages(data: bytes, path: Path) -> list[Msg]:
    path.write_bytes(data)
    out = []
    with open(path, "rb") as f:
        for sc, ch, m in make_reader(f).iter_messages(log_time_order=False):
            out.append(
                Msg(ch.topic, ch.message_encoding, sc.name, sc.encoding, sc.data,
                    m.log_time, m.publish_time, m.data)
            )  # fmt: skip
    return out


def write(path: Path, msgs: list[Msg], chunk_size: int = 4096) -> None:
    """The messages as a new MCAP file (channels and schemas registered on first use)."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start(library="test_hostile_mcap")
        schemas: dict[tuple, int] = {}
        channels: dict[tuple, int] = {}
        for m in msgs:
            skey = (m.schema, m.schema_encoding, m.schema_data)
            if skey not in schemas:
                schemas[skey] = w.register_schema(*skey) if m.schema else 0
            ckey = (m.topic, m.encoding, schemas[skey])
            if ckey not in channels:
                channels[ckey] = w.register_channel(m.topic, m.encoding, schemas[skey])
            w.add_message(channels[ckey], m.log_time, m.data, m.publish_time)
        w.finish()


# --------------------------------------------------------------------------- message edits

Edit = Callable[[list[Msg]], object]


def _on(msgs: list[Msg], topic: str, i: int = 0) -> Msg:
    return [m for m in msgs if m.topic == topic][i]


def jset(topic: str, key: str, value: object, i: int = 0) -> Edit:
    """Set ``key`` of the i-th JSON message on ``topic`` (json.dumps: NaN stays NaN)."""

    def edit(msgs: list[Msg]) -> None:
        m = _on(msgs, topic, i)
        d = json.loads(m.data)
        d[key] = value
        m.data = json.dumps(d).encode()

    return edit


def jdel(topic: str, key: str, i: int = 0) -> Edit:
    def edit(msgs: list[Msg]) -> None:
        m = _on(msgs, topic, i)
        d = json.loads(m.data)
        del d[key]
        m.data = json.dumps(d).encode()

    return edit


def jtext(topic: str, key: str, text: str, i: int = 0) -> Edit:
    """Key ``key`` of the i-th JSON message on ``topic`` holds ``text`` verbatim."""

    def edit(msgs: list[Msg]) -> None:
        m = _on(msgs, topic, i)
        d = json.loads(m.data)
        d[key] = "@@"
        m.data = json.dumps(d).replace('"@@"', text).encode()

    return edit


def raw(topic: str, data: bytes, i: int = 0) -> Edit:
    def edit(msgs: list[Msg]) -> None:
        _on(msgs, topic, i).data = data

    return edit


def proto(topic: str, change: Callable[[object], object], i: int = 0) -> Edit:
    """Decode the i-th protobuf message on ``topic``, change it, encode it again."""

    def edit(msgs: list[Msg]) -> None:
        m = _on(msgs, topic, i)
        obj = PROTOBUF[m.schema].FromString(m.data)
        change(obj)
        m.data = obj.SerializeToString()

    return edit


def event(kind: str, text: Callable[[str], str], name: str | None = None) -> Edit:
    """Rewrite the first /events line of ``kind``: ``text(line)``, and its ``name``."""

    def edit(msgs: list[Msg]) -> None:
        for m in msgs:
            if m.topic == "/events":
                obj = Log.FromString(m.data)
                if obj.message.split(" ")[0] == kind:
                    obj.message = text(obj.message)
                    if name is not None:
                        obj.name = name
                    m.data = obj.SerializeToString()
                    return
        raise AssertionError(f"no {kind} event")

    return edit


def drop_field(key: str) -> Callable[[str], str]:
    return lambda line: " ".join(t for t in line.split(" ") if not t.startswith(key + "="))


def set_field(key: str, value: str) -> Callable[[str], str]:
    return lambda line: " ".join(
        f"{key}={value}" if t.startswith(key + "=") else t for t in line.split(" ")
    )


def channel(topic: str, encoding: str | None = None, schema: str | None = None) -> Edit:
    """Every message on ``topic`` moves to a channel of another encoding or schema."""

    def edit(msgs: list[Msg]) -> None:
        for m in msgs:
            if m.topic == topic:
                if encoding is not None:
                    m.encoding = encoding
                if schema is not None:
                    m.schema = schema
                    m.schema_data = b"{}" if m.schema_encoding == "jsonschema" else b""

    return edit


def transform(change: Callable[[object], object], i: int = 0) -> Edit:
    """Change the first FrameTransform of the i-th /tf message."""
    return proto("/tf", lambda o: change(o.transforms[0]), i)


def nested(depth: int) -> bytes:
    return b'{"homes": ' + b"[" * depth + b"]" * depth + b"}"


def deep_groups(depth: int) -> bytes:
    """Unknown protobuf groups (field 15) nested ``depth`` deep."""
    return b"\x7b" * depth + b"\x7c" * depth


def drop_end_of_pick(msgs: list[Msg]) -> None:
    event("pick_start", drop_field("end"))(msgs)


def duplicate_clock(msgs: list[Msg]) -> None:
    jtext("/arm_0/status", "clock", "1" + "0" * 5000)(msgs)


def unknown_channel_schema(msgs: list[Msg]) -> None:
    for m in msgs:
        if m.topic == "/tf":
            m.schema, m.schema_encoding, m.schema_data = "", "", b""


@dataclass(frozen=True)
class Case:
    id: str
    edit: Edit
    says: str  # in the error line
    topic: str | None  # the topic named with the message index (None: a file-level error)
    log: str = "analytic"


INS, E, EV, S = "/instance", "/episode", "/events", "/arm_0/status"
CASES = [
    # /instance: the instance played (numbers, strings, sizes, nesting)
    Case("instance velocity huge literal", jtext(INS, "velocity", "1e999"), "finite", INS),
    Case("instance velocity 5000 digits", jtext(INS, "velocity", "9" * 5000), "characters", INS),
    Case("instance velocity string", jset(INS, "velocity", "1"), "velocity", INS),
    Case("instance velocity NaN", jset(INS, "velocity", float("nan")), "NaN", INS),
    Case("instance velocity negative", jset(INS, "velocity", -1.0), "velocity", INS),
    Case("instance homes missing", jdel(INS, "homes"), "homes", INS),
    Case("instance homes strings", jset(INS, "homes", [["a", 0, 0]]), "homes", INS),
    Case(
        "instance 100000 arms", jset(INS, "homes", [[0, 0, z] for z in range(100_000)]), "arms", INS
    ),  # fmt: skip
    Case("instance links strings", jset(INS, "links", ["a", 0.3]), "links", INS),
    Case("instance links three", jset(INS, "links", [0.3, 0.3, 0.3]), "links", INS),
    Case("instance links negative", jset(INS, "links", [-0.3, 0.3]), "links", INS),
    Case("instance rail_axes shape", jset(INS, "rail_axes", [[0.5, 0.0]]), "rail_axes", INS),
    Case("instance rail_axes NaN", jset(INS, "rail_axes", [[0.5, float("nan")]] * 2), "NaN", INS),
    Case("instance deeply nested", raw(INS, nested(100_000)), "nested", INS),
    Case("instance not JSON", raw(INS, b"\x00\xff garbage"), "JSON", INS),
    Case("instance a list", raw(INS, b"[1, 2]"), "object", INS),
    # /episode: header and summary
    Case("episode makespan string", jset(E, "makespan", "12", -1), "makespan", E),
    Case("episode makespan huge", jtext(E, "makespan", "1e999", -1), "finite", E),
    Case("episode makespan NaN", jset(E, "makespan", float("nan"), -1), "NaN", E),
    Case("episode makespan negative", jset(E, "makespan", -5.0, -1), "makespan", E),
    Case("episode status unknown", jset(E, "status", "weird", -1), "status", E),
    Case("episode picks strings", jset(E, "picks", ["a", "b"], -1), "picks", E),
    Case("episode picks too many", jset(E, "picks", [0] * 1000, -1), "picks", E),
    Case("episode m huge", jtext(E, "m", "9" * 30), "'m'", E),
    Case("episode seed bool", jset(E, "seed", True), "seed", E),
    Case("episode backend unknown", jset(E, "backend", "ode"), "backend", E),
    Case("episode missing status", jdel(E, "status", -1), "status", E),
    # /arm_k/status
    Case("status clock 5000 digits", duplicate_clock, "characters", S),
    Case("status clock 1e300", jset(S, "clock", 1e300), "clock", S),
    Case("status clock string", jset(S, "clock", "0"), "clock", S),
    Case("status clock negative", jset(S, "clock", -1.0), "clock", S),
    Case("status state unknown", jset(S, "state", "flying"), "state", S),
    Case("status target float", jset(S, "target", 1.5), "target", S),
    Case("status picks negative", jset(S, "picks", -1), "picks", S),
    Case("status zone NaN", jset(S, "zone_lo", float("nan")), "NaN", S),
    Case("status arm of another topic", jset(S, "arm", "arm_1"), "arm", S),
    # /urdf
    Case("urdf data number", jset("/urdf", "data", 3), "data", "/urdf"),
    # /events: the Log messages and their grammar
    Case("events garbage protobuf", raw(EV, b"\xff\xff\xff\xff\x0f"), "protobuf", EV),
    Case("events nested groups", raw(EV, deep_groups(200)), "protobuf", EV),
    Case("events pick without end", drop_end_of_pick, "end", EV),
    Case("events pick target word", event("pick_start", set_field("target", "x")), "target", EV),
    Case(
        "events pick target huge", event("pick_start", set_field("target", "9" * 30)), "target", EV
    ),  # fmt: skip
    Case("events pick t nan", event("pick_start", set_field("t", "nan")), "'t'", EV),
    Case("events pick t 1e400", event("pick_start", set_field("t", "1e400")), "'t'", EV),
    Case("events done without target", event("pick_done", drop_field("target")), "target", EV),
    Case("events decide target word", event("decide", set_field("target", "ALL")), "target", EV),
    Case("events wait without t", event("wait", drop_field("t")), "'t'", EV, "physics"),
    Case("events name huge arm", event("pick_start", str, name="arm_" + "9" * 30), "name", EV),
    Case("events name odd", event("pick_start", str, name="robot"), "name", EV),
    Case("events level unknown", proto(EV, lambda o: setattr(o, "level", 99)), "level", EV),
    Case("events makespan word", event("episode_done", set_field("makespan", "x")), "makespan", EV),
    # /tf, /scene, /arm_k/joints: Foxglove protobuf
    Case("tf garbage protobuf", raw("/tf", b"\x0a\xff\xff\xff\xff\xff"), "protobuf", "/tf"),
    Case(
        "tf translation NaN",
        transform(lambda t: setattr(t.translation, "x", float("nan"))),
        "finite",
        "/tf",
    ),  # fmt: skip
    Case(
        "tf rotation inf",
        transform(lambda t: setattr(t.rotation, "w", float("inf"))),
        "finite",
        "/tf",
    ),  # fmt: skip
    Case(
        "tf unknown frame",
        transform(lambda t: setattr(t, "child_frame_id", "arm_0/x")),
        "frame",
        "/tf",
    ),  # fmt: skip
    Case(
        "tf frame cycle",
        transform(lambda t: setattr(t, "parent_frame_id", t.child_frame_id)),
        "frame",
        "/tf",
    ),  # fmt: skip
    Case(
        "tf timestamp nanos",
        transform(lambda t: setattr(t.timestamp, "nanos", -5)),
        "timestamp",
        "/tf",
    ),  # fmt: skip
    Case("scene garbage protobuf", raw("/scene", b"\x0a\x05\x0a\xff"), "protobuf", "/scene"),
    Case(
        "scene sphere NaN",
        proto(
            "/scene",
            lambda o: setattr(
                [e for e in o.entities if e.spheres][0].spheres[0].pose.position, "x", float("nan")
            ),
        ),
        "finite",
        "/scene",
    ),  # fmt: skip
    Case(
        "joints position inf",
        proto("/arm_0/joints", lambda o: setattr(o.joints[0], "position", float("inf"))),
        "finite",
        "/arm_0/joints",
    ),
    # channels that disagree with the topic registry
    Case("tf as JSON", channel("/tf", encoding="json"), "registry", "/tf"),
    Case("events schema unknown", channel(EV, schema="foo.Bar"), "registry", EV),
    Case(
        "instance schema of status", channel(INS, schema="marl_harvest.ArmStatus"), "registry", INS
    ),  # fmt: skip
    Case("tf without schema", unknown_channel_schema, "registry", "/tf"),
    # physics logs: the events only they hold
    Case(
        "physics attempt without failed_at",
        event("attempt_start", drop_field("failed_at")),
        "failed_at",
        EV,
        "physics",
    ),  # fmt: skip
    Case(
        "physics collision without other",
        event("collision", drop_field("other")),
        "other",
        EV,
        "physics",
    ),  # fmt: skip
    Case(
        "physics pick without arrive",
        event("pick_start", drop_field("arrive")),
        "arrive",
        EV,
        "physics",
    ),  # fmt: skip
    Case("physics collisions string", jset(E, "collisions", "1", -1), "collisions", E, "physics"),
]


BYTE_CASES: list[tuple[str, Callable[[bytes], bytes], str]] = [
    ("empty file", lambda d: b"", "not an MCAP file"),
    ("half the magic", lambda d: d[:4], "not an MCAP file"),
    ("wrong magic", lambda d: b"\x89MCAX0\r\n" + d[8:], "not an MCAP file"),
    ("text", lambda d: b"hello\n", "not an MCAP file"),
]


def _cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def _assert_one_line_exit_2(argv: list[str], capsys, *words: str) -> str:
    code, err = _cli(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2, (argv, err)
    assert "Traceback" not in err and len(lines) == 1, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


MODES = {"summary": [], "check": ["--check"], "png": ["--png", "out.png"]}


@pytest.mark.slow
@pytest.mark.parametrize("mode", list(MODES))
@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_bad_message_is_one_line_exit_2(case, mode, logs, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    msgs = messages(logs[case.log], tmp_path / "orig.mcap")
    case.edit(msgs)
    write(tmp_path / "bad.mcap", msgs)
    (tmp_path / "orig.mcap").unlink()
    before = sorted(p.name for p in tmp_path.iterdir())
    line = _assert_one_line_exit_2(["replay", "bad.mcap", *MODES[mode]], capsys, "bad.mcap")
    assert case.says in line, line
    if case.topic is not None:
        assert f"({case.topic})" in line and "message " in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no PNG, nothing else


@pytest.mark.slow
def test_the_rewriter_itself_keeps_a_log_valid(logs, tmp_path, monkeypatch, capsys):
    """The rows above test the edit, not the rewriting: an unedited rewrite checks clean."""
    monkeypatch.chdir(tmp_path)
    for name, data in logs.items():
        write(tmp_path / f"{name}.mcap", messages(data, tmp_path / "orig.mcap"))
        assert main(["replay", f"{name}.mcap", "--check"]) == 0, capsys.readouterr().out
    pytest.importorskip("matplotlib")
    assert main(["replay", "analytic.mcap", "--png", "a.png"]) == 0
    assert (tmp_path / "a.png").read_bytes()[:4] == b"\x89PNG"


def test_the_message_index_is_the_file_order(logs, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    msgs = messages(logs["analytic"], tmp_path / "orig.mcap")
    i = max(k for k, m in enumerate(msgs) if m.topic == "/events")
    msgs[i].data = b"\xff\xff"
    write(tmp_path / "bad.mcap", msgs)
    line = _assert_one_line_exit_2(["replay", "bad.mcap"], capsys)
    assert f"message {i} (/events)" in line, line


@pytest.mark.parametrize("name,cut,says", BYTE_CASES, ids=[c[0] for c in BYTE_CASES])
def test_a_file_that_is_not_mcap_is_one_line_exit_2(
    name, cut, says, logs, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.mcap").write_bytes(cut(logs["analytic"]))
    for extra in MODES.values():
        _assert_one_line_exit_2(["replay", "bad.mcap", *extra], capsys, "bad.mcap", says)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap"]


def test_the_file_size_and_message_count_are_limited(logs, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a.mcap").write_bytes(logs["analytic"])
    n = len(replay.read_log(tmp_path / "a.mcap").messages)
    monkeypatch.setattr(replay, "MAX_LOG_MESSAGES", n - 1)
    _assert_one_line_exit_2(["replay", "a.mcap", "--check"], capsys, "a.mcap", "messages")
    monkeypatch.setattr(replay, "MAX_LOG_MESSAGES", n)
    assert main(["replay", "a.mcap", "--check"]) == 0
    monkeypatch.setattr(replay, "MAX_LOG_BYTES", len(logs["analytic"]) - 1)
    _assert_one_line_exit_2(["replay", "a.mcap"], capsys, "a.mcap", "bytes")
    monkeypatch.setattr(replay, "MAX_LOG_BYTES", 1 << 30)
    monkeypatch.setattr(replay, "MAX_MESSAGE_BYTES", 64)  # smaller than the URDF
    _assert_one_line_exit_2(["replay", "a.mcap"], capsys, "a.mcap", "bytes")
    for special in ("/dev/zero", str(tmp_path)):
        _assert_one_line_exit_2(["replay", special], capsys, special, "not a file")


def test_a_chunk_that_claims_to_inflate_beyond_the_limit_is_refused(
    logs, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    msgs = messages(logs["analytic"], tmp_path / "orig.mcap")
    write(tmp_path / "a.mcap", msgs, chunk_size=1 << 20)  # one chunk
    monkeypatch.setattr(replay, "MAX_MESSAGE_BYTES", 1024)
    monkeypatch.setattr(replay, "MAX_CHUNK_BYTES", 1024)
    _assert_one_line_exit_2(["replay", "a.mcap", "--check"], capsys, "a.mcap", "chunk")


def _fuzzed(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    kind = rng.randrange(4)
    if kind == 0:  # flip a few bytes
        for _ in range(rng.randint(1, 4)):
            out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
    elif kind == 1:  # cut
        del out[rng.randrange(8, len(out)) :]
    elif kind == 2:  # a run of garbage
        at = rng.randrange(len(out))
        out[at : at + 16] = bytes(rng.randrange(256) for _ in range(16))
    else:  # an absurd length field: 8 bytes of 0xff somewhere
        at = rng.randrange(8, len(out) - 8)
        out[at : at + 8] = b"\xff" * 8
    return bytes(out)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["analytic", "physics"])
def test_fuzzed_bytes_never_give_a_traceback(which, logs, tmp_path, monkeypatch, capsys):
    """Seeded byte-level mutations (flips, cuts, garbage, absurd lengths) of a real log, written
    uncompressed so that some reach the messages: exit 0, 1 (a check finds the damage) or 2 (one
    line), never a traceback."""
    monkeypatch.chdir(tmp_path)
    rng = random.Random(0)
    msgs = messages(logs[which], tmp_path / "orig.mcap")
    plain = tmp_path / "plain.mcap"
    with open(plain, "wb") as f:  # uncompressed, so flipped bytes can land in message data
        from mcap.writer import CompressionType

        w = Writer(f, chunk_size=2048, compression=CompressionType.NONE)
        w.start()
        ids: dict[tuple, int] = {}
        for m in msgs:
            key = (m.topic, m.encoding, m.schema)
            if key not in ids:
                sid = w.register_schema(m.schema, m.schema_encoding, m.schema_data)
                ids[key] = w.register_channel(m.topic, m.encoding, sid)
            w.add_message(ids[key], m.log_time, m.data, m.publish_time)
        w.finish()
    sources = [logs[which], plain.read_bytes()]
    codes = []
    for i in range(60):
        (tmp_path / "f.mcap").write_bytes(_fuzzed(sources[i % 2], rng))
        argv = ["replay", "f.mcap", *(["--check"] if i % 3 else [])]
        code, err = _cli(argv, capsys)
        assert code in (0, 1, 2), (i, code, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) <= 1, (i, err)
        codes.append(code)
    assert set(codes) & {1, 2}, codes  # the mutations did reach the reader


def _shuffled(msgs: list[Msg], rng: random.Random) -> None:
    """One seeded message-level mutation: drop, duplicate, swap, retime, move to another
    topic, cut or flip a byte of a message."""
    i, j = rng.randrange(len(msgs)), rng.randrange(len(msgs))
    kind = rng.randrange(7)
    if kind == 0:
        del msgs[i]
    elif kind == 1:
        msgs.insert(j, dataclasses.replace(msgs[i]))
    elif kind == 2:
        msgs[i], msgs[j] = msgs[j], msgs[i]
    elif kind == 3:
        msgs[i].log_time = rng.choice([0, 2**63 - 1, 2**64 - 1, msgs[j].log_time + 1])
    elif kind == 4:  # another topic's channel, this message's bytes
        o = msgs[j]
        msgs[i].topic, msgs[i].encoding, msgs[i].schema = o.topic, o.encoding, o.schema
        msgs[i].schema_encoding, msgs[i].schema_data = o.schema_encoding, o.schema_data
    elif kind == 5:
        msgs[i].data = msgs[i].data[: rng.randrange(len(msgs[i].data) + 1)]
    elif msgs[i].data:
        b = bytearray(msgs[i].data)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        msgs[i].data = bytes(b)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["analytic", "physics"])
def test_fuzzed_messages_never_give_a_traceback(which, logs, tmp_path, monkeypatch, capsys):
    """Seeded message-level mutations (1 to 3 per log), rewritten with the mcap writer: every
    command ends with exit 0, 1 or 2 (one line), never a traceback, and writes only its PNG."""
    monkeypatch.chdir(tmp_path)
    rng = random.Random(1)
    base = messages(logs[which], tmp_path / "orig.mcap")
    (tmp_path / "orig.mcap").unlink()
    codes = []
    for i in range(40):
        msgs = [dataclasses.replace(m) for m in base]
        for _ in range(rng.randint(1, 3)):
            _shuffled(msgs, rng)
        write(tmp_path / "f.mcap", msgs)
        mode = ["--check"] if i % 8 else ["--check", "--png", "out.png"]
        code, err = _cli(["replay", "f.mcap", *mode], capsys)
        assert code in (0, 1, 2), (i, code, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) <= 1, (i, err)
        assert {p.name for p in tmp_path.iterdir()} <= {"f.mcap", "out.png"}
        codes.append(code)
    assert {1, 2} <= set(codes), codes


@pytest.mark.slow
def test_png_of_a_damaged_log_draws_what_it_has(logs, tmp_path, monkeypatch, capsys):
    """Frames that never reach ``world`` (the first /tf keyframe lost), a LINE_LIST of an odd
    number of points, a line of none, and ``--at`` far past the end: a drawing, no traceback."""
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    msgs = messages(logs["analytic"], tmp_path / "orig.mcap")
    del msgs[next(i for i, m in enumerate(msgs) if m.topic == "/tf")]

    def lines(o: object) -> None:
        for e in o.entities:
            for ln in e.lines:
                if ln.type == ln.LINE_LIST:
                    del ln.points[-1:]
        o.entities[0].lines.add()

    for i in range(sum(m.topic == "/scene" for m in msgs)):
        proto("/scene", lines, i)(msgs)
    write(tmp_path / "d.mcap", msgs)
    for at in ("1e300", "0"):
        code, err = _cli(["replay", "d.mcap", "--png", f"d{at}.png", "--at", at], capsys)
        assert code == 0 and "Traceback" not in err, err
        assert (tmp_path / f"d{at}.png").read_bytes()[:4] == b"\x89PNG"


def test_valid_logs_read_the_same_through_the_decoding_layer(logs, tmp_path):
    """Every message of a real log decodes once, at read time, and the episode is unchanged."""
    (tmp_path / "a.mcap").write_bytes(logs["analytic"])
    log = replay.read_log(tmp_path / "a.mcap")
    assert all(m.value is not None for m in log.messages)
    assert replay.check_log(log) == []
    ep = replay.episode_of(log)
    assert ep.complete and len(ep.picks()) == 6
    np.testing.assert_array_equal(ep.rails, ep.instance.homes[:, :2])
