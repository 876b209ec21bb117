"""The mutation fuzzer behind ``tests/test_fuzz.py``: real files, mutated, fed to every command.

A *case* is made from ``(seed, index)`` alone (``random.Random(f"...:{seed}:{index}")``), so any
case can be rebuilt on its own. It copies real files (the reference instances and plans, the
shipped scenarios, tiny policies in the real save format, a run folder of a real one-update
``marl-harvest train``, an MCAP log from the project's recorder: the :class:`Corpus`, made once
per session) into a fresh working folder, mutates a file and/or the arguments, and runs one
command (``marl_harvest.cli.main(argv)``) or one env entry point (AEC, parallel, Gymnasium,
vector, TorchRL) in a worker process.

The worker (``python tests/fuzzing.py --worker``) imports the package once and runs the cases
one after another in-process, under an address-space limit (a memory blow-up becomes a
``MemoryError``, not a dead machine) and a file-size limit; the parent kills it when a case
runs past its wall-clock limit and starts a new one. So a hang, a crash or a memory exhaustion
is one failed case, not a dead test run.

What each case must show (:func:`check`): exit code 0, 2, or 1 where the command has that
meaning (``validate``, ``replay --check``); no traceback; an error of at most three lines
whose last says ``error:``; nothing changed outside the declared outputs; no input and no
symlink target changed; no output that is an input; where the mutation made an output
illegal (an input, a symlink, a device, a directory) or a policy or checkpoint certainly
invalid (NaN, sparse, meta or integer weights, a negative ``update``), exit 2; plans that
``solve`` wrote pass ``validate``. Env cases must refuse bad
arguments, seeds and actions with a one-line ``ValueError`` (``HarvestError``) and leave the
episode as it was.

Reproduce one case (prints the command line, runs it in-process, shows its traceback)::

    python tests/fuzzing.py --seed 0 --case 17 [--dir /tmp/case17]
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import hashlib
import io
import json
import math
import os
import random
import re
import select
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

TESTS = Path(__file__).resolve().parent
VECTORS = TESTS / "vectors"

#: Absolute names in mutated files point here; the folder must stay empty.
ESCAPE = Path("/tmp/marl_harvest_fuzz_escape")

#: A 5,000-digit integer (past Python's int-string limit of 4,300 digits).
BIG = "9" * 5000

#: Memory (address space) and file-size limits of the worker.
MEMORY_LIMIT = 3 << 30
FILE_LIMIT = 512 << 20

# --------------------------------------------------------------------------- serialisation


@dataclasses.dataclass
class Raw:
    """Text written verbatim (a 5,000-digit number, 100,000 nested brackets, bad syntax)."""

    text: str


@dataclasses.dataclass
class Pairs:
    """A JSON object or TOML table with repeated keys: a list of (key, value)."""

    items: list


def dump_json(x: Any) -> str:
    """JSON of ``x`` (NaN and Infinity as Python writes them), with :class:`Raw` and
    :class:`Pairs`; not recursive in Python's json, so any size is fine."""
    if isinstance(x, Raw):
        return x.text
    if isinstance(x, Pairs):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {dump_json(v)}" for k, v in x.items) + "}"
    if isinstance(x, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {dump_json(v)}" for k, v in x.items()) + "}"
    if isinstance(x, list | tuple):
        return "[" + ", ".join(dump_json(v) for v in x) + "]"
    return json.dumps(x)


def _toml_key(k: Any) -> str:
    k = str(k)
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, Raw):
        return v.text
    if v is None:
        return ""  # TOML has no null: a syntax error
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    items = v.items if isinstance(v, Pairs) else list(v.items())
    return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in items) + "}"


def dump_toml(doc: Any) -> str:
    """TOML of a scenario-like document: scalars and arrays first, then one [table] per dict."""
    items = doc.items if isinstance(doc, Pairs) else list(doc.items())
    lines, tables = [], []
    for k, v in items:
        if isinstance(v, dict | Pairs):
            tables.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in tables:
        lines.append(f"\n[{_toml_key(k)}]")
        for kk, vv in v.items if isinstance(v, Pairs) else v.items():
            lines.append(f"{_toml_key(kk)} = {_toml_value(vv)}")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- hostile values

#: Never a valid number anywhere.
BAD_NUMBERS = [
    "nan",
    "inf",
    "-inf",
    "-1",
    "abc",
    "",
    " ",
    "1e",
    "0x10",
    "1e309",
    "-1e309",
    BIG,
    "-" + BIG,
    "None",
    "\u0661\u0662",
    "1,5",
    "--1",
]
#: Extremes that a bounded number must refuse, by kind of flag ("cost" flags, whose big values
#: are legitimate but slow, get no extremes).
EXTREMES = {
    "seed": ["9223372036854775808", "18446744073709551616", "4294967296", "1" + "0" * 30],
    "size": ["1000000000000000", "9223372036854775807", "1" + "0" * 30, "0"],
    "time": ["1e300", "1e15", "0", "1e-300", "-0"],
    "real": ["1e300", "-1e300", "1e-320", "0", "-0"],
    "cost": ["0", "3.5"],
}
PATH_NAMES = [
    "..",
    "../x",
    "../../x",
    "a/b",
    "",
    ".",
    ".hidden",
    "x" * 300,
    "-x",
    str(ESCAPE / "abs"),
]
RUN_FILE_NAMES = ["best", "last", "summary", "metrics"]


def hostile_value(rng: random.Random, current: Any = None) -> Any:
    """A value to put where ``current`` was: another type, or a number no field allows."""
    pool: list[Any] = [
        None,
        True,
        False,
        "x",
        "",
        -1,
        0,
        1,
        2**63,
        2**64,
        -(2**63) - 1,
        1e308,
        -1e308,
        float("nan"),
        float("inf"),
        float("-inf"),
        5e-324,
        Raw(BIG),
        Raw("-" + BIG),
        Raw("1e999"),
        [],
        {},
        [[]],
        {"a": 1},
        [1, 2, 3],
        "../../x",
        str(ESCAPE / "x"),
        "\u0000",
        "\u00e9\u4e2d",
        "x" * 100_000,
        2**62,
        10**15,
        1.5,
        -0.5,
    ]
    if isinstance(current, bool):
        pool += [0, 1, "true", None]
    elif isinstance(current, int | float):
        pool += [-current, current * 1e6, current + 0.5, str(current), [current], 10**6]
    elif isinstance(current, str):
        pool += [current * 1000, current.upper(), current + "x", 1, [current]]
    elif isinstance(current, list):
        pool += [current[:1], current * 2, [current], {"0": current}]
    return rng.choice(pool)


class Notes(list):
    """What a mutation did, one entry per edit; ``invalid`` says why the result is a file no
    reader may accept (NaN weights, a meta tensor, ``update = -1000``), where it is that sure."""

    invalid: str | None = None


# --------------------------------------------------------------------------- tree mutations


