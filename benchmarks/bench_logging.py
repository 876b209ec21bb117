"""Cost of an MCAP episode log (issue #6): file size and write time against the episode's compute.

    python benchmarks/bench_logging.py [--repeats 7] [--compare] [--wire [--wire-ref REF]]

Three episodes of ``scenarios/tree_2arm.toml`` (30 apples, 2 arms), seed 0:

* ``nearest_neighbour``, analytic: compute = solving + simulating (``follow_plans`` on a numpy
  HarvestSim, which yields the decision log with its waits); write = ``record_episode``;
* the policy ``policies/cube20_2arm_multi.pt+s32+aug``, analytic: compute = its planning (32
  samples x 8 augmentations) + simulating; write = ``record_episode``;
* ``nearest_neighbour`` in PyBullet (closed loop, ``play_in_physics``): compute = planning +
  physics; write = ``record_physics_episode`` of the finished episode.

Medians of ``--repeats`` warm runs (after one untimed warm-up), single thread, both as wall
time and as CPU time of this process (``time.process_time``: on a machine shared with other
work, the wall time of a few milliseconds mostly measures the others).

``--compare`` also writes one synthetic stream shaped like that episode (30 Hz /tf with each
arm's frames as the recorder names them, ``topics.FRAMES`` under ``arm_k/`` with their URDF
parents: 16 transforms a message, 2 JSON status topics, 61 full scene updates, 150 log lines
over 25 s) with the two
candidate libraries, each building its own message objects: ``foxglove-sdk`` and ``mcap`` +
``mcap-protobuf-support`` + ``foxglove-schemas-protobuf`` (skipped if not installed), and the
recorder itself: flushing each simulated second (the default, for a live recording) against
chunks cut by size only (how a finished PyBullet episode is written), at two chunk sizes.

``--wire`` (issue 26: is a hand-written protobuf encoder worth keeping?) times the recorder of
this tree, which builds every message from the Foxglove SDK's classes and encodes it with their
``encode()``, against the recorder of ``--wire-ref`` (default ``463b462``, the last commit with
``logging/wire.py``, which encoded the hot messages by hand), exported with ``git archive`` into
a temporary folder. Each side runs in its own process (``--wire-worker``: the same episodes,
each written ``--repeats`` times after a warm-up), the two alternating for ``--rounds`` rounds;
the figures are medians over the rounds, and the difference is the median of the rounds' paired
differences. The episodes: tree_2arm seed 0 with nearest neighbour (analytic, and in PyBullet)
and the main job's (the shipped policy's plan, best of 32 samples x 8 images, followed in
PyBullet). The last two lines time the user's commands end to end (``marl-harvest run`` and
``marl-harvest simulate --log``, this tree, in a temporary folder), to put the difference in
proportion, and every pair of files is compared message by message (topic, times, bytes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from marl_harvest.logging import record_episode, record_physics_episode
from marl_harvest.logging import topics as tp
from marl_harvest.logging.recorder import CHUNK_SIZE, FLUSH_EVERY_S, Recorder
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import HarvestSim, follow_plans
from marl_harvest.solvers import get_solver

ROOT = Path(__file__).resolve().parents[1]
TREE = ROOT / "scenarios" / "tree_2arm.toml"
POLICY = f"policy:{ROOT / 'policies' / 'cube20_2arm_multi.pt'}+s32+aug"  # from any folder


def _status(t: float, i: int) -> bytes:
    """The synthetic /arm_k/status payload both writers log."""
    d = {"clock": t, "state": "moving", "target": 3, "zone_lo": 0.2, "zone_hi": 0.4, "picks": i}
    return json.dumps(d).encode()


@dataclass
class Row:
    """One episode's medians: compute and write, wall and CPU (s), and the file."""

    name: str
    compute_wall: float
    compute_cpu: float
    write_wall: float
    write_cpu: float
    makespan: float
    size_kib: float


class _Clock:
    """Wall and process CPU time since the last ``lap``."""

    def __init__(self) -> None:
        self.w, self.c = time.perf_counter(), time.process_time()

    def lap(self) -> tuple[float, float]:
        w, c = time.perf_counter(), time.process_time()
        out = (w - self.w, c - self.c)
        self.w, self.c = w, c
        return out


def _median_row(
    name: str, runs: list[tuple[float, float, float, float]], ms: float, path: Path
) -> Row:
    cw, cc, ww, wc = (statistics.median(c) for c in zip(*runs, strict=True))
    return Row(name, cw, cc, ww, wc, ms, path.stat().st_size / 1024)


