"""MCAP episode logs (issue #6): round trip, crash safety, replay --check, simulate, env wrapper,
and PyBullet episodes (measured times, failed moves, the physics geometry)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from foxglove import messages as fm
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from helpers import SCENARIOS_DIR, instances, random_legal
from hypothesis import HealthCheck, given, settings
from mcap.reader import make_reader

from marl_harvest import harvest_v0
from marl_harvest import kinematics as kin
from marl_harvest.cli import main
from marl_harvest.errors import HarvestError
from marl_harvest.logging import (
    MeasuredMove,
    RecordEpisode,
    Recorder,
    check_log,
    decisions_from_plan,
    episode_of,
    physics_decisions,
    read_log,
    record_env_episode,
    record_episode,
    record_physics_episode,
    record_plan,
    replay,
)
from marl_harvest.logging import topics as tp
from marl_harvest.logging.layout import foxglove_layout
from marl_harvest.logging.recorder import FLUSH_EVERY_S, SNAP_BACK_S
from marl_harvest.logging.render import transforms_at, world_positions
from marl_harvest.physics.world import PhysicsConfig
from marl_harvest.problem import Instance, Pick, Plan, validate
from marl_harvest.scenario import Scenario, load_scenario
from marl_harvest.sim import HarvestSim, follow_plans
from marl_harvest.solvers import get_solver

ROOT = Path(__file__).resolve().parents[1]
TREE = SCENARIOS_DIR / "tree_2arm.toml"
CUBE3 = SCENARIOS_DIR / "cube10_3arm.toml"
PROTOBUF = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
    "foxglove.JointStates": JointStates,
}


def _episode(scenario: Path, method: str = "nearest_neighbour", seed: int = 0):
    inst = load_scenario(scenario).generate(1, seed)[0]
    plan = get_solver(method).solve([inst], seed=seed)[0]
    sim = HarvestSim.from_instances([inst], backend="numpy")
    follow_plans(sim, [plan])
    return inst, sim.plans()[0], sim.decisions(0)


@pytest.fixture(scope="module")
def tree_log(tmp_path_factory):
    inst, plan, decisions = _episode(TREE)
    path = tmp_path_factory.mktemp("logs") / "tree.mcap"
    record_episode(
        path,
        inst,
        decisions,
        method="nearest_neighbour",
        seed=0,
        scenario="tree_2arm",
        plan=plan,
        makespan=plan.makespan,
    )
    return path, inst, plan, decisions


def _read_all(path: Path) -> list[tuple[str, str, int, int, object]]:
    """(topic, schema, log_time, publish_time, decoded) in file order, via mcap's own reader."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            if channel.message_encoding == "protobuf":
                obj = PROTOBUF[schema.name].FromString(msg.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                assert schema.name in tp.JSON_SCHEMAS
                obj = json.loads(msg.data)
            out.append((channel.topic, schema.name, msg.log_time, msg.publish_time, obj))
    return out


def _expected_gripper(inst: Instance, plan: Plan, k: int, t: float) -> np.ndarray:
    """Where arm k's gripper is drawn at ``t``: a straight line at speed v, then still."""
    p = inst.homes[k]
    for pick in plan.routes[k]:
        q = inst.targets[pick.target]
        arrive = pick.start + np.linalg.norm(q - p) / inst.velocity
        if t <= pick.start:
            return p
        if t < arrive:
            return p + (q - p) * (t - pick.start) / (arrive - pick.start)
        p = q
    return p


@pytest.mark.slow
def test_round_trip_decodes_every_message_and_rebuilds_the_plan(tree_log):
    path, inst, plan, decisions = tree_log
    msgs = _read_all(path)
    counts = Counter(m[0] for m in msgs)
    ms = plan.makespan
    ticks = math.floor(ms * tp.RATE_HZ + 1e-9) + 1
    # /tf: far fewer messages than 30 Hz ticks (a still arm sends nothing), at most one per
    # instant (all arms' transforms of an instant in one message), but a keyframe of every
    # frame each second and at the end (with, at that instant, an arm's start or stop).
    every = {tp.frame(k, f) for k in range(inst.n_arms) for f in tp.FRAMES}
    tf_times = [m[2] for m in msgs if m[0] == tp.TF]
    full = [
        m[2] for m in msgs if m[0] == tp.TF and {x.child_frame_id for x in m[4].transforms} == every
    ]
    seconds = [tp.START_NS + round(s * 1e9) for s in range(math.floor(ms) + 1)]
    assert set(seconds) <= set(full) and full[-1] == tp.START_NS + round(ms * 1e9)
    assert len(seconds) + 1 < counts[tp.TF] < ticks / 2
    assert len(set(tf_times)) == len(tf_times)
    assert counts[tp.INSTANCE] == 1 and counts[tp.EPISODE] == 2
    waits = sum(1 for _, a, _ in decisions if a == inst.n_targets)
    # episode start/done, one decide per decision, wait per WAIT, start/grasp/done per apple
    assert counts[tp.EVENTS] == 2 + len(decisions) + waits + 3 * inst.n_targets
    for k in range(inst.n_arms):  # at every event of the arm and every keyframe, not per tick
        assert len(seconds) + 3 * len(plan.routes[k]) <= counts[tp.status_topic(k)] < ticks / 2
    assert 2 <= counts[tp.SCENE] <= 2 * inst.n_targets + 1
    assert Path(path).stat().st_size < 5 * 2**20

    times = [m[2] for m in msgs]
    assert times == sorted(times) and all(m[2] == m[3] for m in msgs)
    assert times[0] == tp.START_NS and times[-1] == tp.START_NS + round(ms * 1e9)

    # The picks in /events rebuild exactly the plan, and the validator accepts it.
    routes = [[] for _ in range(inst.n_arms)]
    for topic, _, _, _, obj in msgs:
        if topic == tp.EVENTS:
            kind, f = tp.parse_event(obj.message)
            if kind == "pick_start":
                routes[int(obj.name.removeprefix("arm_"))].append(
                    Pick(int(f["target"]), float(f["t"]))
                )
    final = [m[4] for m in msgs if m[0] == tp.EPISODE][-1]
    assert final["status"] == "complete" and final["makespan"] == ms
    assert final["backend"] == "analytic"
    rebuilt = Plan(routes=routes, makespan=final["makespan"])
    assert rebuilt.routes == plan.routes
    assert validate(inst, rebuilt) == []
    assert episode_of(read_log(path)).plan().routes == plan.routes

    # /tf: composing the latest transform of each frame at every /tf message puts each
    # gripper where the timeline says, at its carriage's height and within reach, for every
    # arm in the message and every arm that has not moved since it was last in one (a frame
    # left out had not changed); the base frames stand at the homes (the analytic rails).
    l1, l2 = kin.link_lengths(inst)
    latest: dict = {}
    sent_at = [0.0] * inst.n_arms
    for _, _, t_ns, _, obj in (m for m in msgs if m[0] == tp.TF):
        assert all(tr.timestamp.ToNanoseconds() == t_ns for tr in obj.transforms)
        latest.update({tr.child_frame_id: tr for tr in obj.transforms})
        pos = world_positions(latest.values())
        t = (t_ns - tp.START_NS) / 1e9
        here = {int(tr.child_frame_id.split("/")[0].removeprefix("arm_")) for tr in obj.transforms}
        for k in range(inst.n_arms):
            want = _expected_gripper(inst, plan, k, t)
            if k in here:
                sent_at[k] = t
            elif not np.allclose(want, _expected_gripper(inst, plan, k, sent_at[k]), atol=1e-12):
                continue  # moving, and not in this message (another arm's start or stop)
            g, c = pos[tp.frame(k, tp.GRIPPER)], pos[tp.frame(k, "carriage")]
            assert g[2] == pytest.approx(c[2], abs=1e-12)
            assert np.hypot(*(g[:2] - inst.homes[k, :2])) <= l1 + l2 + 1e-9
            assert np.allclose(g, want, atol=1e-9), (k, t)
            assert np.allclose(pos[tp.frame(k, "base")], [*inst.homes[k, :2], 0.0])
    for k, route in enumerate(plan.routes):
        want = inst.targets[route[-1].target] if route else inst.homes[k]
        assert np.allclose(pos[tp.frame(k, tp.GRIPPER)], want, atol=1e-9)
    scenes = [m[4] for m in msgs if m[0] == tp.SCENE]

    def states(s):
        return [e.metadata[0].value for e in s.entities if e.id.startswith("apple_")]

    assert states(scenes[0]) == ["waiting"] * inst.n_targets
    assert states(scenes[-1]) == ["picked"] * inst.n_targets
    tree = [e for e in scenes[0].entities if e.id == "tree"]
    assert len(tree[0].lines[0].points) == 2 * len(inst.skeleton)
    assert check_log(read_log(path)) == []


def test_log_messages_are_canonical_protobuf(tree_log):
    """Every /tf, /scene, /events and /arm_k/joints message of a real log decodes with the
    foxglove-schemas-protobuf classes and re-encodes to the same bytes (proto3 canonical form)."""
    seen = Counter()
    with open(tree_log[0], "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if schema.name in PROTOBUF:
                decoded = PROTOBUF[schema.name].FromString(msg.data)
                assert decoded.SerializeToString(deterministic=True) == msg.data, channel.topic
                seen[schema.name] += 1
    assert set(seen) == set(PROTOBUF)


def test_arm_transforms_are_the_sdks_encoding():
    """An arm's transforms: every frame of the URDF (``full``), else the changed ones, each
    with the translation and rotation its joint gives, as the SDK encodes them."""
    from marl_harvest.logging.motion import ArmMotion

    l1, l2, rail = 0.41, 0.37, (0.6, -0.25)
    arm = ArmMotion(2, (0.6, 0.1, 0.9), rail, (l1, l2))
    rng = np.random.default_rng(3)

    def yaw(a):
        return fm.Quaternion(z=math.sin(a / 2), w=math.cos(a / 2))

    def sdk(stamp, q, frames):
        z, sh, el, wr, fl, fr = q
        pose = {
            "base": (fm.Vector3(x=rail[0], y=rail[1]), fm.Quaternion(w=1)),
            "carriage": (fm.Vector3(z=z), fm.Quaternion(w=1)),
            "upper_arm": (fm.Vector3(), yaw(sh)),
            "forearm": (fm.Vector3(x=l1), yaw(el)),
            "hand": (fm.Vector3(x=l2), yaw(wr)),
            "finger_left_link": (fm.Vector3(y=fl), fm.Quaternion(w=1)),
            "finger_right_link": (fm.Vector3(y=-fr), fm.Quaternion(w=1)),
            "gripper_tip": (fm.Vector3(), fm.Quaternion(w=1)),
        }
        parent = {f: tp.frame(2, p) if p != tp.WORLD else p for f, p in tp.FRAME_PARENTS.items()}
        return fm.FrameTransforms(
            transforms=[
                fm.FrameTransform(
                    timestamp=stamp,
                    parent_frame_id=parent[f],
                    child_frame_id=tp.frame(2, f),
                    translation=pose[f][0],
                    rotation=pose[f][1],
                )
                for f in frames
            ]
        ).encode()

    moving = tp.FRAMES[1:-1]
    prev = None
    for i in range(200):
        ns = int(rng.integers(0, 10**11)) if i % 7 else 10**9 * i
        stamp = fm.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)
        q = rng.uniform(-3, 3, 6)
        q[rng.random(6) < 0.1] = 0.0  # a zero leaves its field out
        if prev is not None and i % 5 == 0:
            q[:3] = prev[:3]  # some joints unchanged: only the changed frames
        q = tuple(float(v) for v in q)
        full = i % 11 == 0
        if full:
            frames = tp.FRAMES
        else:
            changed = [prev is None or q[j] != prev[j] for j in range(6)]
            frames = tuple(f for f, c in zip(moving, changed, strict=True) if c)
        got = fm.FrameTransforms(transforms=arm.frames(stamp, q, full)).encode()
        assert got == sdk(stamp, q, frames), (i, q, full)
        assert arm.sent == q
        prev = q
    # Nothing changed: nothing to send.
    assert arm.frames(stamp, prev, False) == []


def test_status_draws_steps_in_plot(tree_log):
    """A number in /arm_k/status changes only between two messages at one instant."""
    path, inst, plan, _ = tree_log
    for k in range(inst.n_arms):
        st = [m[4] for m in _read_all(path) if m[0] == tp.status_topic(k)]
        keys = ("zone_lo", "zone_hi", "picks", "busy_until", "failed")
        for a, b in zip(st, st[1:], strict=False):
            if any(a[key] != b[key] for key in keys):
                assert a["clock"] == b["clock"], (a, b)
        clocks = {s["clock"] for s in st}
        assert {float(s) for s in range(math.floor(plan.makespan) + 1)} <= clocks


def test_status_states_follow_the_timeline(tree_log):
    path, inst, plan, _ = tree_log
    status = [m[4] for m in _read_all(path) if m[0] == tp.status_topic(0)]
    first = plan.routes[0][0]
    arrive = first.start + np.linalg.norm(inst.targets[first.target] - inst.homes[0])
    for s in status:
        assert s["state"] in tp.ARM_STATES and s["zone_lo"] <= s["zone_hi"]
        if first.start < s["clock"] < arrive - 1e-9:
            assert s["state"] == "moving" and s["target"] == first.target
        if arrive + 1e-9 < s["clock"] < arrive + inst.grasp_time - 1e-9:
            assert s["state"] == "grasping"
    assert status[-1]["state"] == "idle" and status[-1]["picks"] == len(plan.routes[0])


def test_waits_are_logged_and_counted(tmp_path):
    inst, plan, decisions = _episode(CUBE3, "random", seed=0)
    n_waits = sum(1 for _, a, _ in decisions if a == inst.n_targets)
    assert n_waits > 0
    path = record_plan(tmp_path / "w.mcap", inst, plan, method="random", seed=0)
    ep = episode_of(read_log(path))
    assert sum(1 for e in ep.events if e.kind == "wait") == n_waits
    assert sum(ep.summary["waits"]) == n_waits
    assert decisions_from_plan(inst, plan) == decisions
    assert check_log(read_log(path)) == []


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@pytest.mark.slow
@given(inst=instances())
def test_any_random_legal_episode_logs_and_checks(tmp_path, inst):
    """Ties, zero-length moves (g = 0), margins and deadlocks: the check agrees with the sim."""
    rng = np.random.default_rng(0)
    sim = HarvestSim.from_instances([inst], backend="numpy")
    while not bool(sim.done[0]):
        sim.step(np.array([random_legal(sim.action_mask()[0], rng)]))
    plan, truncated = sim.plans()[0], bool(sim.truncated[0])
    path = record_episode(
        tmp_path / "h.mcap",
        inst,
        sim.decisions(0, raw=True),
        makespan=plan.makespan,
        truncated=truncated,
    )
    problems = check_log(read_log(path))
    assert (problems != []) == truncated, problems  # a deadlocked episode misses apples
    assert episode_of(read_log(path)).plan().routes == plan.routes


def test_an_episode_that_raises_leaves_a_readable_file_flagged_incomplete(tmp_path, capsys):
    inst, plan, decisions = _episode(TREE)
    path = tmp_path / "crash.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with Recorder(path, inst, method="nearest_neighbour", seed=0, scenario="tree_2arm") as rec:
            for i, d in enumerate(decisions):
                if i == len(decisions) // 2:
                    raise RuntimeError("boom")
                rec.decide(*d)
    log = read_log(path)
    assert log.has_footer and log.read_error is None  # closed in __exit__
    ep = episode_of(log)
    assert not ep.complete and "boom" in ep.cut_short()
    assert 0 < len(ep.picks()) < inst.n_targets
    problems = check_log(log, ep)
    assert any("cut short" in p for p in problems)
    assert main(["replay", str(path), "--check"]) == 1
    out = capsys.readouterr().out
    assert "INCOMPLETE" in out and "check: FAILED" in out

    # A writer killed before closing leaves no footer: the finished chunks still read.
    whole = tmp_path / "whole.mcap"
    with Recorder(whole, inst, chunk_size=16 * 1024) as rec:
        for d in decisions:
            rec.decide(*d)
        rec.finish()
    data = whole.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    log = read_log(cut)
    assert not log.has_footer and log.read_error and len(log.messages) > 0
    assert main(["replay", str(cut), "--check"]) == 1
    assert "cut short" in capsys.readouterr().out


def test_replay_check_exit_codes(tree_log, tmp_path, capsys):
    path = tree_log[0]
    assert main(["replay", str(path), "--check"]) == 0
    out = capsys.readouterr().out
    assert "check: ok" in out and "/tf" in out and "makespan" in out and "15 picks" in out

    missing = tmp_path / "nope.mcap"
    assert main(["replay", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(missing) in err and len(err.splitlines()) == 1
    text = tmp_path / "text.mcap"
    text.write_text("hello\n")
    assert main(["replay", str(text), "--check"]) == 2
    err = capsys.readouterr().err.strip()
    assert str(text) in err and "not an MCAP file" in err

    # Decisions that break the collision rule: the log reads, the rebuilt plan does not validate.
    inst = Instance(
        homes=[[0.5, 0, 0.25], [0.5, 0, 0.75]], targets=[[0.5, 0.2, 0.6], [0.5, 0.2, 0.4]]
    )
    bad = record_episode(tmp_path / "bad.mcap", inst, [(0, 0, 0.0), (1, 1, 0.0)])
    assert main(["replay", str(bad), "--check"]) == 1
    assert "collision" in capsys.readouterr().out


def test_simulate_end_to_end(tmp_path, capsys, monkeypatch):
    log, plans = tmp_path / "sim.mcap", tmp_path / "plan.json"
    # seed 1: arm 1 decides at an instant its action ends only up to rounding (TIE_RTOL)
    args = ["simulate", "--scenario", str(CUBE3), "--method", "random", "--seed", "1"]
    assert main([*args, "--log", str(log), "--plan-out", str(plans)]) == 0
    out = capsys.readouterr().out
    assert "arm_0:" in out and "arm_2:" in out and "waits" in out and "valid" in out
    ep = episode_of(read_log(log))
    waits = [
        int(line.split(" waits")[0].split()[-1]) for line in out.splitlines() if " waits" in line
    ]
    assert waits == ep.summary["waits"]
    assert ep.meta["plan_path"] == str(plans) and plans.exists()
    assert main(["replay", str(log), "--check"]) == 0

    monkeypatch.chdir(tmp_path)  # --log without a path: a default name under logs/
    assert (
        main(["simulate", "--scenario", str(TREE), "--method", "nearest_neighbour", "--log"]) == 0
    )
    assert (tmp_path / "logs" / "tree_2arm_nearest_neighbour_s0.mcap").exists()
    capsys.readouterr()
    assert main(["simulate", "--scenario", str(TREE), "--method", "nope"]) == 2
    assert main(["simulate", "--scenario", str(TREE), "--method", "ortools_relaxed"]) == 2


def _play(env, seed: int) -> dict:
    """First legal target, but WAIT whenever WAIT is legal every third decision."""
    env.reset(seed=seed)
    info, i = {}, 0
    for _agent in env.agent_iter():
        obs, _, term, trunc, info = env.last()
        if term or trunc:
            env.step(None)
            continue
        mask = obs["action_mask"]
        i += 1
        env.step(len(mask) - 1 if mask[-1] and i % 3 == 0 else int(mask.nonzero()[0][0]))
    return info


def test_aec_wrapper_records_each_episode(tmp_path):
    env = RecordEpisode(
        harvest_v0.env(scenario=str(CUBE3), info_plan=True), tmp_path / "ep{episode}.mcap"
    )
    infos = [_play(env, seed) for seed in (3, 4)]
    env.close()
    assert [p.name for p in env.paths] == ["ep0.mcap", "ep1.mcap"]
    for path, info in zip(env.paths, infos, strict=True):
        log = read_log(path)
        assert check_log(log) == []
        ep = episode_of(log)
        assert ep.plan().routes == info["plan"].routes and ep.meta["seed"] in (3, 4)
    # The same episode written after the fact from env.unwrapped.simulator.
    again = record_env_episode(env, tmp_path / "after.mcap", seed=4)
    assert episode_of(read_log(again)).plan().routes == infos[1]["plan"].routes


@pytest.mark.slow
def test_wrapper_closes_the_file_when_the_program_dies(tmp_path):
    path = tmp_path / "dead.mcap"
    script = textwrap.dedent(f"""
        from marl_harvest import harvest_v0
        from marl_harvest.logging import RecordEpisode
        env = RecordEpisode(harvest_v0.env(scenario={str(CUBE3)!r}), {str(path)!r})
        env.reset(seed=0)
        for i, agent in enumerate(env.agent_iter()):
            if i == 5:
                raise RuntimeError("policy crashed")
            obs = env.last()[0]
            env.step(int(obs["action_mask"].nonzero()[0][0]))
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "policy crashed" in r.stderr
    log = read_log(path)
    ep = episode_of(log)
    assert log.has_footer and not ep.complete and ep.summary["status"] == "aborted"
    assert len(ep.picks()) == 5


def test_scara_ik_reaches_every_target():
    inst = load_scenario(TREE).generate(1, 0)[0]
    l1, l2 = kin.link_lengths(inst)
    assert (l1, l2) == (0.6, 0.6)
    for home in inst.homes:
        for q in inst.targets:
            dx, dy = q[0] - home[0], q[1] - home[1]
            sh, el = kin.scara_ik(dx, dy, l1, l2)
            assert kin.scara_fk(sh, el, l1, l2) == pytest.approx((dx, dy), abs=1e-9)


def test_shipped_layout_is_current():
    shipped = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    assert shipped == foxglove_layout(2)
    panels = shipped["configById"]
    assert panels["3D!harvest"]["topics"].keys() == {tp.SCENE, tp.TF}
    assert panels["RosOut!events"]["topicToRender"] == tp.EVENTS
    assert {p["value"] for p in panels["Plot!picks"]["paths"]} == {
        f"{tp.status_topic(k)}.picks" for k in range(2)
    }


@pytest.mark.slow
def test_render_draws_from_the_log(tree_log, tmp_path):
    pytest.importorskip("matplotlib")
    from marl_harvest.logging.render import draw_scene

    out = draw_scene(tree_log[0], tmp_path / "scene.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- PyBullet episodes

CUBE6 = Scenario(name="cube6_2arm", arms=2, targets=6)


def _physics_facts(ep) -> dict:
    """What a test needs from a finished PhysicsEpisode once it is closed."""
    world = ep.world
    return {
        "plan": ep.plan(),
        "makespan": float(ep.sim.makespan[0]),
        "rails": world.rail_axes.copy(),
        "links": (world.l1, world.l2),
        "grippers": [world.gripper_position(k) for k in range(world.n_arms)],
        "moves": list(ep.record.moves),
        "collisions": ep.record.collisions,
        "failed": ep.record.failed,
        "dwell": world.dwell,
        "decisions": physics_decisions(ep),
    }


@pytest.fixture(scope="module")
def cube_physics_log(tmp_path_factory):
    from marl_harvest.backends.control import play_in_physics

    inst = CUBE6.generate(1, 0)[0]
    ep = play_in_physics(CUBE6, inst, "nearest_neighbour", 0)
    path = tmp_path_factory.mktemp("physics") / "cube6.mcap"
    try:
        record_physics_episode(path, ep, method="nearest_neighbour", seed=0)
        facts = _physics_facts(ep)
    finally:
        ep.close()
    return path, inst, facts


@pytest.fixture(scope="module")
def collision_log(tmp_path_factory):
    """A tree episode where nearest neighbour collides in PyBullet (the analytic rule with a
    margin 0 lets the 4 cm links touch) but that still finishes: seed 8 did when written."""
    from marl_harvest.backends.control import play_in_physics
    from marl_harvest.physics.world import PhysicsConfig

    scenario = load_scenario(TREE)
    for seed in (8, 24, *range(40)):
        inst = scenario.generate(1, seed)[0]
        ep = play_in_physics(
            scenario, inst, "nearest_neighbour", seed, physics=PhysicsConfig(rule_margin=0.0)
        )
        try:
            if ep.record.collisions and not ep.truncated:
                path = tmp_path_factory.mktemp("physics") / f"tree_collision_s{seed}.mcap"
                record_physics_episode(path, ep, method="nearest_neighbour", seed=seed)
                return path, inst, _physics_facts(ep)
        finally:
            ep.close()
    pytest.fail("no tree seed in 0..39 collides in PyBullet without being truncated")


def test_physics_episode_round_trips(cube_physics_log):
    path, inst, facts = cube_physics_log
    msgs = _read_all(path)  # every message decodes with the Foxglove classes / JSON schemas
    times = [m[2] for m in msgs]
    assert times == sorted(times) and all(m[2] == m[3] for m in msgs)
    assert times[-1] == tp.START_NS + round(facts["makespan"] * 1e9)
    final = [m[4] for m in msgs if m[0] == tp.EPISODE][-1]
    assert final["status"] == "complete" and final["backend"] == "pybullet"
    assert final["makespan"] == facts["makespan"]
    assert (final["collisions"], final["failed"]) == (0, 0)
    assert final["rule_margin"] == PhysicsConfig().rule_margin and final["safety_mask"] is True
    # The arms stand where PyBullet's do: the world's rails and link lengths.
    (instance,) = [m[4] for m in msgs if m[0] == tp.INSTANCE]
    assert instance["links"] == list(facts["links"])
    assert np.allclose(instance["rail_axes"], facts["rails"])
    assert not np.allclose(facts["rails"], inst.homes[:, :2])  # so this tests something

    log = read_log(path)
    ep = episode_of(log)
    assert ep.backend == "pybullet" and np.allclose(ep.rails, facts["rails"])
    assert ep.plan().routes == facts["plan"].routes
    # Measured times: each pick ends when its PyBullet move did, arriving dwell before.
    ends = {mv.target: mv.end for mv in facts["moves"] if not mv.failed}
    for e in ep.picks():
        j = int(e.fields["target"])
        assert float(e.fields["end"]) == ends[j]
        assert float(e.fields["arrive"]) == pytest.approx(ends[j] - facts["dwell"])
    pos = world_positions(transforms_at(log.on(tp.TF), times[-1]).values())
    for k in range(inst.n_arms):
        assert np.allclose(pos[tp.frame(k, "base")], [*facts["rails"][k], 0.0])
        # The last pose agrees with the physics' own (the tip ends within reach_tolerance).
        assert np.linalg.norm(pos[tp.frame(k, tp.GRIPPER)] - facts["grippers"][k]) < 0.01
    assert check_log(log) == []


def _recorded_motion_matches(path: Path, moves) -> tuple[float, float, float]:
    """Read with the official reader and the Foxglove classes: at every instant the world
    sampled a move (up to its end, or its failure), compose the log's /tf as it stands then and
    compare its gripper_tip with the world's own link position. Returns the worst distance,
    the widest gap between samples, and the largest distance of the world's path from the
    straight line between a move's start and its arrival (or failure)."""
    tf = [(m[2], m[4]) for m in _read_all(path) if m[0] == tp.TF]
    worst, gap, bend = 0.0, 0.0, 0.0
    for mv in moves:
        stop = mv.failed_at if mv.failed else mv.end
        samples = [s for s in mv.path if s.t <= stop]
        assert samples and samples[0].t == mv.start and samples[-1].t == stop
        gap = max(gap, max(np.diff([s.t for s in samples]), default=0.0))
        latest, i = {}, 0
        for s in samples:
            ns = tp.START_NS + round(s.t * 1e9)
            while i < len(tf) and tf[i][0] <= ns:
                latest.update({tr.child_frame_id: tr for tr in tf[i][1].transforms})
                i += 1
            g = world_positions(latest.values())[tp.frame(mv.arm, tp.GRIPPER)]
            worst = max(worst, float(np.linalg.norm(g - np.array(s.tip))))
        arrive = mv.failed_at if mv.failed else mv.arrive
        tips = np.array([s.tip for s in samples if s.t <= arrive])
        a, b = tips[0], tips[-1]
        u = (b - a) / max(np.linalg.norm(b - a), 1e-12)
        off = (tips - a) - np.outer((tips - a) @ u, u)
        bend = max(bend, float(np.linalg.norm(off, axis=1).max()))
    return worst, gap, bend


@pytest.mark.slow
def test_a_pybullet_log_draws_the_motion_the_world_recorded(cube_physics_log, collision_log):
    """/tf of a PyBullet log is the world's own motion, not a straight line: at every sample
    the log's gripper is the physics' gripper_tip link to 1e-9 m (both compose the same joint
    values; double rounding only), samples are at most 1/30 s apart, and the physics' paths
    bend away from the straight line (by over a centimetre), which the log shows."""
    for path, _, facts in (cube_physics_log, collision_log):
        worst, gap, bend = _recorded_motion_matches(path, facts["moves"])
        assert worst < 1e-9 and gap <= 1 / 30 + 1e-9 and bend > 0.01, (worst, gap, bend)
        with open(path, "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert meta["marl-harvest"]["motion"] == "physics"
    # The instants are the world's: arrival and failure on its MoveResult, passed on as is.
    moves = {(mv.arm, mv.start): mv for mv in collision_log[2]["moves"]}
    for k, _, t, measured in collision_log[2]["decisions"]:
        if measured is not None and (k, t) in moves:
            mv = moves[k, t]
            got = measured.failed_at if mv.failed else measured.arrive
            assert got == (mv.failed_at if mv.failed else mv.arrive) is not None


def test_physics_collisions_are_logged_and_check(collision_log):
    path, inst, facts = collision_log
    log = read_log(path)
    ep = episode_of(log)
    assert check_log(log, ep) == []
    assert ep.plan().routes == facts["plan"].routes  # the successful picks only
    kinds = Counter(e.kind for e in ep.events)
    assert kinds["collision"] == facts["collisions"] > 0
    assert kinds["attempt_start"] == kinds["pick_failed"] == facts["failed"]
    assert (ep.summary["collisions"], ep.summary["failed"]) == (
        facts["collisions"],
        facts["failed"],
    )
    failed = [mv for mv in facts["moves"] if mv.failed]
    hits = [e for e in ep.events if e.kind == "collision"]
    assert {(e.arm(), int(e.fields["target"]), e.fields["other"]) for e in hits} == {
        (mv.arm, mv.target, f"arm_{mv.other_arm}") for mv in failed
    }
    assert all(e.fields["reason"] == "collision" for e in ep.events if e.kind == "pick_failed")
    # At its failure the arm shows where it touched; SNAP_BACK_S later (a distinct instant, so
    # Foxglove shows both) it is back where the move began, and holds there until its end.
    tf = log.on(tp.TF)
    checked, moved = 0, 0
    for k, _, t, mv in facts["decisions"]:
        if mv is None or not mv.failed:
            continue
        checked += 1
        before = world_positions(transforms_at(tf, tp.START_NS + round(t * 1e9)).values())
        contact = world_positions(
            transforms_at(tf, tp.START_NS + round(mv.failed_at * 1e9)).values()
        )
        snap = mv.failed_at + SNAP_BACK_S
        back = world_positions(transforms_at(tf, tp.START_NS + round(snap * 1e9)).values())
        held = world_positions(
            transforms_at(tf, tp.START_NS + round((mv.failed_at + mv.end) / 2 * 1e9)).values()
        )
        g = tp.frame(k, tp.GRIPPER)
        assert np.allclose(back[g], before[g]) and np.allclose(held[g], before[g])
        moved += not np.allclose(contact[g], before[g])
    assert checked == facts["failed"] and moved > 0
    holds = [(mv.failed_at, mv.end) for _, _, _, mv in facts["decisions"] if mv and mv.failed]
    holding = [m[4] for m in _read_all(path) if m[0].endswith("/status")]
    holding = [s for s in holding if s["state"] == "holding"]
    assert holding and all(any(a <= s["clock"] <= b for a, b in holds) for s in holding)

    # Read as an analytic log, the same events break its rules: measured times are not
    # |p - q| / v + g, and an analytic log has no failed moves.
    as_analytic = dataclasses.replace(
        ep,
        header={**ep.header, "backend": "analytic"},
        summary={**ep.summary, "backend": "analytic"},
    )
    problems = check_log(log, as_analytic)
    assert any("in an analytic log" in p for p in problems)
    assert any("is not start + |p-q|/v + g" in p for p in problems)


def test_physics_checks_catch_a_broken_log(tmp_path):
    """check_log's physics rules, on hand-made PyBullet recordings of a 2-apple instance."""
    inst = Instance(
        homes=[[0.5, 0, 0.25], [0.5, 0, 0.75]], targets=[[0.5, 0.3, 0.3], [0.5, 0.3, 0.7]]
    )

    def write(name: str, other: int) -> Path:
        path = tmp_path / name
        with Recorder(path, inst, backend="pybullet") as rec:
            rec.decide(0, 0, 0.0, MeasuredMove(2.0, failed_at=1.0, reason="x", other_arm=other))
            rec.decide(1, 1, 0.0, MeasuredMove(1.5, arrive=0.5))
            rec.decide(1, 2, 1.5)  # WAIT
            rec.decide(0, 0, 2.0, MeasuredMove(3.5, arrive=2.5))
            rec.finish()
        return path

    log = read_log(write("ok.mcap", other=1))
    assert check_log(log) == []
    ep = episode_of(log)
    assert [e.kind for e in ep.events if e.arm() == 0 and e.kind != "decide"] == [
        "attempt_start", "collision", "pick_failed", "pick_start", "grasp_start", "pick_done"
    ]  # fmt: skip
    problems = check_log(read_log(write("self.mcap", other=0)))
    assert any("not another arm" in p for p in problems), problems

    def broken(events) -> list[str]:
        return check_log(log, dataclasses.replace(ep, events=events))

    no_end = [e for e in ep.events if e.kind != "pick_failed"]
    assert any("need as many of each" in p for p in broken(no_end))
    early = replay.Event(0, "arm_1", "attempt_start", {"target": "0", "t": "0.5"})
    early.fields.update(failed_at="0.6", end="0.7")
    problems = broken([*ep.events, early])
    assert any("arm_1 starts on it at t=0.5 before it was free again" in p for p in problems)
    assert any("move to 0 at t=0.5 starts before the move to 1 ends" in p for p in problems)
    with Recorder(tmp_path / "x.mcap", inst, backend="pybullet") as rec:
        with pytest.raises(HarvestError, match="measured outcome"):
            rec.decide(0, 0, 0.0)
        with pytest.raises(HarvestError, match="not between start and end"):
            rec.decide(0, 0, 0.0, MeasuredMove(1.0, arrive=2.0))
    with Recorder(tmp_path / "y.mcap", inst) as rec, pytest.raises(HarvestError):
        rec.decide(0, 0, 0.0, MeasuredMove(1.0, arrive=0.5))  # analytic: no measured moves
    for every in (0.0, -1.0, math.nan):
        with pytest.raises(HarvestError, match="flush_every_s must be > 0"):
            Recorder(tmp_path / "z.mcap", inst, flush_every_s=every)
    assert not (tmp_path / "z.mcap").exists()
    # A recorded sample that is not numbers is a bad input, named, not a TypeError.
    bad = MeasuredMove(1.0, arrive=0.5, path=[(0.0, ("a",) * 6)])
    with Recorder(tmp_path / "w.mcap", inst, backend="pybullet", motion="physics") as rec:
        with pytest.raises(HarvestError, match="not 6 joints"):
            rec.decide(0, 0, 0.0, bad)


@pytest.mark.slow
def test_simulate_pybullet_writes_the_physics_log(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["simulate", "--scenario", str(TREE), "--method", "nearest_neighbour"]
    assert main([*args, "--backend", "pybullet", "--log"]) == 0
    out = capsys.readouterr().out
    path = tmp_path / "logs" / "tree_2arm_nearest_neighbour_pybullet_s0.mcap"
    assert f"wrote {path.relative_to(tmp_path)} (" in out and " KiB in " in out
    assert main(["replay", str(path), "--check"]) == 0
    out = capsys.readouterr().out
    assert "backend pybullet" in out and "check: ok" in out
    ms = [line for line in out.splitlines() if "makespan" in line][0]
    assert episode_of(read_log(path)).meta["makespan"] == pytest.approx(
        float(ms.split("makespan ")[1].split(" s")[0]), rel=1e-5
    )


def test_aec_wrapper_records_a_pybullet_episode_when_it_ends(tmp_path):
    env = RecordEpisode(
        harvest_v0.env(scenario=CUBE6, backend="pybullet", info_plan=True), tmp_path / "p.mcap"
    )
    info = _play(env, seed=1)
    log = read_log(env.paths[0])
    assert check_log(log) == []
    ep = episode_of(log)
    assert ep.backend == "pybullet" and ep.plan().routes == info["plan"].routes
    again = record_env_episode(env, tmp_path / "after.mcap", seed=1)  # the same, after the fact
    assert episode_of(read_log(again)).plan().routes == info["plan"].routes
    env.close()


@pytest.mark.slow
def test_render_draws_a_physics_log(collision_log, tmp_path):
    pytest.importorskip("matplotlib")
    from marl_harvest.logging.render import draw_scene

    path, _, facts = collision_log
    at = next(mv.failed_at for _, _, _, mv in facts["decisions"] if mv and mv.failed)
    out = draw_scene(path, tmp_path / "collision.png", at=at)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_4_arm_log_has_joint_topics_and_a_layout_that_plots_them(tmp_path):
    """A 4-arm log: /arm_k/joints (foxglove.JointStates, read with the official reader) for
    every arm, whose rail joint is the carriage height in /tf at that instant; the layout
    written beside it references every /arm_k topic and plots each height with its zone."""
    from marl_harvest.logging import play_and_record

    scenario = load_scenario(SCENARIOS_DIR / "cube20_4arm.toml")
    inst = scenario.generate(1, 0)[0]
    plan = get_solver("nearest_neighbour").solve([inst], seed=0)[0]
    log, _ = play_and_record(tmp_path / "four.mcap", scenario, inst, "nearest_neighbour", plan)
    msgs = _read_all(log)
    carriage: dict[str, list] = {}
    for topic, _, t, _, obj in msgs:
        if topic == tp.TF:
            for tr in obj.transforms:
                carriage.setdefault(tr.child_frame_id, []).append((t, tr.translation.z))
    for k in range(4):
        joints = [(t, obj) for topic, _, t, _, obj in msgs if topic == tp.joints_topic(k)]
        assert len(joints) > 20
        z = dict(carriage[tp.frame(k, "carriage")])
        for t, obj in joints:
            assert [j.name for j in obj.joints] == [
                "rail", "shoulder", "elbow", "wrist", "finger_left", "finger_right"
            ]  # fmt: skip
            assert obj.timestamp.ToNanoseconds() == t
            if t in z:
                assert obj.joints[0].position == z[t]
    layout = json.loads((tmp_path / "four.layout.json").read_text())
    text = json.dumps(layout)
    for k in range(4):
        assert f"/arm_{k}/status" in text and f"/arm_{k}/joints" in text
    heights = [p["value"] for p in layout["configById"]["Plot!heights"]["paths"]]
    assert heights == [
        v
        for k in range(4)
        for v in (
            f"/arm_{k}/joints.joints[0].position",
            f"/arm_{k}/status.zone_lo",
            f"/arm_{k}/status.zone_hi",
        )
    ]
    assert check_log(read_log(log)) == []


def test_layout_keys_are_foxglove_s():
    """The keys checked against foxglove-sdk's layout model (``foxglove.layouts``, generated
    from Foxglove's panel settings): the 3D panel's transforms settings, and a panel's title,
    which the export format keeps as ``foxglovePanelTitle`` in its config."""
    import foxglove.layouts as fl

    layout = foxglove_layout(3)
    three_d = layout["configById"]["3D!harvest"]
    sdk = fl.BaseRendererTransforms(axis_size=0.08, label_size=0.05)._to_dict()
    assert set(three_d["scene"]["transforms"]) <= set(sdk), three_d["scene"]["transforms"]
    assert {"axisSize", "labelSize"} <= set(sdk) and "axisScale" not in sdk
    assert "transforms" in fl.BaseRendererSceneSettings()._to_dict()
    for panel, config in layout["configById"].items():
        assert "title" not in config, panel
        if panel.startswith("Plot!"):
            assert config["foxglovePanelTitle"]


@pytest.mark.slow
def test_layout_has_a_urdf_layer_per_arm_on_the_logs_urdf_topic(tree_log, collision_log):
    """One URDF layer per arm, each as foxglove-sdk's layout model writes it (source: the /urdf
    topic, frame prefix arm_k/, posed by /tf); /urdf has the schema name the 3D panel's URDF
    layer offers (std_msgs/String) and its one message's text is the URDF: its links are the
    /tf frames and its joints their parents; a PyBullet log's is the robot it ran."""
    import xml.etree.ElementTree as ET

    import foxglove.layouts as fl

    from marl_harvest.logging.layout import _hex

    layers = foxglove_layout(3)["configById"]["3D!harvest"]["layers"]
    urdf = {key: v for key, v in layers.items() if v["layerId"] == "foxglove.Urdf"}
    assert sorted(urdf) == [f"urdf_arm_{k}" for k in range(3)]
    for k in range(3):
        sdk = fl.BaseRendererUrdfLayerSettings(
            visible=True,
            instance_id=f"urdf_arm_{k}",
            label=f"arm_{k} URDF",
            order=k + 1,
            source_type="topic",
            topic="/urdf",
            frame_prefix=f"arm_{k}/",
            control_mode="transforms",
            display_mode="auto",
            fallback_color=_hex(k),
        )
        assert urdf[f"urdf_arm_{k}"] == json.loads(sdk.to_json())
        assert urdf[f"urdf_arm_{k}"]["framePrefix"] + "base" == tp.frame(k, "base")
    assert tp.topic_names(3)[tp.URDF].schema == "std_msgs/String"
    for path in (tree_log[0], collision_log[0]):
        msgs = [m for m in _read_all(path) if m[0] == tp.URDF]
        assert len(msgs) == 1 and msgs[0][1] == "std_msgs/String" and msgs[0][2] == tp.START_NS
        robot = ET.fromstring(msgs[0][4]["data"])
        assert robot.tag == "robot"
        assert [link.get("name") for link in robot.iter("link")] == list(tp.FRAMES)
        parents = {
            j.find("child").get("link"): j.find("parent").get("link") for j in robot.iter("joint")
        }
        assert parents == {f: p for f, p in tp.FRAME_PARENTS.items() if p != tp.WORLD}
        with open(path, "rb") as f:
            attached = {a.name: a.data for a in make_reader(f).iter_attachments()}
        if path == collision_log[0]:
            assert msgs[0][4]["data"].encode() == attached["robot.urdf"]
        else:
            assert "robot.urdf" not in attached


def test_layout_command_and_the_layout_beside_a_log(tmp_path, capsys):
    cli = main
    out = tmp_path / "four.json"
    assert cli(["layout", "--arms", "4", "--out", str(out)]) == 0
    text = out.read_text()
    assert all(f"/arm_{k}/status" in text for k in range(4)) and "/arm_4/" not in text
    assert cli(["layout", "--arms", "0", "--out", str(tmp_path / "none.json")]) == 2
    assert not (tmp_path / "none.json").exists()
    log = tmp_path / "ep.mcap"
    args = ["simulate", "--scenario", str(SCENARIOS_DIR / "cube10_3arm.toml")]
    assert cli([*args, "--method", "nearest_neighbour", "--log", str(log)]) == 0
    beside = json.loads((tmp_path / "ep.layout.json").read_text())
    assert beside == json.loads(json.dumps(foxglove_layout(3)))


def _partial_log_times(path) -> list[float]:
    """Sim times of every message in a file that was never closed (no footer, maybe a cut
    record at the end), read with the official reader's stream mode."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    times = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Message):
                    times.append((record.log_time - tp.START_NS) / 1e9)
        except Exception:  # noqa: BLE001 (the cut end of a killed file)
            pass
    return times


@pytest.mark.slow
def test_a_killed_recording_keeps_all_but_the_last_simulated_second(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import time
        from marl_harvest.logging import Recorder, decisions_from_plan
        from marl_harvest.scenario import load_scenario
        from marl_harvest.solvers import get_solver
        inst = load_scenario({str(TREE)!r}).generate(1, 0)[0]
        plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
        rec = Recorder({str(path)!r}, inst, method="nn", seed=0, plan=plan)
        for k, a, t in decisions_from_plan(inst, plan):
            rec.decide(k, a, t)
            print(t, flush=True)
            time.sleep(0.02)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    last = 0.0
    while last < 6.0:
        line = proc.stdout.readline()
        assert line, "the recording ended before 6 s of simulated time"
        last = float(line)
    proc.kill()
    proc.wait(timeout=60)
    assert not path.exists()  # the target only appears when the file is closed
    (partial,) = tmp_path.glob(".killed.*.partial.mcap")
    times = _partial_log_times(partial)
    assert times and max(times) >= last - FLUSH_EVERY_S, (max(times, default=None), last)


def test_a_log_carries_its_provenance_and_its_plan(tmp_path):
    inst = load_scenario(TREE).generate(1, 0)[0]
    plan = get_solver("nearest_neighbour").solve([inst], 0)[0]
    path = record_plan(tmp_path / "p.mcap", inst, plan, method="nearest_neighbour", seed=0)
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name: a for a in reader.iter_attachments()}
    info = meta["marl-harvest"]
    assert {"version", "commit", "command", "backend", "motion"} <= set(info)
    assert info["backend"] == "analytic" and info["motion"].startswith("modelled")
    assert json.loads(info["method"]) == "nearest_neighbour"
    doc = json.loads(attachments["plan.json"].data)
    assert doc["format"] == "marl-harvest/plans@1"
    assert [[p["target"] for p in r] for r in doc["plans"][0]["routes"]] == [
        [p.target for p in r] for r in plan.routes
    ]


def test_a_pybullet_log_carries_the_robot_it_ran(collision_log):
    import xml.etree.ElementTree as ET

    from marl_harvest.physics.robot import JOINTS

    path, _, _ = collision_log
    with open(path, "rb") as f:
        reader = make_reader(f)
        attachments = {a.name: a for a in reader.iter_attachments()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    robot = ET.fromstring(attachments["robot.urdf"].data)
    assert robot.tag == "robot" and attachments["robot.urdf"].media_type == "application/xml"
    joints = {j.get("name") for j in robot.iter("joint")}
    assert set(JOINTS) <= joints, (JOINTS, joints)
    # /tf has every link of the URDF as a frame of every arm (prefixed arm_k/), with the
    # URDF's parent of each (world for the root), the wrist's hand frame included.
    links = {link.get("name") for link in robot.iter("link")}
    parent = {
        j.find("child").get("link"): j.find("parent").get("link") for j in robot.iter("joint")
    }
    assert {"base", "hand", "gripper_tip"} <= links and len(links) == 8
    edges = {
        (tr.child_frame_id, tr.parent_frame_id)
        for topic, _, _, _, obj in _read_all(path)
        if topic == tp.TF
        for tr in obj.transforms
    }
    want = {
        (f"arm_{k}/{name}", f"arm_{k}/{parent[name]}" if name in parent else tp.WORLD)
        for k in range(2)
        for name in links
    }
    assert edges == want
    assert meta["marl-harvest"]["backend"] == "pybullet"
    assert meta["marl-harvest"]["motion"] == "physics"
    assert json.loads(meta["marl-harvest"]["time_step"]) > 0


def test_readme_lists_the_registry_s_topics():
    """The README's topic list is the registry's (topics_markdown), entry for entry."""
    text = (ROOT / "README.md").read_text()
    listed = text.split("<!-- topics -->\n", 1)[1].split("\n<!-- /topics -->", 1)[0]
    assert listed == tp.topics_markdown()
    assert [line.split("`")[1] for line in listed.splitlines()] == [
        t.name.replace("{k}", "k") for t in tp.TOPICS
    ]
    assert (ROOT / "docs" / "scene_pybullet_4arm.png").stat().st_size < 200_000