def _nodes(doc: Any, limit: int = 4000) -> list[tuple]:
    """Paths (tuples of keys) to the nodes of a JSON-like tree, breadth first."""
    out, queue = [()], [((), doc)]
    while queue and len(out) < limit:
        path, node = queue.pop(0)
        if isinstance(node, dict):
            kids = list(node.items())
        elif isinstance(node, list):
            kids = list(enumerate(node))
        else:
            continue
        for k, v in kids:
            out.append((*path, k))
            queue.append(((*path, k), v))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def _set(doc: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    _get(doc, path[:-1])[path[-1]] = value
    return doc


def _grow(value: list, size: int) -> list:
    if not value:
        return [0] * size
    return [copy.deepcopy(value[i % len(value)]) for i in range(size)]


def mutate_tree(rng: random.Random, doc: Any, notes: list[str]) -> Any:
    """One edit of a JSON-like document (returned; edited in place where it can be)."""
    paths = _nodes(doc)
    leaves = [p for p in paths if not isinstance(_get(doc, p), dict | list)]
    r = rng.random()  # a leaf half the time (deeper in the code), the root rarely
    path = rng.choice(
        leaves if leaves and r < 0.5 else paths[1:] if len(paths) > 1 and r < 0.95 else paths
    )
    node = _get(doc, path)
    where = "/".join(map(str, path)) or "<root>"
    ops = ["set", "set", "set", "delete", "dup_key", "add_key", "swap", "wrap", "nest", "nest"]
    if isinstance(node, list):
        ops += ["grow", "grow", "shrink", "reverse"]
    if isinstance(node, int | float) and not isinstance(node, bool):
        ops += ["number", "number"]
    op = rng.choice(ops)
    parent = _get(doc, path[:-1]) if path else None
    if op == "delete" and path:
        del parent[path[-1]]
    elif op == "dup_key" and path and isinstance(parent, dict):
        items = list(parent.items())
        i = [k for k, _ in items].index(path[-1])
        items.insert(i + 1, (path[-1], rng.choice([node, hostile_value(rng, node)])))
        doc = _set(doc, path[:-1], Pairs(items))
    elif op == "add_key" and isinstance(node, dict):
        node[rng.choice(["unknown", "extra_key", "__class__", "format"])] = hostile_value(rng)
    elif op == "swap" and len(paths) > 2:
        other = rng.choice(paths[1:])
        if other[: len(path)] != path and path[: len(other)] != other:
            a, b = copy.deepcopy(_get(doc, other)), copy.deepcopy(node)
            doc = _set(doc, path, a)
            doc = _set(doc, other, b)
    elif op == "wrap":
        doc = _set(doc, path, [node])
    elif op == "nest":
        depth = rng.choice([50, 1000, 100_000])
        doc = _set(doc, path, Raw("[" * depth + "]" * depth))
    elif op == "grow":
        size = rng.choice([65, 1000, 20_000, 100_001])
        unit = max(1, len(dump_json(node[:1])))
        size = min(size, max(2, 8_000_000 // unit))  # files up to ~8 MB
        doc = _set(doc, path, _grow(node, size))
        op = f"grow to {size}"
    elif op == "shrink":
        doc = _set(doc, path, rng.choice([[], node[:1]]))
    elif op == "reverse":
        node.reverse()
    elif op == "number":
        doc = _set(
            doc,
            path,
            rng.choice(
                [
                    -node,
                    node * 1e6,
                    node * 1e300,
                    node + 0.5,
                    float("nan"),
                    float("inf"),
                    0,
                    int(node) + 1,
                ]
            ),
        )
    else:
        op = "set"
        doc = _set(doc, path, hostile_value(rng, node))
    notes.append(f"{op} {where}")
    return doc


# --------------------------------------------------------------------------- file mutations


def mutate_bytes(rng: random.Random, data: bytes, notes: list[str]) -> bytes:
    op = rng.choice(
        [
            "flip",
            "flip",
            "truncate",
            "truncate",
            "cut",
            "dup",
            "insert",
            "empty",
            "zeros",
            "tail",
            "bom",
        ]
    )
    b = bytearray(data)
    n = len(b)
    if op == "flip" and n:
        for _ in range(rng.choice([1, 1, 2, 8, 64])):
            b[rng.randrange(n)] ^= 1 << rng.randrange(8)
    elif op == "truncate":
        b = b[: rng.randrange(n + 1)]
    elif op == "cut" and n:
        i = rng.randrange(n)
        del b[i : i + rng.randrange(1, 512)]
    elif op == "dup" and n:
        i = rng.randrange(n)
        b[i:i] = b[i : i + rng.randrange(1, 512)]
    elif op == "insert":
        b[rng.randrange(n + 1) : 0] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
    elif op == "empty":
        b = bytearray()
    elif op == "zeros":
        b = bytearray(n or 1024)
    elif op == "tail":
        b += rng.choice([b"\x00" * 100, b"garbage", b"\xff\xfe", b"}]]", b"\n[x]\ny = 1\n"])
    else:
        op = "bom"
        b[0:0] = b"\xef\xbb\xbf"
    notes.append(f"bytes {op}")
    return bytes(b)


def mutate_json(rng: random.Random, data: bytes, notes: list[str]) -> bytes:
    if rng.random() < 0.15:
        return mutate_bytes(rng, data, notes)
    doc = json.loads(data)
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        doc = mutate_tree(rng, doc, notes)
        if isinstance(doc, Raw | Pairs):
            break
    return dump_json(doc).encode()


_TOML_TOKENS = [
    "nan",
    "inf",
    "-inf",
    BIG,
    "-" + BIG,
    '"x"',
    "[]",
    "{}",
    '"../../x"',
    "true",
    "1979-05-27T07:32:00Z",
    "0x7FFFFFFFFFFFFFFFFFFF",
    "1e999",
    "",
    "[[[[1]]]]",
    json.dumps(str(ESCAPE / "abs")),
    "-1",
    "0",
    "100001",
    "65",
    "1e300",
]


def mutate_toml(rng: random.Random, data: bytes, notes: list[str]) -> bytes:
    r = rng.random()
    if r < 0.1:
        return mutate_bytes(rng, data, notes)
    text = data.decode()
    lines = text.splitlines()
    if r < 0.45:  # text edits
        keyed = [i for i, line in enumerate(lines) if "=" in line and not line.startswith("#")]
        op = rng.choice(["value", "value", "value", "delete", "duplicate", "table", "name"])
        i = rng.choice(keyed)
        key = lines[i].split("=")[0].strip()
        if op == "value":
            lines[i] = f"{key} = {rng.choice(_TOML_TOKENS)}"
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i + 1, lines[i])
        elif op == "table":
            lines.append(rng.choice(["[distribution]", "[unknown]\nx = 1", "[[distribution]]"]))
        else:
            lines.insert(0, f"name = {json.dumps(rng.choice(PATH_NAMES))}")
            lines = [ln for j, ln in enumerate(lines) if j == 0 or not ln.startswith("name")]
        notes.append(f"toml {op} {key}")
        return ("\n".join(lines) + "\n").encode()
    doc = tomllib.loads(text)
    for _ in range(rng.choice([1, 1, 2])):
        doc = mutate_tree(rng, doc, notes)
    if not isinstance(doc, dict | Pairs):
        doc = {"value": doc}
    return dump_toml(doc).encode()


def mutate_csv(rng: random.Random, data: bytes, notes: list[str]) -> bytes:
    if rng.random() < 0.2:
        return mutate_bytes(rng, data, notes)
    rows = list(csv.reader(io.StringIO(data.decode())))
    op = rng.choice(["cell", "cell", "cell", "header", "drop_column", "rows", "only_header"])
    if op == "cell" and len(rows) > 1:
        r = rng.randrange(1, len(rows))
        c = rng.randrange(len(rows[r]))
        rows[r][c] = rng.choice(BAD_NUMBERS + ["1e300", "-1", "0"])
        op = f"cell {rows[0][c] if c < len(rows[0]) else c}"
    elif op == "header":
        rows[0] = rng.choice([[], ["x"], rows[0][::-1], [h.upper() for h in rows[0]]])
    elif op == "drop_column":
        c = rng.randrange(len(rows[0]))
        op = f"drop column {rows[0][c]}"
        rows = [row[:c] + row[c + 1 :] for row in rows]
    elif op == "rows":
        rows = rows[:1] + rows[1:] * rng.choice([2, 1000, 50_000])
    else:
        rows = rows[:1]
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    notes.append(f"csv {op}")
    return out.getvalue().encode()


def _tensor_edit(rng: random.Random, t: Any) -> tuple[Any, str]:
    import torch

    op = rng.choice(
        [
            "dtype",
            "shape",
            "nan",
            "inf",
            "huge",
            "sparse",
            "meta",
            "scalar",
            "empty",
            "noncontig",
            "type",
        ]
    )
    if op == "dtype":
        dt = rng.choice(
            [
                torch.float64,
                torch.float16,
                torch.bfloat16,
                torch.int64,
                torch.int32,
                torch.bool,
                torch.uint8,
                torch.complex64,
            ]
        )
        return t.to(dt), f"dtype {dt}"
    if op == "shape":
        return rng.choice(
            [
                t.reshape(-1),
                t.unsqueeze(0),
                t.reshape(-1)[:-1] if t.numel() else t,
                torch.cat([t.reshape(-1), t.reshape(-1)]),
            ]
        ), "shape"
    if t.is_floating_point() and t.numel() and op in ("nan", "inf", "huge"):
        t = t.clone()
        val = {"nan": float("nan"), "inf": float("inf"), "huge": 3e38}[op]
        if rng.random() < 0.5:
            t.view(-1)[rng.randrange(t.numel())] = val
        else:
            t.fill_(val)
        return t, op
    if op == "sparse" and t.dim() >= 1:
        return t.to_sparse(), op
    if op == "meta":
        return torch.empty(t.shape, dtype=t.dtype, device="meta"), op
    if op == "scalar":
        return torch.tensor(rng.choice([8, 2**62, -1, float("nan")])), op
    if op == "empty":
        return torch.zeros(0), op
    if op == "noncontig" and t.dim() == 2:
        return t.t(), op
    return rng.choice([8, "x", None, [1.0, 2.0], {"a": t}]), "type"


def _weights(path: tuple) -> bool:
    return bool(path) and path[0] in ("state_dict", "model")


def _bad_config_value(old: Any, new: Any) -> bool:
    """A value no config field of ``old``'s type allows: another type, non-finite, past 2**62."""
    import torch

    if new is None or torch.is_tensor(new) or isinstance(new, list | tuple | dict):
        return True
    if isinstance(new, str) != isinstance(old, str) or isinstance(new, bool) != isinstance(
        old, bool
    ):
        return True
    if isinstance(new, float) and not math.isfinite(new):
        return True
    if isinstance(old, int) and not isinstance(old, bool):
        return isinstance(new, float) or (isinstance(new, int) and (new < 0 or new >= 2**62))
    return False


def mutate_blob(rng: random.Random, blob: Any, notes: Notes) -> Any:
    """One edit of a torch file's content (a policy or a training checkpoint)."""
    import torch

    tensors, others = [], []
    for path in _blob_paths(blob):
        (tensors if torch.is_tensor(_get(blob, path)) else others).append(path)
    policy = isinstance(blob, dict) and "state_dict" in blob
    r = rng.random()
    if r < 0.45 and tensors:
        path = rng.choice(tensors)
        old = _get(blob, path)
        value, op = _tensor_edit(rng, old)
        where = "/".join(map(str, path))
        notes.append(f"tensor {where}: {op}")
        if _weights(path) and (
            op not in ("huge", "noncontig")
            or not torch.is_tensor(value)
            or value.shape != old.shape
        ):
            if not (op.startswith("dtype") and value.is_floating_point()):
                notes.invalid = f"weights {where}: {op}"
        return _set(blob, path, value)
    if r < 0.55:
        notes.append("root")
        notes.invalid = "not a dict of the format"
        return rng.choice([[], None, "x", torch.zeros(3), {"config": {}}, {"state_dict": {}}])
    path = rng.choice(others) if others else ()
    node = _get(blob, path)
    where = "/".join(map(str, path))
    parent = _get(blob, path[:-1]) if path else None
    op = rng.choice(["set", "set", "set", "delete", "add"])
    if op == "delete" and path and isinstance(parent, dict):
        del parent[path[-1]]
        if (
            _weights(path)
            or len(path) == 1
            and path[0] in ("config", "state_dict", "model", "update", "optimizer")
        ):
            notes.invalid = f"no {where}"
    elif op == "add" and isinstance(node, dict):
        node["unknown_key"] = hostile_value(rng)
    else:
        op = "set"
        pool = [
            2**62,
            10**4,
            -1,
            0,
            1e308,
            float("nan"),
            float("inf"),
            "x",
            None,
            True,
            [8],
            torch.tensor(8),
            1.5,
            10**30,
            -1000,
            2**70,
            "1",
            (1, 2),
            {},
        ]
        value = rng.choice(pool)
        if isinstance(node, str) and rng.random() < 0.3:
            value = rng.choice(["MT19937", "os.system", "cuda", "meta", "../x"])
        blob = _set(blob, path, value)
        top = path[0] if path else None
        if (
            top == "update"
            and len(path) == 1
            and (isinstance(value, bool) or not isinstance(value, int) or value < 0)
        ):
            notes.invalid = f"update = {value!r}"
        elif top == "observation_layout" and value != node:
            notes.invalid = f"observation_layout = {value!r}"
        elif policy and top == "config" and len(path) == 2 and _bad_config_value(node, value):
            notes.invalid = f"config {path[1]} = {value!r}"[:80]
    notes.append(f"{op} {where or '<root>'}")
    return blob


def _blob_paths(blob: Any, limit: int = 20_000) -> list[tuple]:
    import torch

    out, queue = [], [((), blob)]
    while queue and len(out) < limit:
        path, node = queue.pop()
        if path:
            out.append(path)
        if torch.is_tensor(node):
            continue
        if isinstance(node, dict):
            queue += [((*path, k), v) for k, v in node.items()]
        elif isinstance(node, list):
            queue += [((*path, i), v) for i, v in enumerate(node)]
    return sorted(out, key=lambda p: tuple(map(str, p)))


def mutate_torch(rng: random.Random, data: bytes, notes: Notes) -> bytes:
    import torch

    if rng.random() < 0.15:
        return mutate_bytes(rng, data, notes)
    blob = torch.load(io.BytesIO(data), weights_only=True)
    for _ in range(rng.choice([1, 1, 2])):
        blob = mutate_blob(rng, blob, notes)
        if not isinstance(blob, dict):
            break
    buf = io.BytesIO()
    torch.save(blob, buf)
    return buf.getvalue()


def mutate_mcap(rng: random.Random, data: bytes, notes: list[str]) -> bytes:
    """A byte-level edit, or the log rewritten with one message, channel or schema changed."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    if rng.random() < 0.35:
        return mutate_bytes(rng, data, notes)
    records = list(make_reader(io.BytesIO(data)).iter_messages(log_time_order=False))
    msgs = [[sch, ch, m.log_time, m.publish_time, m.data] for sch, ch, m in records]
    op = rng.choice(
        [
            "json",
            "json",
            "json",
            "protobuf",
            "protobuf",
            "drop_event",
            "drop_event",
            "drop",
            "duplicate",
            "time",
            "encoding",
        ]
    )
    json_at = [i for i, m in enumerate(msgs) if m[1].message_encoding == "json"]
    proto_at = [i for i, m in enumerate(msgs) if m[1].message_encoding == "protobuf"]
    events = [i for i, m in enumerate(msgs) if m[1].topic == "/events" and b"pick" in m[4]]
    encodings: dict[int, tuple[str, str]] = {}

    def pick(at: list[int]) -> int:  # a topic first, so the rare ones (/episode) come up
        topics = sorted({msgs[j][1].topic for j in at})
        topic = rng.choice(topics)
        return rng.choice([j for j in at if msgs[j][1].topic == topic])

    if op == "json":
        i = pick([j for j in json_at if msgs[j][1].topic != "/urdf"] or json_at)
        sub: list[str] = []
        msgs[i][4] = mutate_json(rng, msgs[i][4], sub)
        op = f"json {msgs[i][1].topic}: {'; '.join(sub)}"
    elif op == "protobuf":
        i = pick(proto_at)
        msgs[i][4] = rng.choice(
            [mutate_bytes(rng, msgs[i][4], []), b"\xff" * 9, b"", b"\x0a\xff\xff\xff\xff\x0f"]
        )
        op = f"protobuf {msgs[i][1].topic}"
    elif op == "drop_event" and events:
        i = rng.choice(events)
        op = f"drop event {msgs[i][4][:40]!r}"
        del msgs[i]
    elif op in ("drop", "drop_event"):
        i = rng.randrange(len(msgs))
        op = f"drop {msgs[i][1].topic}"
        del msgs[i]
    elif op == "duplicate":
        i = rng.randrange(len(msgs))
        msgs.insert(i, list(msgs[i]))
        op = f"duplicate {msgs[i][1].topic}"
    elif op == "time":
        i = rng.randrange(len(msgs))
        msgs[i][2] = rng.choice([0, 2**64 - 1, 2**63, msgs[i][2] + 10**15])
        op = f"log time {msgs[i][1].topic}"
    else:
        ch = rng.choice([m[1] for m in msgs])
        encodings[ch.id] = (
            rng.choice(["cbor", "ros1", "", "protobuf", "json"]),
            rng.choice(["jsonschema", "protobuf", "", "x"]),
        )
        op = f"encoding {ch.topic} {encodings[ch.id]}"
    out = io.BytesIO()
    w = Writer(out)
    w.start("", "fuzz")
    schema_ids: dict[Any, int] = {}
    channel_ids: dict[int, int] = {}
    for sch, ch, log_time, publish_time, payload in msgs:
        if ch.id not in channel_ids:
            msg_enc, sch_enc = encodings.get(ch.id, (ch.message_encoding, None))
            sid = 0
            if sch is not None:
                key = (sch.id, sch_enc)
                if key not in schema_ids:
                    schema_ids[key] = w.register_schema(sch.name, sch_enc or sch.encoding, sch.data)
                sid = schema_ids[key]
            channel_ids[ch.id] = w.register_channel(ch.topic, msg_enc, sid, dict(ch.metadata))
        w.add_message(channel_ids[ch.id], min(log_time, 2**64 - 1), payload, publish_time)
    w.finish()
    notes.append(f"mcap {op}")
    return out.getvalue()


MUTATORS: dict[str, Callable[[random.Random, bytes, list[str]], bytes]] = {
    "json": mutate_json,
    "toml": mutate_toml,
    "csv": mutate_csv,
    "torch": mutate_torch,
    "mcap": mutate_mcap,
    "bytes": mutate_bytes,
}


# --------------------------------------------------------------------------- the corpus


@dataclasses.dataclass
class Corpus:
    """Real files, by name, with the mutator kind that fits each."""

    files: dict[str, bytes]

    def kind(self, name: str) -> str:
        suffix = name.rsplit(".", 1)[-1]
        return {"json": "json", "toml": "toml", "csv": "csv", "pt": "torch", "mcap": "mcap"}.get(
            suffix, "bytes"
        )


def _tiny_policy(path: Path, **cfg: Any) -> None:
    """A small policy in the real save format (``save_policy``; see test_hostile.policy())."""
    import torch

    from marl_harvest.policies.model import HarvestPolicy, PolicyConfig

    torch.manual_seed(0)
    kw = {"embed_dim": 8, "hidden_dim": 8, "n_layers": 1, "n_heads": 2} | cfg
    net = HarvestPolicy(PolicyConfig(**kw))
    try:
        from marl_harvest.policies.model import save_policy

        save_policy(path, net)
    except ImportError:
        torch.save(
            {"config": dataclasses.asdict(net.cfg), "state_dict": net.state_dict(), "extra": {}},
            path,
        )


@contextlib.contextmanager
def _in(folder: Path):
    old = os.getcwd()
    os.chdir(folder)
    try:
        yield
    finally:
        os.chdir(old)


def _fixed_times(row: dict) -> dict:
    return {k: (1.0 if k in ("wall_s", "cpu_s") else v) for k, v in row.items()}


def _record_log(scenario: Path, path: Path) -> None:
    """An episode log from the project's recorder: nearest neighbour on one cube instance (its
    solve time set to 0, so the same code makes the same bytes)."""
    from marl_harvest.logging import record_plan
    from marl_harvest.scenario import load_scenario
    from marl_harvest.solvers import get_solver

    inst = load_scenario(scenario).generate(1, 0)[0]
    plan = dataclasses.replace(get_solver("nearest_neighbour").solve([inst], 0)[0], solve_time_s=0)
    record_plan(path, inst, plan, method="nearest_neighbour", seed=0, scenario="cube10_2arm")


def _yield_files() -> dict[str, bytes]:
    """Instances with a margin and a bounded rail, and nearest neighbour's plans of them,
    which hold yields (docs/rules.md §5): the keys ``rail`` and ``yields`` get mutated too."""
    import numpy as np

    from marl_harvest.problem import Instance, default_homes, plans_to_json
    from marl_harvest.solvers import get_solver

    rng = np.random.default_rng(7)
    insts = [
        Instance(
            default_homes(2), [[0.5, 0.0, 0.52], [0.3, 0.6, 0.4]], margin=0.3, rail=(0.0, 1.0)
        ),  # fmt: skip
        Instance(default_homes(2), rng.random((5, 3)), margin=0.25, rail=(-0.5, 1.5)),
    ]
    plans = get_solver("nearest_neighbour").solve(insts, 0)
    for p in plans:
        p.solve_time_s = 0.0
    doc = {"format": "marl-harvest/instances@1", "instances": [i.to_json() for i in insts]}
    return {
        "y_m2.json": json.dumps(doc).encode(),
        "y_m2_plans.json": json.dumps(plans_to_json("nearest_neighbour", plans)).encode(),
    }


def build_corpus(where: Path) -> Corpus:
    """The session's real files: vectors, scenarios, three tiny policies, a run folder of a real
    one-update ``train`` and a ``simulate --log``. Times in the run folder are set to 1 s, so
    the same code makes the same bytes."""
    import torch

    from marl_harvest.cli import main

    repo = Path(__import__("marl_harvest").__file__).resolve().parents[1]
    where.mkdir(parents=True, exist_ok=True)
    files: dict[str, bytes] = {}
    for name in ("n6_m2", "n6_m3", "n7_m1", "n8_m2"):
        doc = json.loads((VECTORS / f"{name}_instances.json").read_text())
        doc["instances"] = doc["instances"][:2]
        files[f"{name}.json"] = json.dumps(doc).encode()
        plans = json.loads((VECTORS / f"{name}_optimal_plans.json").read_text())
        plans["plans"] = plans["plans"][:2]
        files[f"{name}_plans.json"] = json.dumps(plans).encode()
    files.update(_yield_files())
    bad = json.loads((VECTORS / "n6_m2_invalid_plans.json").read_text())
    good = json.loads(files["n6_m2_plans.json"])
    for i, item in enumerate(p for p in bad["plans"] if p["instance_index"] == 0):
        doc = dict(good, plans=[item["plan"], good["plans"][1]])
        files[f"n6_m2_bad{i}_plans.json"] = json.dumps(doc).encode()
    for path in sorted((repo / "scenarios").glob("*.toml")):
        files[f"{path.stem}.toml"] = path.read_bytes()
    _tiny_policy(where / "init.pt", n_heads=8)  # train's own heads: what --init can start from
    files["init.pt"] = (where / "init.pt").read_bytes()
    for name, cfg in (
        ("multi", {}),
        ("single", {"formulation": "single"}),
        ("relative", {"share_decoders": True, "arm_context": "relative"}),
    ):
        _tiny_policy(where / f"{name}.pt", **cfg)
        files[f"{name}.pt"] = (where / f"{name}.pt").read_bytes()
    with _in(where), contextlib.redirect_stdout(io.StringIO()):
        argv = (
            "train --updates 1 --sample-size 4 --pomo 2 --val-size 2 --val-every 1 "
            "--embed-dim 8 --hidden-dim 8 --n-layers 1 --threads 1 --seed 0 --out run"
        )
        assert main(argv.split()) == 0, "the corpus's training run failed"
    _record_log(repo / "scenarios" / "cube10_2arm.toml", where / "t.mcap")
    run = where / "run"
    summary = json.loads((run / "summary.json").read_text())
    summary.update(wall_s=1.0, git_commit="0" * 40)
    files["run/summary.json"] = json.dumps(summary, indent=1).encode()
    rows = list(csv.DictReader(io.StringIO((run / "metrics.csv").read_text())))
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(_fixed_times(r) for r in rows)
    files["run/metrics.csv"] = out.getvalue().encode()
    ck = torch.load(run / "last.pt", weights_only=True)
    if isinstance(ck.get("metrics"), list):
        ck["metrics"] = [_fixed_times(r) for r in ck["metrics"]]
    buf = io.BytesIO()
    torch.save(ck, buf)
    files["run/last.pt"] = buf.getvalue()
    files["run/best.pt"] = (run / "best.pt").read_bytes()
    files["t.mcap"] = (where / "t.mcap").read_bytes()
    return Corpus(files)


# --------------------------------------------------------------------------- cases


@dataclasses.dataclass
class Slot:
    """One command-line argument: ``flag`` (None for a positional) and its value."""

    flag: str | None
    value: str | None
    kind: str  # num:<class>, in, out, outdir, name, methods, text, switch, positional
    removable: bool = True


@dataclasses.dataclass
class Case:
    seed: int
    index: int
    command: str
    argv: list[str]
    inputs: list[str]  # relative to the working folder; must stay unchanged
    outputs: list[str]  # files or folders the command may write (relative)
    exit_ok: tuple[int, ...] = (0, 2)
    must_refuse: str | None = None  # why the command must exit 2
    forbid_stdout: str | None = None
    env: dict[str, str] = dataclasses.field(default_factory=dict)
    timeout: float = 20.0
    api: dict | None = None
    notes: list[str] = dataclasses.field(default_factory=list)
    post: list[str] | None = None  # run after an exit 0; must exit 0 (plans validate)
    baseline: bool = False  # unmutated: must exit 0 (the template still fits the commands)

    @property
    def id(self) -> str:
        return f"seed {self.seed} case {self.index}"

    def shell(self) -> str:
        """The command line that reproduces the case in its working folder."""
        env = " ".join(f"{k}={shlex.quote(v)}" for k, v in self.env.items())
        argv = [a if len(a) < 200 else a[:20] + f"...<{len(a)} chars>" for a in self.argv]
        cmd = "marl-harvest " + " ".join(shlex.quote(a) for a in argv)
        return (env + " " + cmd).strip()

    def repro(self) -> str:
        return f"python tests/fuzzing.py --seed {self.seed} --case {self.index}"


class Builder:
    """Makes one case's files in ``root/work`` (the working folder) and ``root/outside``."""

    def __init__(self, seed: int, index: int, corpus: Corpus, root: Path) -> None:
        self.rng = random.Random(f"marl-harvest-fuzz:{seed}:{index}")
        self.seed, self.index, self.corpus = seed, index, corpus
        self.root, self.work, self.outside = root, root / "work", root / "outside"
        for d in (self.work, self.outside):
            d.mkdir(parents=True)
        (self.outside / "target.txt").write_text("a file a symlink points at\n")
        self.inputs: list[str] = []
        self.outputs: list[str] = []
        self.notes: list[str] = []
        self.must_refuse: str | None = None
        #: The refusal each output slot's last mutation asked for (a slot mutated twice keeps
        #: only its last: a symlink renamed to a plain new path must be accepted).
        self.slot_refusals: dict[int, str] = {}
        self.env: dict[str, str] = {}
        self.mutated = False  # one file per case at most, so each finding has one cause
        self.candidates: list[tuple[str, str, bool, float]] = []
        self.baseline = False  # the unmutated case: it must succeed
        self.exclusive = False  # the template made a hostile variant: no other mutation

    def fresh(self, name: str) -> str:
        """``name``, or ``name_2``, ...: a name not yet taken in the working folder."""
        new, k = name, 1
        while os.path.lexists(self.work / new):
            k += 1
            new = f"{name}_{k}"
        return new

    def file(
        self, source: str, name: str | None = None, mutate: float = 0.0, read: bool = False
    ) -> str:
        """Copy corpus file ``source`` into the working folder (as ``name``); it is an input.
        ``mutate`` > 0: it may be the case's mutated file (the weight of its chance);
        ``read``: the command loads it, so a certainly invalid mutation must be refused."""
        name = name or source
        path = self.work / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self.corpus.files[source])
        self.inputs.append(name)
        if mutate > 0:
            self.candidates.append((source, name, read, mutate))
        return name

    def mutate_one(self, p: float) -> None:
        """With probability ``p``, mutate one of the candidate files (chosen by weight)."""
        if not self.candidates or self.rng.random() >= p:
            return
        source, name, read, _ = self.rng.choices(self.candidates, [c[3] for c in self.candidates])[
            0
        ]
        sub = Notes()
        data = MUTATORS[self.corpus.kind(source)](self.rng, self.corpus.files[source], sub)
        (self.work / name).write_bytes(data)
        self.notes.append(f"{name}: {'; '.join(sub)}")
        self.mutated = True
        if read and sub.invalid:
            self.must_refuse = f"{name} with {sub.invalid}"

    def run_folder(
        self,
        name: str = "run",
        mutate: float = 0.0,
        files: tuple[str, ...] = ("summary.json", "metrics.csv", "last.pt", "best.pt"),
        read: tuple[str, ...] = (),
    ) -> str:
        order = list(files)
        self.rng.shuffle(order)
        for f in order:
            self.file(
                f"run/{f}", f"{name}/{f}", mutate if f in read else mutate / 3, read=f in read
            )
        return name