def bench_analytic(method: str, repeats: int, folder: Path) -> Row:
    inst = load_scenario(TREE).generate(1, 0)[0]
    solver = get_solver(method)
    runs = []
    path = folder / "analytic.mcap"
    for i in range(repeats + 1):
        clock = _Clock()
        plan = solver.solve([inst], seed=0)[0]
        sim = HarvestSim.from_instances([inst], backend="numpy")
        follow_plans(sim, [plan])
        decisions = sim.decisions(0)
        compute = clock.lap()
        record_episode(
            path,
            inst,
            decisions,
            method=method,
            seed=0,
            scenario="tree_2arm",
            plan=plan,
            makespan=plan.makespan,
        )
        write = clock.lap()
        if i:  # the first run warms caches (torch kernels, imports)
            runs.append((*compute, *write))
    return _median_row(f"{method.rpartition('/')[2]}, analytic", runs, plan.makespan, path)


def bench_physics(repeats: int, folder: Path) -> Row:
    from marl_harvest.backends.control import play_in_physics

    scenario = load_scenario(TREE)
    inst = scenario.generate(1, 0)[0]
    solver = get_solver("nearest_neighbour")
    runs = []
    path = folder / "pybullet.mcap"
    for i in range(repeats + 1):
        clock = _Clock()
        plan = solver.solve([inst], seed=0)[0]
        ep = play_in_physics(scenario, inst, "nearest_neighbour", 0, plan=plan)
        compute = clock.lap()
        try:
            record_physics_episode(path, ep, method="nearest_neighbour", seed=0)
            write = clock.lap()
            makespan = float(ep.sim.makespan[0])
        finally:
            ep.close()
        if i:
            runs.append((*compute, *write))
    return _median_row("nearest_neighbour, PyBullet", runs, makespan, path)


# --------------------------------------------------------------------------- --compare

T, HZ, M, N = 25.0, 30, 2, 30
#: (parent, child) of every frame of every arm, as the recorder's /tf has them.
FRAMES = [
    (p if p == tp.WORLD else tp.frame(k, p), tp.frame(k, f))
    for k in range(M)
    for f, p in tp.FRAME_PARENTS.items()
]
assert [f for f in tp.FRAME_PARENTS] == list(tp.FRAMES)


def _stream() -> list[tuple[float, str, int]]:
    ev = [(i / HZ, "tick", i) for i in range(int(T * HZ) + 1)]
    ev += [(k * T / 61, "scene", k) for k in range(61)]
    ev += [(k * T / 150, "log", k) for k in range(150)]
    return sorted(ev, key=lambda e: e[0])


def write_sdk(path: str, apples: np.ndarray, skel: np.ndarray) -> None:
    import foxglove
    import foxglove.channels as fc
    import foxglove.messages as fm
    from foxglove.mcap import MCAPWriteOptions

    ctx = foxglove.Context()
    w = foxglove.open_mcap(
        path,
        context=ctx,
        allow_overwrite=True,
        writer_options=MCAPWriteOptions(compression_threads=0),
    )
    tf = fc.FrameTransformsChannel("/tf", context=ctx)
    sc = fc.SceneUpdateChannel("/scene", context=ctx)
    lg = fc.LogChannel("/events", context=ctx)
    schema = foxglove.Schema(name="S", encoding="jsonschema", data=b'{"type":"object"}')
    st = [
        foxglove.Channel(f"/arm_{k}/status", schema=schema, message_encoding="json", context=ctx)
        for k in range(M)
    ]
    V, Q, P, C = fm.Vector3, fm.Quaternion, fm.Pose, fm.Color
    for t, kind, i in _stream():
        ns = round(t * 1e9)
        ts = fm.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)
        if kind == "tick":
            trs = [
                fm.FrameTransform(
                    timestamp=ts,
                    parent_frame_id=parent,
                    child_frame_id=child,
                    translation=V(x=math.sin(t + i), y=0.1, z=math.cos(t + i)),
                    rotation=Q(z=math.sin(t / 2), w=math.cos(t / 2)),
                )
                for i, (parent, child) in enumerate(FRAMES)
            ]
            tf.log(fm.FrameTransforms(transforms=trs), log_time=ns)
            for k in range(M):
                st[k].log(_status(t, i), log_time=ns)
        elif kind == "scene":
            sph = [
                fm.SceneEntity(
                    timestamp=ts,
                    frame_id="world",
                    id=f"apple_{j}",
                    spheres=[
                        fm.SpherePrimitive(
                            pose=P(position=V(x=a[0], y=a[1], z=a[2]), orientation=Q(w=1)),
                            size=V(x=0.07, y=0.07, z=0.07),
                            color=C(r=1, a=1),
                        )
                    ],
                )
                for j, a in enumerate(apples)
            ]
            tree = fm.SceneEntity(
                timestamp=ts,
                frame_id="world",
                id="tree",
                lines=[
                    fm.LinePrimitive(
                        type=fm.LinePrimitiveLineType.LineList,
                        thickness=0.02,
                        color=C(r=0.5, g=0.3, b=0.1, a=1),
                        points=[fm.Point3(x=p[0], y=p[1], z=p[2]) for s in skel for p in s],
                    )
                ],
            )
            sc.log(fm.SceneUpdate(entities=[*sph, tree]), log_time=ns)
        else:
            lg.log(
                fm.Log(
                    timestamp=ts,
                    level=fm.LogLevel.Info,
                    name="arm_0",
                    message=f"pick_start target={i} t={t!r}",
                ),
                log_time=ns,
            )
    w.close()