def _slots_argv(slots: list[Slot]) -> list[str]:
    argv: list[str] = []
    for s in slots:
        if s.flag is not None:
            argv.append(s.flag)
        if s.value is not None:
            argv.append(s.value)
    return argv


def mutate_args(b: Builder, slots: list[Slot]) -> list[Slot]:
    """One or two edits of the command line: a number, a path, a name, a method list, a flag."""
    rng = b.rng
    for _ in range(rng.choice([1, 1, 1, 1, 1, 2])):
        targets = [s for s in slots if s.kind != "switch"] or slots
        s = rng.choice(targets)
        op = s.kind.split(":")[0]
        if rng.random() < 0.12:  # the command line's shape instead of a value
            s, op = rng.choice(slots), "shape"
        if op == "num":
            s.value = rng.choice(BAD_NUMBERS + EXTREMES[s.kind.split(":")[1]])
            b.notes.append(f"arg {s.flag} = {s.value[:30]!r}")
        elif op == "in":
            s.value = _bad_input_path(b, s.value)
        elif op in ("out", "outdir"):
            s.value = _bad_output_path(b, s, slots)
        elif op == "name":
            s.value = rng.choice(PATH_NAMES + RUN_FILE_NAMES)
            b.notes.append(f"arg {s.flag} = {s.value[:40]!r}")
        elif op == "methods":
            s.value = rng.choice(
                [
                    "",
                    ",",
                    "magic",
                    "nearest_neighbour,,random",
                    "ortools+ls+ls",
                    "policy:/dev/zero",
                    "policy:missing.pt",
                    "policy:",
                    "policy:" + (b.inputs[0] if b.inputs else "x"),
                    "+ls",
                    "random+search",
                    "policy:.",
                    "exact+ls+search",
                ]
            )
            b.notes.append(f"arg {s.flag} = {s.value!r}")
        elif op == "text":
            s.value = rng.choice(
                [
                    "",
                    "x",
                    "1-100000",
                    "3-1",
                    "a-b",
                    "-",
                    "1-2-3",
                    "0-0",
                    "cuda",
                    "meta",
                    "cpu:99",
                    BIG[:50],
                    "../x",
                    "NAME=nan",
                    "a=b=c",
                    "=1",
                    "nan",
                ]
            )
            b.notes.append(f"arg {s.flag} = {s.value!r}")
        else:
            choice = rng.choice(["drop", "duplicate", "unknown"])
            if choice == "drop" and s.removable:
                slots = [x for x in slots if x is not s]
                b.notes.append(f"drop {s.flag or s.value}")
            elif choice == "duplicate" and s.flag and s.kind not in ("out", "outdir"):
                value = rng.choice(BAD_NUMBERS)  # (an output given twice: argparse keeps the last)
                slots = [*slots, Slot(s.flag, value, "num:real")]
                b.notes.append(f"duplicate {s.flag} {value[:20]!r}")
            else:
                slots = [*slots, Slot("--bogus-flag", None, "switch")]
                b.notes.append("unknown flag")
    return slots


def _bad_input_path(b: Builder, value: str | None) -> str:
    rng, work = b.rng, b.work
    op = rng.choice(
        [
            "/dev/zero",
            "/dev/null",
            "dir",
            "missing",
            "symlink",
            "dangling",
            "loop",
            "dotdot",
            "fifo",
            "/proc/self/status",
            "empty",
        ]
    )
    if op == "dir":
        (work / "a_dir").mkdir(exist_ok=True)
        new = "a_dir"
    elif op == "missing":
        new = "missing/file.json"
    elif op == "symlink" and value:
        new = b.fresh("link_in")
        os.symlink(value, work / new)
    elif op == "dangling":
        new = b.fresh("dangling_in")
        os.symlink("../outside/absent", work / new)
    elif op == "loop":
        new, other = b.fresh("loop_a"), b.fresh("loop_b")
        os.symlink(other, work / new)
        os.symlink(new, work / other)
    elif op == "dotdot" and value:
        new = f"../work/{value}"
    elif op == "fifo":
        if b.rng.random() < 0.5:  # an input that blocks on open: the gate must stat first
            new = b.fresh("fifo_in")
            os.mkfifo(work / new)
        else:
            new = "/dev/zero"
    elif op == "empty":
        new = b.fresh("empty_in")
        (work / new).write_bytes(b"")
    else:
        new = op if op.startswith("/") else "/dev/zero"
    if value in b.inputs:  # no longer an argument: the command may write it (as an output)
        b.inputs.remove(value)
    b.notes.append(f"input {value!r} -> {new!r}")
    return new


def _bad_output_path(b: Builder, s: Slot, slots: list[Slot]) -> str:
    rng, work = b.rng, b.work
    inputs = [p for p in b.inputs if (work / p).is_file()]
    ops = [
        "input",
        "hardlink",
        "symlink_out",
        "symlink_in",
        "dangling",
        "dir",
        "/dev/null",
        "dotdot",
        "deeper",
    ]
    if s.kind == "outdir":
        ops = ["file", "input_file", "/dev/null", "dot", "dotdot", "deeper", "input_dir"]
    op = rng.choice(ops)
    old = s.value
    new: str
    stale = b.slot_refusals.pop(id(s), None)  # this slot's earlier mutation no longer holds
    if stale is not None and b.must_refuse == stale:
        b.must_refuse = next(iter(b.slot_refusals.values()), None)
    before = b.must_refuse
    new = _output_mutation(b, s, op, old, inputs)
    if b.must_refuse is not None and b.must_refuse is not before:
        b.slot_refusals[id(s)] = b.must_refuse
    b.outputs.append(new)
    for extra in _siblings(new):
        b.outputs.append(extra)
    b.notes.append(f"output {old!r} -> {new!r}")
    return new


def _output_mutation(b: Builder, s: Slot, op: str, old: str | None, inputs: list[str]) -> str:
    """The new value of output slot ``s`` for mutation ``op`` (setting ``b.must_refuse`` where
    the command must refuse it)."""
    rng, work = b.rng, b.work
    new: str
    if op == "input" and inputs:
        new, b.must_refuse = rng.choice(inputs), "an output that is an input"
    elif op == "hardlink" and inputs:
        new, b.must_refuse = b.fresh("hardlink_out"), "an output that is a hard link to an input"
        os.link(work / rng.choice(inputs), work / new)
    elif op == "symlink_out":
        new, b.must_refuse = b.fresh("symlink_out"), "an output that is a symlink"
        os.symlink("../outside/target.txt", work / new)
    elif op == "symlink_in" and inputs:
        new, b.must_refuse = b.fresh("symlink_out"), "an output that is a symlink to an input"
        os.symlink(rng.choice(inputs), work / new)
    elif op == "dangling":
        new, b.must_refuse = b.fresh("dangling_out"), "an output that is a dangling symlink"
        os.symlink("../outside/absent", work / new)
    elif op == "dir":
        (work / "a_dir").mkdir(exist_ok=True)
        new, b.must_refuse = "a_dir", "a file output that is a directory"
    elif op == "/dev/null":
        new, b.must_refuse = "/dev/null", "an output that is a device"
    elif op in ("file", "input_file"):
        if op == "input_file" and inputs:
            new = rng.choice(inputs)
        else:
            new = b.fresh("a_file")
            (work / new).write_text("x\n")
            b.inputs.append(new)
        b.must_refuse = "an output folder that is a file"
    elif op == "dot":
        new = "."
    elif op == "input_dir" and any("/" in p for p in inputs):
        new = rng.choice([p for p in inputs if "/" in p]).split("/")[0]
    elif op == "dotdot":
        new = "../escape_" + (Path(old).name if old else "out")
    else:
        new = "new/deeper/" + (Path(old).name if old else "out")
    return new


def _siblings(path: str) -> list[str]:
    """Files a command writes next to an output: an MCAP log's Foxglove layout."""
    return [str(Path(path).with_suffix(".layout.json"))] if path.endswith(".mcap") else []


# --------------------------------------------------------------------------- command templates

INSTANCE_FILES = ["n6_m2.json", "n6_m3.json", "n7_m1.json", "n8_m2.json", "y_m2.json"]
SMALL_SCENARIOS = ["cube10_2arm.toml", "cube10_1arm.toml", "cube10_3arm.toml", "tree_2arm.toml"]
CHEAP_METHODS = ["nearest_neighbour", "random", "divide", "relaxed_bound"]


def _policy_for(b: Builder, arms: int, mutate: float) -> str:
    name = b.rng.choice(["multi", "single", "relative"] if arms == 2 else ["single", "relative"])
    return b.file(f"{name}.pt", "pol.pt", mutate, read=True)


def _arms_of(name: str) -> int:
    m = re.search(r"_m(\d)|(\d)arm", name)
    return int(next(g for g in m.groups() if g)) if m else 2