def write_mcap_python(path: str, apples: np.ndarray, skel: np.ndarray) -> None:
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap_protobuf.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        raw = w._writer  # JSON channels go through the plain mcap writer underneath
        sid = raw.register_schema("S", "jsonschema", b'{"type":"object"}')
        cids = [raw.register_channel(f"/arm_{k}/status", "json", sid) for k in range(M)]
        for t, kind, i in _stream():
            ns = round(t * 1e9)
            if kind == "tick":
                m = FrameTransforms()
                for j, (parent, child) in enumerate(FRAMES):
                    x = m.transforms.add(parent_frame_id=parent, child_frame_id=child)
                    x.timestamp.FromNanoseconds(ns)
                    x.translation.x, x.translation.y = math.sin(t + j), 0.1
                    x.translation.z = math.cos(t + j)
                    x.rotation.z, x.rotation.w = math.sin(t / 2), math.cos(t / 2)
                w.write_message("/tf", m, log_time=ns, publish_time=ns)
                for k in range(M):
                    raw.add_message(cids[k], ns, _status(t, i), ns)
            elif kind == "scene":
                u = SceneUpdate()
                for j, a in enumerate(apples):
                    e = u.entities.add(frame_id="world", id=f"apple_{j}")
                    e.timestamp.FromNanoseconds(ns)
                    s = e.spheres.add()
                    s.pose.position.x, s.pose.position.y, s.pose.position.z = a
                    s.pose.orientation.w = 1
                    s.size.x = s.size.y = s.size.z = 0.07
                    s.color.r, s.color.a = 1, 1
                e = u.entities.add(frame_id="world", id="tree")
                e.timestamp.FromNanoseconds(ns)
                ln = e.lines.add(type=LinePrimitive.LINE_LIST, thickness=0.02)
                ln.color.r, ln.color.g, ln.color.b, ln.color.a = 0.5, 0.3, 0.1, 1
                ln.points.extend([Point3(x=p[0], y=p[1], z=p[2]) for s in skel for p in s])
                w.write_message("/scene", u, log_time=ns, publish_time=ns)
            else:
                lg = Log(level=Log.INFO, message=f"pick_start target={i} t={t!r}", name="arm_0")
                lg.timestamp.FromNanoseconds(ns)
                w.write_message("/events", lg, log_time=ns, publish_time=ns)
        w.finish()