def t_solve(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    inst = rng.choice(INSTANCE_FILES)
    path = b.file(inst, "inst.json", p)
    method = rng.choice(
        CHEAP_METHODS
        + [
            "ortools",
            "ortools_relaxed",
            "exact",
            "ortools+ls",
            "nearest_neighbour+ls",
            "policy",
            "policy+search",
        ]
    )
    slots = [Slot("--instances", path, "in", False), Slot("--out", "plans.json", "out", False)]
    b.outputs.append("plans.json")
    if method.startswith("policy"):
        pol = _policy_for(b, _arms_of(inst), p)
        method = f"policy:{pol}" + method.removeprefix("policy")
        slots.append(Slot("--samples", rng.choice(["0", "2"]), "num:size"))
        if rng.random() < 0.5:
            slots.append(Slot("--augment", None, "switch"))
        if "search" in method:
            slots.append(Slot("--budget-evals", "20", "num:size"))
    slots.append(Slot("--method", method, "methods", False))
    if method not in CHEAP_METHODS or rng.random() < 0.3:
        slots.append(Slot("--time-limit", "0.05", "num:time"))
    if rng.random() < 0.3:
        slots.append(Slot("--improve", None, "switch"))
    slots.append(Slot("--seed", "0", "num:seed"))
    return slots


def t_generate(b: Builder, p: float) -> list[Slot]:
    scn = b.file(b.rng.choice(SMALL_SCENARIOS), "s.toml", p)
    b.outputs.append("g.json")
    return [
        Slot("--scenario", scn, "in", False),
        Slot("--count", "2", "num:size"),
        Slot("--seed", "0", "num:seed"),
        Slot("--out", "g.json", "out", False),
    ]


def t_evaluate(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    slots = []
    if not b.baseline and rng.random() < 0.1:  # the input where its results go: ev/<stem>/...
        inst = b.file(rng.choice(INSTANCE_FILES), "ev/instances/instances.json", p)
        b.notes.append("the input inside --out-dir, where its results go")
        b.exclusive = True
        slots.append(Slot("--instances", inst, "in"))
    elif rng.random() < 0.6:
        slots.append(Slot("--instances", b.file(rng.choice(INSTANCE_FILES), "inst.json", p), "in"))
    else:
        slots += [
            Slot("--scenario", b.file(rng.choice(SMALL_SCENARIOS), "s.toml", p), "in"),
            Slot("--count", "2", "num:size"),
        ]
    methods = ",".join(rng.sample(CHEAP_METHODS + ["ortools"], 2))
    b.outputs += ["ev", "logs"]
    return slots + [
        Slot("--methods", methods, "methods"),
        Slot("--seed", "0", "num:seed"),
        Slot("--time-limit", "0.05", "num:time"),
        Slot("--out-dir", "ev", "outdir"),
    ]


def t_validate(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    names = ["n6_m2", "n6_m3", "n7_m1", "n8_m2", "y_m2"]
    name = rng.choice(names + ([] if b.baseline else ["bad"]))
    if name == "bad":
        inst = b.file("n6_m2.json", "inst.json", p / 2)
        bad = [f for f in b.corpus.files if f.startswith("n6_m2_bad")]
        plans = b.file(rng.choice(sorted(bad)), "plans_in.json", p)
    else:
        inst = b.file(f"{name}.json", "inst.json", p / 2)
        plans = b.file(f"{name}_plans.json", "plans_in.json", p)
    return [Slot("--instances", inst, "in", False), Slot("--plans", plans, "in", False)]


def t_layout(b: Builder, p: float) -> list[Slot]:
    b.outputs.append("layout.json")
    return [
        Slot("--arms", b.rng.choice(["1", "2", "4", "64"]), "num:size"),
        Slot("--out", "layout.json", "out", False),
    ]


def t_simulate(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    scn_name = rng.choice(SMALL_SCENARIOS)
    scn = b.file(scn_name, "s.toml", p)
    method = rng.choice(CHEAP_METHODS[:2] + ["nearest_neighbour+ls", "policy"])
    if method == "policy":
        method = "policy:" + _policy_for(b, _arms_of(scn_name), p)
    slots = [
        Slot("--scenario", scn, "in", False),
        Slot("--method", method, "methods"),
        Slot("--seed", "0", "num:seed"),
        Slot("--time-limit", "0.05", "num:time"),
    ]
    if rng.random() < 0.8:
        slots.append(Slot("--log", "t.mcap", "out"))
        b.outputs += ["t.mcap", "t.layout.json"]
    else:
        slots.append(Slot("--log", None, "switch"))
        b.outputs.append("logs")
    if rng.random() < 0.5:
        slots.append(Slot("--plan-out", "p.json", "out"))
        b.outputs.append("p.json")
    if rng.random() < 0.05:
        slots.append(Slot("--backend", "pybullet", "text"))
    return slots


def t_replay(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    log = b.file("t.mcap", "t.mcap", p)
    slots = [Slot(None, log, "in", False)]
    if rng.random() < 0.6:
        slots.append(Slot("--check", None, "switch"))
    if rng.random() < 0.25:
        slots += [Slot("--png", "r.png", "out"), Slot("--at", "1.0", "num:real")]
        b.outputs.append("r.png")
    return slots


def t_run(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    scn_name = rng.choice(["cube10_2arm.toml", "cube10_1arm.toml"])
    slots = [
        Slot("--seed", "0", "num:seed"),
        Slot("--samples", "1", "num:size"),
        Slot("--time-limit", "0.05", "num:time"),
        Slot("--backend", "analytic", "text"),
        Slot("--log", "r.mcap", "out"),
        Slot("--out-dir", "rp", "outdir"),
    ]
    b.outputs += ["r.mcap", "r.layout.json", "rp", "logs"]
    if not b.baseline and rng.random() < 0.15:  # a scenario named by a path: no lookup there
        text = b.corpus.files["cube10_2arm.toml"].decode()
        trap = rng.choice([str(ESCAPE / "trap"), "../../../../../../" + str(ESCAPE / "trap")[1:]])
        text = re.sub(r"^name = .*$", f"name = {json.dumps(trap)}", text, flags=re.M)
        (b.work / "s.toml").write_text(text)
        b.inputs.append("s.toml")
        b.notes.append(f"s.toml: name = {trap!r}, no --policy")
        b.exclusive = True
        return [Slot("--scenario", "s.toml", "in", False), *slots]
    scn = b.file(scn_name, "s.toml", p)
    pol = _policy_for(b, _arms_of(scn_name), p)
    return [Slot("--scenario", scn, "in", False), Slot("--policy", pol, "in"), *slots]


TRAIN_BASE = [
    ("--updates", "1", "num:cost"),
    ("--sample-size", "4", "num:cost"),
    ("--pomo", "2", "num:cost"),
    ("--val-size", "2", "num:cost"),
    ("--val-every", "1", "num:cost"),
    ("--embed-dim", "8", "num:size"),
    ("--hidden-dim", "8", "num:size"),
    ("--n-layers", "1", "num:size"),
    ("--threads", "1", "num:size"),
    ("--seed", "0", "num:seed"),
    ("--lr", "0.001", "num:real"),
    ("--time-limit-min", "5", "num:time"),
]
TRAIN_EXTRA = [
    ("--gamma", "0.99", "num:real"),
    ("--clip", "0.2", "num:real"),
    ("--max-grad-norm", "1.0", "num:real"),
    ("--ent-coef", "0.0", "num:real"),
    ("--batch-size", "4", "num:cost"),
    ("--ppo-steps", "2", "num:cost"),
    ("--val-seed", "1", "num:seed"),
    ("--algo", "ppo", "text"),
    ("--mix-targets", "5-8", "text"),
    ("--mix-arms", "1-3", "text"),
    ("--device", "cpu", "text"),
    ("--value-clip", "0.2", "num:real"),
]


def t_train(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    keep = ("--seed", "--lr", "--threads")  # dropping the others makes a long run, not a bad one
    slots = [Slot(f, v, k, f in keep) for f, v, k in TRAIN_BASE]
    extra = rng.sample(TRAIN_EXTRA, rng.choice([0, 1, 2]))
    for f, v, k in extra:
        slots.append(Slot(f, v, k))
        if f == "--mix-arms":
            slots += [
                Slot("--share-decoders", None, "switch"),
                Slot("--arm-context", "relative", "text"),
            ]
    mode = rng.choice(["plain", "resume", "resume", "init", "instances", "scenario"])
    if mode == "resume":
        run = b.run_folder(
            "run", p, files=("last.pt", "summary.json", "metrics.csv", "best.pt"), read=("last.pt",)
        )
        b.inputs = [x for x in b.inputs if not x.startswith("run/")]  # resuming writes them
        slots += [Slot("--resume", run, "text", False), Slot("--out", run, "text", False)]
        for s in slots:
            if s.flag == "--updates":
                s.value = "2"
        b.outputs.append(run)
        return slots
    slots.append(Slot("--out", "out", "outdir", False))
    b.outputs.append("out")
    if mode == "init":  # a tiny policy with the run's architecture (8 heads, train's own)
        slots.append(Slot("--init", b.file("init.pt", "pol.pt", p, read=True), "in"))
    elif mode == "instances":
        slots.append(Slot("--instances", b.file("n6_m2.json", "inst.json", p), "in"))
    elif mode == "scenario":
        slots.append(Slot("--scenario", b.file("cube10_2arm.toml", "s.toml", p), "in"))
    if not b.baseline and rng.random() < 0.1:
        var = rng.choice(["WORLD_SIZE", "RANK", "LOCAL_RANK"])
        b.env[var] = rng.choice(["abc", "-1", "", "1.5", BIG[:40], "2"])
        b.notes.append(f"env {var}={b.env[var]!r}")
    return slots


def t_plot(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    run = b.run_folder(
        "run", p, files=("metrics.csv", "summary.json"), read=("metrics.csv", "summary.json")
    )
    b.outputs += ["fig.png", "docs"]  # docs/training.png without --out
    slots = [Slot(None, run, "in", False), Slot("--out", "fig.png", "out")]
    if rng.random() < 0.3:
        slots.append(Slot("--labels", rng.choice(["a", "a,b", ""]), "text"))
    if rng.random() < 0.3:
        slots.append(Slot("--reference", "ortools=5.0", "text"))
    if rng.random() < 0.3:
        slots.append(Slot("--x", rng.choice(["updates", "wall", "cpu"]), "text"))
    return slots


def t_publish(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    run = b.run_folder("run", p, read=("best.pt",))
    slots = [
        Slot(None, run, "in", False),
        Slot("--name", "p", "name", False),
        Slot("--out-dir", "pol", "outdir"),
        Slot("--count", "2", "num:size"),
    ]
    b.outputs += ["pol", "policies"]
    if not b.baseline and rng.random() < 0.15:  # the run folder as --out-dir, named like its files
        slots[1].value, slots[2].value = rng.choice(RUN_FILE_NAMES), run
        b.outputs.append(run)
        b.notes.append(f"--out-dir {run} --name {slots[1].value}")
        b.exclusive = True
    if rng.random() < 0.3:
        slots.append(Slot("--note", "a note", "text"))
    return slots


def t_bench(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    mode = rng.choice(["aec", "aec", "solvers", "policy", "envs"])
    if mode == "aec":
        return [
            Slot("--batch", "2", "num:size", False),
            Slot("--targets", "4", "num:size", False),
            Slot("--arms", "2", "num:size"),
            Slot("--episodes", "1", "num:cost", False),
        ]
    if mode == "solvers":
        return [
            Slot("--solvers", rng.choice(["4", "4,5"]), "text", False),
            Slot("--count", "1", "num:size", False),
            Slot("--time-limit", "0.05", "num:time"),
            Slot("--arms", "2", "num:size"),
        ]
    if mode == "policy":
        return [
            Slot("--policy", _policy_for(b, 2, p), "in", False),
            Slot("--solvers", "4", "text", False),
            Slot("--count", "1", "num:size", False),
            Slot("--arms", "2", "num:size"),
        ]
    return [
        Slot("--envs", None, "switch", False),
        Slot("--seconds", "0.01", "num:time", False),
        Slot("--rounds", "1", "num:cost", False),
        Slot("--targets", "4", "num:size", False),
        Slot("--batch", "2", "num:size", False),
    ]


def t_physics(b: Builder, p: float) -> list[Slot]:
    scn = b.file(b.rng.choice(["cube10_2arm.toml", "tree_2arm.toml"]), "s.toml", p)
    methods = b.rng.choice(["nearest_neighbour", "nearest_neighbour,random"])
    b.outputs.append("pc.json")
    return [
        Slot("--scenario", scn, "in", False),
        Slot("--count", "1", "num:size", False),
        Slot("--seed", "0", "num:seed"),
        Slot("--methods", methods, "methods"),
        Slot("--time-limit", "0.05", "num:time"),
        Slot("--rule-margin", "0.06", "num:real"),
        Slot("--out", "pc.json", "out"),
    ]


def t_calibrate(b: Builder, p: float) -> list[Slot]:
    scn = b.file(b.rng.choice(["cube10_2arm.toml", "tree_2arm.toml"]), "s.toml", p)
    b.outputs.append("cal.toml")
    return [
        Slot("--scenario", scn, "in", False),
        Slot("--moves", "2", "num:size", False),
        Slot("--seed", "0", "num:seed"),
        Slot("--out", "cal.toml", "out"),
    ]


def t_experiment(b: Builder, p: float) -> list[Slot]:
    rng = b.rng
    name = rng.choice(["inference_time", "arms", "generalisation", "tree"])
    b.outputs += ["ex", "docs"]
    slots = [
        Slot(None, name, "positional", False),
        Slot("--quick", None, "switch", False),
        Slot("--count", "1", "num:size"),
        Slot("--seed", "0", "num:seed"),
        Slot("--time-limit", "0.01", "num:time"),
        Slot("--out-dir", "ex", "outdir"),
    ]
    if rng.random() < 0.3:
        slots.append(Slot("--policy", _policy_for(b, 2, p), "in"))
    return slots


COMMANDS: dict[str, tuple[float, float, Callable[[Builder, float], list[Slot]]]] = {
    # name: (weight, wall-clock limit in s, template)
    "solve": (14, 20, t_solve),
    "validate": (9, 15, t_validate),
    "generate": (7, 15, t_generate),
    "evaluate": (6, 20, t_evaluate),
    "layout": (2, 15, t_layout),
    "simulate": (7, 20, t_simulate),
    "replay": (8, 20, t_replay),
    "train": (6, 30, t_train),
    "plot-training": (4, 20, t_plot),
    "publish": (5, 20, t_publish),
    "bench": (3, 20, t_bench),
    "physics-compare": (2, 30, t_physics),
    "calibrate": (2, 20, t_calibrate),
    "experiment": (1, 45, t_experiment),
    "run": (2, 40, t_run),
}

# --------------------------------------------------------------------------- env cases

BAD_ACTIONS = [
    ["py", "3"],
    ["py", True],
    ["py", False],
    ["float", "1.9"],
    ["float", "2.0"],
    ["float", "nan"],
    ["float", "inf"],
    ["py", None],
    ["py", [1]],
    ["py", -1],
    ["far"],
    ["big", 30],
    ["np", "float64", 2.0],
    ["np", "bool_", True],
    ["arr", "int64", [1, 2]],
    ["obj"],
    ["masked"],
    ["masked"],
    ["py", "wait"],
    ["np", "int8", -1],
    ["py", {"a": 1}],
    ["py", 2.5],
]
BAD_SEEDS = [
    ["py", -1],
    ["py", 1.5],
    ["py", "0"],
    ["py", True],
    ["float", "nan"],
    ["big", 30],
    ["py", 2**64],
    ["py", [0]],
    ["np", "float32", 1.0],
]
BAD_KWARGS = {
    "max_cycles": [
        ["py", -3],
        ["py", 0],
        ["py", 1.5],
        ["py", "10"],
        ["py", True],
        ["float", "nan"],
        ["float", "inf"],
    ],
    "render_mode": [["py", "human"], ["py", ""], ["py", "rgb"]],
    "scenario": [
        ["py", 3],
        ["py", "/dev/zero"],
        ["py", "."],
        ["py", "missing.toml"],
        ["bytes", "x"],
        ["py", ["x"]],
    ],
}
BAD_OPTIONS = [
    ["py", "x"],
    ["py", 3],
    ["py", {"instance": "x"}],
    ["py", {"instance": 3}],
    ["py", {"instance": {"targets": [[0, 0, 0]]}}],
    ["inst", "arms"],
    ["inst", "targets"],
    ["inst", "nan"],
    ["py", {"instances": "x"}],
    ["py", [1]],
    ["py", {"instance": None, "x": 1}],
]
ENVS = {"aec": 6, "parallel": 5, "gym": 6, "vector": 4, "torchrl": 2}


def t_api(b: Builder, env: str) -> dict:
    rng = b.rng
    scn_name = rng.choice(["cube10_2arm.toml", "cube10_3arm.toml", "cube10_1arm.toml"])
    spec: dict[str, Any] = {
        "env": env,
        "kwargs": {},
        "seed": ["py", rng.randrange(1000)],
        "options": None,
        "bad_action": None,
        "refuse": None,
        "bad_at": 0,
        "rng": f"{b.seed}:{b.index}",
    }
    spec["kwargs"]["scenario"] = ["py", b.file(scn_name, "s.toml", 1.0)]
    if b.baseline:
        b.notes.append(f"{env}: no mutation (the baseline)")
        return spec
    b.mutate_one(0.25)
    what = rng.choice(["action", "action", "action", "seed", "kwarg", "options", "order"])
    if env in ("vector", "torchrl") and what == "order":
        what = "action"
    if env == "torchrl" and what in ("options", "kwarg"):
        what = "seed"
    if what == "action":
        spec["bad_action"] = rng.choice(BAD_ACTIONS)
        spec["bad_at"] = rng.randrange(6)
        spec["refuse"] = "step"
    elif what == "seed":
        spec["seed"] = rng.choice(BAD_SEEDS)
        big = spec["seed"][0] == "big" or spec["seed"] == ["py", 2**64]
        spec["refuse"] = None if big else "reset"  # past 2**63: refused, or it must work
    elif what == "kwarg":
        key = rng.choice(sorted(BAD_KWARGS))
        if env == "vector" and key == "render_mode":
            key = "max_cycles"
        spec["kwargs"][key] = rng.choice(BAD_KWARGS[key])
        spec["refuse"] = "construct"
    elif what == "options":
        spec["options"] = rng.choice(BAD_OPTIONS)
        spec["refuse"] = None  # a well-formed instance may be taken; a bad one refused
    else:
        spec["order"] = rng.choice(["step", "observe"] if env == "aec" else ["step"])
        spec["refuse"] = "order"
    if b.notes and spec["refuse"] in ("step", "reset", "construct"):
        spec["refuse"] = None  # a mutated scenario may be refused first
    detail = {
        "action": spec["bad_action"],
        "seed": spec["seed"],
        "options": spec["options"],
        "kwarg": spec["kwargs"],
        "order": spec.get("order"),
    }[what]
    spec["bad"] = f"{what} {json.dumps(detail)[:100]}"
    b.notes.append(
        f"{env}: {spec['bad']}" + (f" at step {spec['bad_at']}" if what == "action" else "")
    )
    return spec


def pick_command(seed: int, index: int) -> str:
    """The command (or env) of case ``index``: the first cases go through all of them once,
    unmutated (the baselines, which must succeed), so any run of that many cases reaches every
    entry point and shows its template still fits; then by weight."""
    names = list(COMMANDS) + [f"api:{e}" for e in ENVS]
    if index < len(names):
        return names[index]
    weights = [COMMANDS[c][0] for c in COMMANDS] + list(ENVS.values())
    return random.Random(f"marl-harvest-fuzz-pick:{seed}:{index}").choices(names, weights)[0]


def make_case(seed: int, index: int, corpus: Corpus, root: Path) -> Case:
    """Case ``index`` of ``seed``: its files under ``root`` (emptied first) and what to run."""
    if root.exists():
        _rmtree(root)
    command = pick_command(seed, index)
    b = Builder(seed, index, corpus, root)
    b.baseline = index < len(COMMANDS) + len(ENVS)
    if command.startswith("api:"):
        spec = t_api(b, command[4:])
        return Case(
            seed,
            index,
            command,
            [],
            list(b.inputs),
            [],
            api=spec,
            notes=b.notes,
            timeout=30.0,
            baseline=b.baseline,
        )
    weight, timeout, template = COMMANDS[command]
    focus = b.rng.random()
    slots = template(b, 1.0)
    if b.baseline:
        b.notes.append("no mutation (the baseline)")
    elif not b.exclusive:  # (a template's own hostile variant is the case's one mutation)
        b.mutate_one(0.0 if focus < 0.35 else 0.9)  # mutate a file ...
        if focus < 0.45 or not b.mutated:  # ... and/or the command line
            slots = mutate_args(b, slots)
    if b.must_refuse == "an output that is an input" and not any(
        s.kind in ("out", "outdir") and s.value in b.inputs for s in slots
    ):  # the input it named was itself replaced: it is a plain output now
        b.must_refuse = None
    exit_ok = (0, 2)
    if command == "validate" or (command == "replay" and "--check" in _slots_argv(slots)):
        exit_ok = (0, 1, 2)
    forbid = None
    if command == "run" and any("name =" in n for n in b.notes):
        forbid = "trap_multi"
    post = None
    flags = {s.flag: s.value for s in slots if s.flag}
    relaxed = "relaxed" in (flags.get("--method") or "")  # a bound: it ignores the rules
    if command == "solve" and flags.get("--instances") and flags.get("--out") and not relaxed:
        post = ["validate", "--instances", flags["--instances"], "--plans", flags["--out"]]
    return Case(
        seed,
        index,
        command,
        [command, *_slots_argv(slots)],
        list(b.inputs),
        list(b.outputs),
        exit_ok,
        b.must_refuse,
        forbid,
        dict(b.env),
        timeout,
        notes=b.notes,
        post=post,
        baseline=b.baseline,
    )


def _rmtree(path: Path) -> None:
    def retry(func: Any, p: str, exc: Any) -> None:
        os.chmod(os.path.dirname(p), 0o700)
        func(p)

    shutil.rmtree(path, onerror=retry)


# --------------------------------------------------------------------------- env runner


def _decode(v: Any) -> Any:
    import numpy as np

    if v is None:
        return None
    tag = v[0]
    if tag == "py":
        return v[1]
    if tag == "float":
        return float(v[1])
    if tag == "np":
        return getattr(np, v[1])(v[2])
    if tag == "arr":
        return np.array(v[2], dtype=v[1])
    if tag == "bytes":
        return v[1].encode()
    if tag == "big":
        return 10 ** v[1]
    if tag == "far":
        return 10_000
    if tag == "obj":
        return object()
    if tag == "inst":
        from marl_harvest.problem import Instance, default_homes

        m, k = (9, 10) if v[1] == "arms" else (2, 10)
        targets = np.full((k if v[1] != "targets" else 3, 3), 0.5)
        if v[1] == "nan":
            targets[0, 0] = np.nan
        return {"instance": Instance(homes=default_homes(m), targets=targets)}
    raise ValueError(f"unknown tag {tag}")


def _masked(mask: Any) -> int | None:
    import numpy as np

    bad = np.flatnonzero(np.asarray(mask) == 0)
    return int(bad[0]) if len(bad) else None


def _legal(rng: random.Random, mask: Any) -> int:
    import numpy as np

    legal = np.flatnonzero(np.asarray(mask))
    return int(legal[rng.randrange(len(legal))])


def run_api(spec: dict) -> dict:
    """Run one env case; returns ``{"status": "ok" | "refused" | "accepted" | "changed", ...}``.
    Exceptions other than ValueError propagate (the worker reports them as tracebacks)."""
    rng = random.Random(spec["rng"])
    env_kind = spec["env"]
    kwargs = {k: _decode(v) for k, v in spec["kwargs"].items()}
    refuse = spec["refuse"]
    stage = "construct"
    try:
        env = _make_env(env_kind, kwargs)
        if refuse == "construct":
            return {"status": "accepted", "stage": stage}
        stage = "order"
        if spec.get("order"):
            if spec["order"] == "observe":
                env.observe("arm_0")
            elif env_kind == "aec":
                env.step(0)
            elif env_kind == "parallel":
                env.step({a: 0 for a in env.possible_agents})
            else:
                env.step(0)
            return {"status": "accepted", "stage": stage}
        stage = "reset"
        seed = _decode(spec["seed"])
        options = _decode(spec["options"])
        if env_kind in ("vector",) and options is not None and isinstance(options, dict):
            options = {"instances": list(options.values())}
        if env_kind == "torchrl":
            env.set_seed(seed)
            td = env.reset()
        else:
            out = env.reset(seed=seed, options=options)
        if refuse == "reset":
            return {"status": "accepted", "stage": stage}
        stage = "step"
        if env_kind == "aec":
            return _play_aec(env, spec, rng)
        if env_kind == "parallel":
            return _play_parallel(env, out[0], spec, rng)
        if env_kind == "gym":
            return _play_gym(env, out[0], spec, rng)
        if env_kind == "vector":
            return _play_vector(env, out[0], spec, rng)
        return _play_torchrl(env, td, spec, rng)
    except Exception as e:
        if not _refusal(e):
            raise
        msg = str(e)
        return {"status": "refused", "stage": stage, "type": type(e).__name__, "msg": msg}


def _refusal(e: Exception) -> bool:
    """A refusal: a ValueError (HarvestError), or Gymnasium's own step-before-reset error."""
    if isinstance(e, ValueError):
        return True
    import gymnasium

    return isinstance(e, gymnasium.error.ResetNeeded)


def _make_env(kind: str, kwargs: dict) -> Any:
    if kind == "aec":
        from marl_harvest import harvest_v0

        return harvest_v0.env(**kwargs)
    if kind == "parallel":
        from marl_harvest import harvest_v0

        return harvest_v0.parallel_env(**kwargs)
    if kind == "gym":
        import gymnasium

        import marl_harvest  # noqa: F401 (registers the env)

        return gymnasium.make("marl_harvest/Harvest-v0", **kwargs)
    if kind == "vector":
        from marl_harvest.envs.vector import HarvestVectorEnv

        kwargs.pop("render_mode", None)
        return HarvestVectorEnv(num_envs=2, **kwargs)
    from marl_harvest.envs.torchrl_env import HarvestTorchRLEnv

    kwargs.pop("render_mode", None)
    kwargs.pop("max_cycles", None)
    return HarvestTorchRLEnv(batch_size=2, check_actions=True, **kwargs)


def _bad(spec: dict, mask: Any) -> tuple[bool, Any]:
    """The case's bad action (None where no target is masked out at this step)."""
    v = spec["bad_action"]
    if v == ["masked"]:
        a = _masked(mask)
        return a is not None, a
    return True, _decode(v)


def _refused_step(do: Callable[[], Any], fingerprint: Callable[[], Any]) -> dict | None:
    """Call ``do`` (a bad step): None if it was refused and changed nothing."""
    before = fingerprint()
    try:
        do()
    except ValueError as e:
        if "\n" in str(e).strip() or not str(e).strip():
            return {"status": "bad_message", "msg": str(e)}
        after = fingerprint()
        if not _same(before, after):
            return {"status": "changed", "stage": "step"}
        return None
    return {"status": "accepted", "stage": "step"}


def _same(a: Any, b: Any) -> bool:
    import numpy as np

    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b, equal_nan=True)
    return a == b


def _play_aec(env: Any, spec: dict, rng: random.Random) -> dict:
    t = 0
    for agent in env.agent_iter(max_iter=10_000):
        obs, _, term, trunc, _ = env.last()
        if term or trunc:
            env.step(None)
            continue
        if spec["bad_action"] and t == spec["bad_at"]:
            ok, a = _bad(spec, obs["action_mask"])
            if ok:
                r = _refused_step(
                    lambda a=a: env.step(a),
                    lambda agent=agent: (env.agent_selection, env.observe(agent)),
                )
                if r:
                    return r
        env.step(_legal(rng, obs["action_mask"]))
        t += 1
    return {"status": "ok"}


def _play_parallel(env: Any, obs: dict, spec: dict, rng: random.Random) -> dict:
    t = 0
    while env.agents:
        acts = {a: _legal(rng, obs[a]["action_mask"]) for a in env.agents}
        if spec["bad_action"] and t == spec["bad_at"]:
            # the arm to act has a target or WAIT to choose; the others only WAIT
            movers = [a for a in env.agents if obs[a]["action_mask"][:-1].any()]
            actor = movers[0] if movers else env.agents[0]
            ok, a = _bad(spec, obs[actor]["action_mask"])
            if ok:
                form = rng.choice(["value", "value", "missing", "extra", "notdict"])
                bad = dict(acts, **{actor: a})
                if form == "missing":
                    bad = {k: v for k, v in acts.items() if k != actor}
                elif form == "extra":
                    bad = dict(acts, arm_99=0)
                elif form == "notdict":
                    bad = list(acts.values())
                r = _refused_step(lambda bad=bad: env.step(bad), lambda: env.state())
                if r:
                    r["form"] = form
                    return r
        obs = env.step(acts)[0]
        t += 1
    return {"status": "ok"}


def _play_gym(env: Any, obs: dict, spec: dict, rng: random.Random) -> dict:
    for t in range(10_000):
        if spec["bad_action"] and t == spec["bad_at"]:
            ok, a = _bad(spec, obs["action_mask"])
            if ok:
                r = _refused_step(
                    lambda a=a: env.step(a), lambda: env.unwrapped.action_masks().copy()
                )
                if r:
                    return r
        obs, _, term, trunc, _ = env.step(_legal(rng, obs["action_mask"]))
        if term or trunc:
            return {"status": "ok"}
    return {"status": "ok"}


def _play_vector(env: Any, obs: dict, spec: dict, rng: random.Random) -> dict:
    import numpy as np

    for t in range(200):
        masks = obs["action_mask"]
        acts = np.array([_legal(rng, m) if m.any() else 0 for m in masks], dtype=np.int64)
        if spec["bad_action"] and t == spec["bad_at"]:
            ok, a = _bad(spec, masks[0])
            if ok:
                forms = [np.array([a, acts[1]], dtype=object), a]
                if not isinstance(a, bool | np.bool_):  # numpy would make [True, 3] ints
                    forms.append([a, acts[1]])
                bad = rng.choice(forms)
                if isinstance(bad, list):
                    try:
                        bad = np.array(bad)
                    except (ValueError, TypeError):
                        bad = [a, acts[1]]
                r = _refused_step(lambda bad=bad: env.step(bad), lambda: env.action_masks().copy())
                if r:
                    return r
        obs = env.step(acts)[0]
    return {"status": "ok"}


def _play_torchrl(env: Any, td: Any, spec: dict, rng: random.Random) -> dict:
    import torch

    n = env.n_targets
    for t in range(100):
        mask = td["agents", "action_mask"]
        acts = torch.tensor([[_legal(rng, m.numpy()) for m in row] for row in mask])
        if spec["bad_action"] and t == spec["bad_at"]:
            bad = acts.clone()
            bad[0, 0] = rng.choice([-1, n + 1, 10**6, int(_masked(mask[0, 0].numpy()) or n + 2)])
            td_bad = td.clone()
            td_bad["agents", "action"] = bad
            r = _refused_step(
                lambda td_bad=td_bad: env.step(td_bad), lambda: env.sim.state().clone().numpy()
            )
            if r:
                return r
        td["agents", "action"] = acts
        td = env.step(td)["next"]
        if bool(td["done"].all()):
            return {"status": "ok"}
    return {"status": "ok"}


# --------------------------------------------------------------------------- the worker


def _where(tb: Any) -> str:
    frames = traceback.extract_tb(tb)
    ours = [f for f in frames if "/marl_harvest/" in f.filename] or frames
    f = ours[-1]
    path = f.filename.split("/marl_harvest/", 1)[-1]
    return (
        f"marl_harvest/{path}:{f.lineno} in {f.name}"
        if "/marl_harvest/" in f.filename
        else (f"{Path(f.filename).name}:{f.lineno} in {f.name}")
    )


def run_job(job: dict) -> dict:
    """Run one case in this process, in its working folder, with its stdout/stderr in files."""
    import numpy as np

    if job.get("selftest"):
        return _selftest(job["selftest"])
    out_path, err_path = Path(job["io"]) / "stdout", Path(job["io"]) / "stderr"
    saved_env = dict(os.environ)
    os.environ.update(job.get("env", {}))
    old = os.getcwd()
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    result: dict[str, Any] = {}
    t0 = time.perf_counter()
    with open(out_path, "wb") as fo, open(err_path, "wb") as fe:
        os.dup2(fo.fileno(), 1)
        os.dup2(fe.fileno(), 2)
        try:
            os.chdir(job["work"])
            np.random.seed(0)
            if job.get("api") is not None:
                result = run_api(job["api"])
                result.setdefault("code", 0)
            else:
                from marl_harvest.cli import main

                result["code"] = _main(main, job["argv"])
                if result["code"] == 0 and job.get("post"):
                    sys.stderr.flush()
                    os.write(2, b"\n--- post: " + " ".join(job["post"]).encode() + b"\n")
                    result["post_code"] = _main(main, job["post"])
        except BaseException as e:  # noqa: BLE001 (every escape is the finding)
            result = {
                "code": None,
                "exc": type(e).__name__,
                "where": _where(e.__traceback__),
                "msg": (str(e).strip().splitlines() or [""])[0][:300],
                "tb": traceback.format_exc()[-4000:],
            }
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            os.chdir(old)
            os.environ.clear()
            os.environ.update(saved_env)
            _reset_globals()
    result["wall"] = time.perf_counter() - t0
    result["peak_mb"] = _peak_mb()
    return result


def _peak_mb() -> int:
    """This process's peak resident memory so far (MiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024


def _main(main: Callable, argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)


def _selftest(what: str) -> dict:
    """Jobs that misbehave on purpose, so the tests can see the worker's guards work."""
    if what == "hang":
        time.sleep(3600)
    if what == "crash":
        os.kill(os.getpid(), signal.SIGKILL)
    if what == "memory":
        try:
            bytearray(MEMORY_LIMIT)
        except MemoryError:
            return {"code": None, "exc": "MemoryError", "where": "selftest", "msg": ""}
    return {"code": 0, "wall": 0.0}


def _reset_globals() -> None:
    if "matplotlib.pyplot" in sys.modules:
        sys.modules["matplotlib.pyplot"].close("all")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def worker_main(fd: int, light: bool = False) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))
    resource.setrlimit(resource.RLIMIT_FSIZE, (FILE_LIMIT, FILE_LIMIT))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a too-big write fails with EFBIG instead
    import marl_harvest

    if not light:  # imported once, before the clock of any case starts
        import marl_harvest.cli  # noqa: F401

        with contextlib.suppress(ImportError):  # the slowest import (seconds), for api:torchrl
            import marl_harvest.envs.torchrl_env  # noqa: F401

    reply = os.fdopen(fd, "w")
    reply.write(json.dumps({"ready": marl_harvest.__file__}) + "\n")
    reply.flush()
    for line in sys.stdin:
        result = run_job(json.loads(line))
        reply.write(json.dumps(result, default=str) + "\n")
        reply.flush()


class Worker:
    """A ``python tests/fuzzing.py --worker`` process: runs jobs, killed and restarted on a
    hang or a crash."""

    def __init__(self, light: bool = False) -> None:
        self.light = light  # do not import the CLI up front (the worker's own tests)
        self.proc: subprocess.Popen | None = None
        self.package = str(Path(__import__("marl_harvest").__file__).resolve().parents[1])
        self.imported: str | None = None
        self.starts = 0

    def start(self) -> None:
        r, w = os.pipe()
        env = {
            k: v
            for k, v in os.environ.items()
            if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
        }
        env |= {
            "PYTHONPATH": os.pathsep.join([self.package, str(TESTS)]),
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "MPLBACKEND": "Agg",
            "PYTHONHASHSEED": "0",
            "MALLOC_ARENA_MAX": "2",
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-u", __file__, "--worker", str(w)]
            + (["--light"] if self.light else []),
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            pass_fds=(w,),
            env=env,
            start_new_session=True,
            text=True,
        )
        os.close(w)
        self.reply = os.fdopen(r, "r")
        self.starts += 1
        ready = self._read(300)
        if ready is None or "ready" not in ready:
            raise RuntimeError(f"the fuzz worker did not start: {ready}")
        self.imported = ready["ready"]

    def _read(self, timeout: float) -> dict | None:
        ready, _, _ = select.select([self.reply], [], [], timeout)
        if not ready:
            return None
        line = self.reply.readline()
        return json.loads(line) if line else {"died": True}

    def run(self, job: dict, timeout: float) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self.start()
        assert self.proc is not None and self.proc.stdin is not None
        try:
            self.proc.stdin.write(json.dumps(job) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            self.stop()
            return {"code": None, "died": True, "signal": None}
        result = self._read(timeout)
        if result is None:
            self.stop()
            return {"code": None, "hang": timeout}
        if result.get("died"):
            rc = self.proc.wait()
            self.stop()
            return {"code": None, "died": True, "signal": -rc if rc < 0 else None, "rc": rc}
        return result

    def stop(self) -> None:
        if self.proc is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
            with contextlib.suppress(Exception):
                self.reply.close()
            if self.proc.stdin:
                with contextlib.suppress(Exception):
                    self.proc.stdin.close()
            self.proc = None


# --------------------------------------------------------------------------- the checks


def snapshot(root: Path) -> dict[str, tuple]:
    """Every entry under ``root``, not following links: (type, content hash or link, inode)."""
    out: dict[str, tuple] = {}
    stack = [root]
    while stack:
        d = stack.pop()
        try:
            entries = list(os.scandir(d))
        except OSError:
            continue
        for e in entries:
            rel = os.path.relpath(e.path, root)
            st = e.stat(follow_symlinks=False)
            if e.is_symlink():
                out[rel] = ("link", os.readlink(e.path), st.st_ino)
            elif e.is_dir(follow_symlinks=False):
                out[rel] = ("dir", "", st.st_ino)
                stack.append(Path(e.path))
            elif e.is_file(follow_symlinks=False):
                h = hashlib.sha256()
                with open(e.path, "rb") as f:
                    for chunk in iter(lambda f=f: f.read(1 << 20), b""):
                        h.update(chunk)
                out[rel] = ("file", h.hexdigest(), st.st_ino)
            else:
                out[rel] = ("other", "", st.st_ino)
    return out


def _under(path: str, folders: list[str]) -> bool:
    return any(path == f or path.startswith(f.rstrip("/") + "/") or f == "." for f in folders)


def _error_lines(err: str) -> list[str]:
    """stderr's lines, without progress bars (tqdm redraws with carriage returns)."""
    lines = []
    for line in err.replace("\r", "\n").splitlines():
        if line.strip() and not re.search(r"\d+%\|", line):
            lines.append(line)
    return lines


def check(case: Case, result: dict, before: dict, after: dict, out: str, err: str) -> list[str]:
    """What the case did wrong; each item a short sentence starting with the kind of failure."""
    bad: list[str] = []
    cmd = case.command
    if result.get("hang"):
        return [f"hang: {cmd} ran past {result['hang']:.0f} s"]
    if result.get("died"):
        return [
            f"crash: {cmd} killed the worker (signal {result.get('signal')}, rc {result.get('rc')})"
        ]
    if "exc" in result:
        bad.append(f"traceback: {cmd}: {result['exc']} at {result['where']}: {result['msg'][:160]}")
    elif case.api is not None:
        bad += _check_api(case, result)
    else:
        code = result["code"]
        if code not in case.exit_ok:
            bad.append(f"exit code: {cmd} exited {code}")
        err, _, post_err = err.partition("\n--- post: ")
        post_code = result.get("post_code")
        if post_code == 1:
            bad.append(f"invalid plan written: {cmd}: validate says the plans it wrote are invalid")
        elif post_code not in (None, 0):
            bad.append(
                f"inputs disagree: {cmd}: validate refuses what {cmd} took (exit "
                f"{post_code}: {(_error_lines(post_err) or [''])[-1][:120]})"
            )
        lines = _error_lines(err)
        if code == 2 and not (1 <= len(lines) <= 3 and "error" in lines[-1]):
            bad.append(
                f"error lines: {cmd}: exit 2 with {len(lines)} stderr lines"
                + (f": {lines[-1][:120]}" if lines else "")
            )
        if case.must_refuse and code != 2:
            bad.append(f"accepted: {cmd} took {case.must_refuse} (exit {code})")
        if case.forbid_stdout and case.forbid_stdout in out:
            bad.append(f"lookup escaped: {cmd} used {case.forbid_stdout} outside its folder")
    if (
        case.baseline
        and not bad
        and (result.get("code") != 0 or result.get("status", "ok") != "ok")
    ):
        last = (_error_lines(err) or [""])[-1][:160]
        bad.append(
            f"baseline failed: {cmd}: the unmutated case exited {result.get('code')} "
            f"({result.get('status') or last})"
        )
    if "Traceback" in err:
        bad.append(f"traceback in stderr: {cmd}: {_error_lines(err)[-1][:160]}")
    bad += _check_files(case, result, before, after)
    return bad


def _api_what(spec: dict) -> str:
    """What kind of bad input an env case gave: "an action 1.9", "kwarg max_cycles", ..."""
    if spec.get("order"):
        return f"{spec['order']}() before reset()"
    if spec.get("bad_action"):
        v = spec["bad_action"]
        kind = {
            "py": lambda: type(v[1]).__name__,
            "np": lambda: f"numpy {v[1]}",
            "arr": lambda: "an array",
            "big": lambda: "a huge int",
            "far": lambda: "an int out of range",
            "masked": lambda: "a masked-out target",
            "obj": lambda: "an object",
            "float": lambda: "a float",
        }[v[0]]()
        return f"a bad action: {kind}"
    if spec["refuse"] == "reset":
        return "a bad seed"
    if spec["refuse"] == "construct":
        keys = [k for k in spec["kwargs"] if k != "scenario" or len(spec["kwargs"]) == 1]
        return f"a bad argument {keys[0] if keys else '?'}"
    return "a bad input"


def _check_api(case: Case, result: dict) -> list[str]:
    spec = case.api or {}
    env = case.command
    status = result.get("status")
    if status == "accepted":
        return [f"accepted: {env}: {_api_what(spec)} ({spec.get('bad', '?')})"]
    if status == "changed":
        return [f"state changed: {env}: a refused step changed the episode"]
    if status == "bad_message":
        return [f"error lines: {env}: refusal message not one line: {result.get('msg', '')[:80]!r}"]
    if status == "refused":
        msg = result.get("msg", "")
        if "\n" in msg.strip() or not msg.strip():
            return [f"error lines: {env}: refusal message not one line: {msg[:80]!r}"]
    return []


def _check_files(case: Case, result: dict, before: dict, after: dict) -> list[str]:
    bad = []
    outputs = [os.path.normpath(os.path.join("work", o)) for o in case.outputs]
    inputs = {os.path.normpath(os.path.join("work", i)) for i in case.inputs}
    changed = sorted(
        k
        for k in before.keys() | after.keys()
        if before.get(k, (None,))[:2] != after.get(k, (None,))[:2]
    )
    changed = [c for c in changed if not c.startswith("io/") and c != "io"]
    wrote = []
    for c in changed:
        if c.startswith("outside/") or c.startswith("escape/"):
            bad.append(f"wrote through a symlink or outside: {case.command}: {c}")
        elif c in inputs:
            bad.append(f"input modified: {case.command}: {c.removeprefix('work/')}")
        elif before.get(c, ("",))[0] == "link":
            bad.append(f"symlink replaced: {case.command}: {c.removeprefix('work/')}")
        elif after.get(c, ("",))[0] == "dir" and any(o.startswith(c + "/") for o in outputs):
            continue  # a folder made on the way to an output
        elif not _under(c, outputs):
            bad.append(f"wrote outside its outputs: {case.command}: {c.removeprefix('work/')}")
        else:
            wrote.append(c)
    for c in sorted(inputs):
        if c in before and c in after and before[c] != after[c] and before[c][:2] == after[c][:2]:
            bad.append(f"input modified: {case.command}: {c.removeprefix('work/')} (replaced)")
    in_inodes = {before[i][2] for i in inputs if i in before and before[i][0] == "file"}
    for c in wrote:
        if after.get(c, ("",))[0] == "file" and after[c][2] in in_inodes:
            bad.append(f"output is an input: {case.command}: {c.removeprefix('work/')}")
    if result.get("code") == 2 and wrote and case.api is None:
        news = [c for c in wrote if after.get(c, ("",))[0] == "file"]
        if news:
            bad.append(
                f"half-written on error: {case.command}: exit 2 left "
                f"{news[0].removeprefix('work/')}"
                + (f" (+{len(news) - 1})" if len(news) > 1 else "")
            )
    return bad


def signature(problem: str) -> str:
    """The root-cause key of a problem line: its kind, command and location, not its details."""
    kind, _, rest = problem.partition(": ")
    cmd, _, detail = rest.partition(": ")
    if kind in ("traceback",):
        exc_where = re.sub(r":\d+ in ", " in ", detail.split(": ")[0])
        return f"{kind}: {cmd}: {exc_where}"
    if kind == "accepted" and cmd.startswith("api:"):
        return f"{kind}: {cmd}: {detail.split(' (')[0]}"
    if kind == "accepted":
        cmd, _, took = rest.partition(" took ")
        took = re.sub(r" [(]exit .*", "", took)
        took = re.sub(r"with weights [^:]*: (\w+).*", r"with weights: \1", took)
        took = re.sub(r"with (config \w+|update|observation_layout|no) .*", r"with \1 ...", took)
        return f"{kind}: {cmd}: {took}"
    if kind in ("wrote outside its outputs", "input modified"):
        return f"{kind}: {cmd}: {re.sub(r'[0-9]+', 'N', detail)[:80]}"
    return f"{kind}: {cmd}"


# --------------------------------------------------------------------------- a fuzz run


@dataclasses.dataclass
class Outcome:
    case: Case
    result: dict
    problems: list[str]
    stderr: str


def fuzz(
    seed: int,
    cases: list[int],
    corpus: Corpus,
    root: Path,
    worker: Worker,
    timeout_scale: float = 1.0,
    log: Callable[[str], None] | None = None,
) -> list[Outcome]:
    """Run the cases; ``root`` holds each case's folder in turn."""
    ESCAPE.mkdir(exist_ok=True)
    _place_trap()
    outcomes = []
    for i in cases:
        case_root = root / "case"
        case = make_case(seed, i, corpus, case_root)
        (case_root / "io").mkdir()
        before = snapshot(root / "case") | _escape_snapshot()
        job = {
            "argv": case.argv,
            "work": str(case_root / "work"),
            "io": str(case_root / "io"),
            "env": case.env,
            "api": case.api,
            "post": case.post,
        }
        result = worker.run(job, case.timeout * timeout_scale)
        after = snapshot(root / "case") | _escape_snapshot()
        out = _read(case_root / "io" / "stdout")
        err = _read(case_root / "io" / "stderr")
        problems = check(case, result, before, after, out, err)
        outcomes.append(Outcome(case, result, problems, err[-2000:]))
        if log:
            wall, code = result.get("wall", 0), result.get("code")
            verdict = "FAIL " + problems[0] if problems else "ok"
            log(f"{i:5d} {case.command:16s} {code!s:5s} {wall:6.2f}s {verdict}")
    return outcomes


def _read(path: Path) -> str:
    try:
        return path.read_bytes()[-200_000:].decode(errors="replace")
    except OSError:
        return ""


def _place_trap() -> None:
    """A policy where a scenario named ``ESCAPE/trap`` would have ``run`` look one up."""
    trap = ESCAPE / "trap_multi.pt"
    if not trap.exists():
        _tiny_policy(trap)


def _escape_snapshot() -> dict:
    snap = snapshot(ESCAPE)
    return {f"escape/{k}": v for k, v in snap.items() if not k.startswith("trap_multi.pt")}


def summarise(outcomes: list[Outcome]) -> str:
    """Cases per command, and the failures grouped by root cause with a reproducer each."""
    per: dict[str, list[int]] = {}
    groups: dict[str, list[Outcome]] = {}
    for o in outcomes:
        n = per.setdefault(o.case.command, [0, 0, 0])
        n[0] += 1
        n[1] += bool(o.problems)
        n[2] += o.result.get("code") == 2 or o.result.get("status") == "refused"
        for p in dict.fromkeys(signature(p) for p in o.problems):
            groups.setdefault(p, []).append(o)
    failed = sum(bool(o.problems) for o in outcomes)
    lines = [f"{len(outcomes)} cases, {failed} failed"]
    lines.append(
        "  "
        + ", ".join(f"{c} {n[0]} ({n[1]} failed, {n[2]} refused)" for c, n in sorted(per.items()))
    )
    for sig, os_ in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        o = os_[0]
        first = next(p for p in o.problems if signature(p) == sig)
        lines.append(f"- [{len(os_)}] {sig}")
        lines.append(f"    e.g. {o.case.id}: {first[:200]}")
        lines.append(f"    mutation: {'; '.join(o.case.notes)[:240]}")
        where = "" if o.case.api else f"  |  in its folder: {o.case.shell()[:300]}"
        lines.append(f"    repro: {o.case.repro()}{where}")
        if len(os_) > 1:
            lines.append(f"    cases: {', '.join(str(x.case.index) for x in os_[:20])}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the reproducer


def _repro(seed: int, index: int, where: Path) -> int:
    corpus = build_corpus(where / "corpus")
    case = make_case(seed, index, corpus, where / "case")
    print(f"{case.id}: {case.command}; mutation: {'; '.join(case.notes)}")
    print(
        f"inputs {case.inputs}, outputs {case.outputs}, exit ok {case.exit_ok}, "
        f"must refuse: {case.must_refuse}"
    )
    if case.api:
        print(f"env case: {json.dumps(case.api)[:600]}")
    else:
        print(f"cd {where / 'case' / 'work'} && {case.shell()}")
    (where / "case" / "io").mkdir()
    before = snapshot(where / "case")
    job = {
        "argv": case.argv,
        "work": str(where / "case" / "work"),
        "io": str(where / "case" / "io"),
        "env": case.env,
        "api": case.api,
        "post": case.post,
    }
    result = run_job(job)
    after = snapshot(where / "case")
    out, err = _read(where / "case" / "io" / "stdout"), _read(where / "case" / "io" / "stderr")
    print("--- stdout (end)\n" + out[-1500:] + "\n--- stderr (end)\n" + err[-3000:])
    if "tb" in result:
        print("--- traceback\n" + result["tb"])
    problems = check(case, result, before, after, out, err)
    print("--- result", {k: v for k, v in result.items() if k != "tb"})
    print("--- problems:\n" + ("\n".join(problems) or "none"))
    return 1 if problems else 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "--worker":
        worker_main(int(sys.argv[2]), light="--light" in sys.argv)
        sys.exit(0)
    sys.path.insert(0, str(TESTS.parent))  # the package next to these tests, as pytest does
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(description="rebuild and run one fuzz case")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--case", type=int, required=True)
    ap.add_argument("--dir", help="where to build it (default: a new temp folder, kept)")
    a = ap.parse_args()
    base = Path(a.dir) if a.dir else Path(tempfile.mkdtemp(prefix="fuzzcase_"))
    ESCAPE.mkdir(exist_ok=True)
    _place_trap()
    sys.exit(_repro(a.seed, a.case, base))