def _time(fn: Callable[[], None], repeats: int) -> float:
    fn()  # warm-up (imports)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def compare(repeats: int, folder: Path) -> list[tuple[str, float, float]]:
    rng = np.random.default_rng(0)
    apples, skel = rng.uniform(0, 1, (N, 3)), rng.uniform(0, 1, (40, 2, 3))
    writers: list[tuple[str, Callable[[str, np.ndarray, np.ndarray], None]]] = [
        ("foxglove-sdk", write_sdk)
    ]
    try:
        import mcap_protobuf  # noqa: F401

        writers.append(("mcap + mcap-protobuf-support", write_mcap_python))
    except ImportError:
        print("(mcap-protobuf-support not installed: its row is skipped)")
    rows = []
    for name, fn in writers:
        path = str(folder / f"{name.split()[0]}.mcap")
        dt = _time(lambda fn=fn, path=path: fn(path, apples, skel), repeats)
        rows.append((name, 1e3 * dt, os.path.getsize(path) / 1024))
    # The recorder itself (the tree episode): flushing each simulated second (a live recording,
    # the default) against chunks cut by size only (a finished episode, as the PyBullet
    # driver writes it), at two chunk sizes: the size cost of crash safety.
    inst = load_scenario(ROOT / "scenarios" / "tree_2arm.toml").generate(1, 0)[0]
    plan = get_solver("nearest_neighbour").solve([inst], seed=0)[0]
    sim = HarvestSim.from_instances([inst], backend="numpy")
    follow_plans(sim, [plan])
    variants = (
        ("recorder, flush each sim second", CHUNK_SIZE, FLUSH_EVERY_S),
        (f"recorder, {CHUNK_SIZE // 1024} KiB chunks, no flush", CHUNK_SIZE, math.inf),
        ("recorder, 64 KiB chunks, no flush", 64 * 1024, math.inf),
    )
    for i, (name, chunk, every) in enumerate(variants):
        path = folder / f"recorder{i}.mcap"

        def run(path: Path = path, chunk: int = chunk, every: float = every) -> None:
            with Recorder(path, inst, chunk_size=chunk, flush_every_s=every) as rec:
                for d in sim.decisions(0):
                    rec.decide(*d)
                rec.finish()

        dt = _time(run, repeats)
        rows.append((name, 1e3 * dt, path.stat().st_size / 1024))
    return rows


# --------------------------------------------------------------------------- --wire

MAIN_JOB = f"policy:{ROOT / 'policies' / 'tree_2arm_multi.pt'}+s32+aug"  # ``marl-harvest run``'s


def wire_worker(repeats: int, out: Path) -> None:
    """Write the ``--wire`` episodes ``repeats`` times each with whichever ``marl_harvest`` is
    imported; print the median write times (wall, CPU; s) as one JSON line."""
    import marl_harvest
    from marl_harvest.backends.control import play_in_physics

    scenario = load_scenario(TREE)
    inst = scenario.generate(1, 0)[0]
    nn = get_solver("nearest_neighbour").solve([inst], seed=0)[0]
    sim = HarvestSim.from_instances([inst], backend="numpy")
    follow_plans(sim, [nn])
    decisions = sim.decisions(0)
    main_plan = get_solver(MAIN_JOB).solve([inst], seed=0)[0]
    episodes = {
        "nearest_neighbour, analytic": None,
        "nearest_neighbour, PyBullet": play_in_physics(scenario, inst, "nearest_neighbour", 0,
                                                       plan=nn),
        "main job (policy plan), PyBullet": play_in_physics(scenario, inst, MAIN_JOB, 0,
                                                            plan=main_plan),
    }  # fmt: skip
    result: dict[str, Any] = {"package": marl_harvest.__file__}
    for i, (name, ep) in enumerate(episodes.items()):
        path = out / f"episode{i}.mcap"
        runs = []
        for r in range(repeats + 1):
            clock = _Clock()
            if ep is None:
                record_episode(path, inst, decisions, method="nearest_neighbour", seed=0,
                               scenario="tree_2arm", plan=nn, makespan=nn.makespan)  # fmt: skip
            else:
                record_physics_episode(path, ep, method="m", seed=0)
            if r:  # the first run warms up
                runs.append(clock.lap())
        result[name] = [statistics.median(c) for c in zip(*runs, strict=True)]
        if ep is not None:
            ep.close()
    print(json.dumps(result))


def _messages(path: Path) -> list[tuple[str, int, int, bytes]]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [
            (c.topic, m.log_time, m.publish_time, m.data)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def _time_command(argv: list[str], cwd: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=cwd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def wire(repeats: int, rounds: int, ref: str, folder: Path) -> None:
    old = folder / "ref"
    old.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(ROOT), "archive", ref, "marl_harvest"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
    if not (old / "marl_harvest" / "logging" / "wire.py").is_file():
        raise SystemExit(f"--wire-ref {ref}: that commit has no marl_harvest/logging/wire.py")
    sides = {"wire.py": str(old), "SDK": ""}  # PYTHONPATH: the exported tree, or this one
    times: dict[str, list[dict[str, Any]]] = {side: [] for side in sides}
    for r in range(rounds):
        for side in sides if r % 2 == 0 else reversed(sides):  # alternate who goes first
            out = folder / side
            out.mkdir(exist_ok=True)
            env = {**os.environ, "PYTHONPATH": sides[side], "OMP_NUM_THREADS": "1"}
            cmd = [sys.executable, __file__, "--wire-worker", str(out), "--repeats", str(repeats)]
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode:
                raise SystemExit(f"the {side} worker failed:\n{done.stderr[-3000:]}")
            got = json.loads(done.stdout.strip().splitlines()[-1])
            want = str(old) if sides[side] else str(ROOT)
            if not got.pop("package").startswith(want):
                raise SystemExit(f"the {side} worker imported the wrong marl_harvest")
            times[side].append(got)
    print(
        f"--wire: the recorder's write, hand encoder ({ref}) against the SDK's encode() (this "
        f"tree); medians of {rounds} alternating rounds of {repeats} writes; wall / CPU ms:"
    )
    print(f"  {'episode':<34} {'wire.py':>15} {'SDK':>15} {'SDK - wire.py':>15}  messages")
    diffs = {}
    for i, name in enumerate(times["SDK"][0]):
        med = {s: [statistics.median(t[name][j] for t in times[s]) for j in (0, 1)] for s in sides}
        d = [
            statistics.median(b[name][j] - a[name][j]
                              for a, b in zip(times["wire.py"], times["SDK"], strict=True))
            for j in (0, 1)
        ]  # fmt: skip
        diffs[name] = d[0]
        same = _messages(folder / "wire.py" / f"episode{i}.mcap") == _messages(
            folder / "SDK" / f"episode{i}.mcap"
        )
        cells = [f"{1e3 * v[0]:6.1f} /{1e3 * v[1]:6.1f}" for v in (*med.values(), d)]
        print(f"  {name:<34} {cells[0]:>15} {cells[1]:>15} {cells[2]:>15}  "
              f"{'byte-identical' if same else 'DIFFERENT'}")  # fmt: skip
    # The user's commands, end to end (this tree; one run each, wall).
    cli = [sys.executable, "-c", "import sys; from marl_harvest.cli import main; sys.exit(main())"]
    work = folder / "commands"
    work.mkdir()
    run_s = _time_command([*cli, "run"], work)
    sim_s = _time_command(
        [*cli, "simulate", "--scenario", str(TREE), "--method", "nearest_neighbour", "--log",
         "sim.mcap"], work,
    )  # fmt: skip
    main_d, nn_d = diffs["main job (policy plan), PyBullet"], diffs["nearest_neighbour, analytic"]
    print(f"  marl-harvest run (the main job): {run_s:.1f} s wall; the SDK's encode() adds "
          f"{1e3 * main_d:.1f} ms = {100 * main_d / run_s:.2f} %")  # fmt: skip
    print(f"  marl-harvest simulate --method nearest_neighbour --log: {sim_s:.1f} s wall; the "
          f"SDK's encode() adds {1e3 * nn_d:.1f} ms = {100 * nn_d / sim_s:.2f} %")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--compare", action="store_true", help="also compare the two libraries")
    ap.add_argument(
        "--wire", action="store_true", help="only the recorder: SDK encoding against wire.py"
    )
    ap.add_argument("--wire-ref", default="463b462", help="a commit that has logging/wire.py")
    ap.add_argument("--rounds", type=int, default=5, help="--wire: alternating rounds")
    ap.add_argument("--wire-worker", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.wire_worker is not None:
        wire_worker(args.repeats, args.wire_worker)
        return
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if args.wire:
            wire(args.repeats, args.rounds, args.wire_ref, folder)
            return
        rows = [
            bench_analytic("nearest_neighbour", args.repeats, folder),
            bench_analytic(POLICY, args.repeats, folder),
            bench_physics(args.repeats, folder),
        ]
        print(f"tree_2arm, seed 0 (medians of {args.repeats}, 1 thread); wall / CPU ms:")
        print(
            f"  {'episode':<40} {'compute':>15} {'write':>13} {'write/compute':>15} "
            f"{'file':>9} {'makespan':>9}"
        )
        for r in rows:
            print(
                f"  {r.name:<40} {1e3 * r.compute_wall:7.1f} /{1e3 * r.compute_cpu:6.1f} "
                f"{1e3 * r.write_wall:5.1f} /{1e3 * r.write_cpu:5.1f} "
                f"{100 * r.write_wall / r.compute_wall:6.1f}% /"
                f"{100 * r.write_cpu / r.compute_cpu:5.1f}% "
                f"{r.size_kib:5.1f} KiB {r.makespan:7.2f} s"
            )
        if args.compare:
            print(f"synthetic 25 s, 2-arm stream (median of {args.repeats}):")
            for name, ms, kib in compare(args.repeats, folder):
                print(f"  {name:<40} {ms:7.1f} ms {kib:8.1f} KiB")


if __name__ == "__main__":
    main()
