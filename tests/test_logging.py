"""MCAP episode logs (issue #6): round trip, crash safety, replay --check, simulate, env wrapper."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from helpers import SCENARIOS_DIR, instances, random_legal
from hypothesis import HealthCheck, given, settings
from mcap.reader import make_reader

from marl_harvest import harvest_v0
from marl_harvest.cli import main
from marl_harvest.logging import (
    RecordEpisode,
    Recorder,
    check_log,
    decisions_from_plan,
    episode_of,
    read_log,
    record_env_episode,
    record_episode,
    record_plan,
)
from marl_harvest.logging import kinematics as kin
from marl_harvest.logging import topics as tp
from marl_harvest.logging.layout import foxglove_layout
from marl_harvest.logging.render import world_positions
from marl_harvest.problem import Instance, Pick, Plan, validate
from marl_harvest.scenario import load_scenario
from marl_harvest.sim import HarvestSim, follow_plans
from marl_harvest.solvers import get_solver

ROOT = Path(__file__).resolve().parents[1]
TREE = SCENARIOS_DIR / "tree_2arm.toml"
CUBE3 = SCENARIOS_DIR / "cube10_3arm.toml"
PROTOBUF = {
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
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


def test_round_trip_decodes_every_message_and_rebuilds_the_plan(tree_log):
    path, inst, plan, decisions = tree_log
    msgs = _read_all(path)
    counts = Counter(m[0] for m in msgs)
    ms = plan.makespan
    ticks = math.floor(ms * tp.RATE_HZ + 1e-9) + 1
    assert counts[tp.TF] == ticks + int((ticks - 1) / tp.RATE_HZ < ms)  # + a tick at the end
    assert counts[tp.INSTANCE] == 1 and counts[tp.EPISODE] == 2
    waits = sum(1 for _, a, _ in decisions if a == inst.n_targets)
    # episode start/done, one decide per decision, wait per WAIT, start/grasp/done per apple
    assert counts[tp.EVENTS] == 2 + len(decisions) + waits + 3 * inst.n_targets
    for k in range(inst.n_arms):
        assert counts[tp.status_topic(k)] > counts[tp.TF]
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
    rebuilt = Plan(routes=routes, makespan=final["makespan"])
    assert rebuilt.routes == plan.routes
    assert validate(inst, rebuilt) == []
    assert episode_of(read_log(path)).plan().routes == plan.routes

    # /tf: every gripper is at its carriage's height and within reach; at the end each stands at
    # its last target. The scene starts all waiting and ends all picked.
    l1, l2 = kin.link_lengths(inst)
    tfs = [m for m in msgs if m[0] == tp.TF]
    for _, _, t_ns, _, obj in tfs[:: max(1, len(tfs) // 50)] + tfs[-1:]:
        pos = world_positions(obj)
        assert all(tr.timestamp.ToNanoseconds() == t_ns for tr in obj.transforms)
        for k in range(inst.n_arms):
            g, c = pos[tp.frame(k, "gripper")], pos[tp.frame(k, "carriage")]
            assert g[2] == pytest.approx(c[2], abs=1e-12)
            assert np.hypot(*(g[:2] - inst.homes[k, :2])) <= l1 + l2 + 1e-9
    end = world_positions(tfs[-1][4])
    for k, route in enumerate(plan.routes):
        want = inst.targets[route[-1].target] if route else inst.homes[k]
        assert np.allclose(end[tp.frame(k, "gripper")], want, atol=1e-9)
    scenes = [m[4] for m in msgs if m[0] == tp.SCENE]

    def states(s):
        return [e.metadata[0].value for e in s.entities if e.id.startswith("apple_")]

    assert states(scenes[0]) == ["waiting"] * inst.n_targets
    assert states(scenes[-1]) == ["picked"] * inst.n_targets
    tree = [e for e in scenes[0].entities if e.id == "tree"]
    assert len(tree[0].lines[0].points) == 2 * len(inst.skeleton)
    assert check_log(read_log(path)) == []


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
@given(inst=instances())
def test_any_random_legal_episode_logs_and_checks(tmp_path, inst):
    """Ties, zero-length moves (g = 0), margins and deadlocks: the check agrees with the sim."""
    rng = np.random.default_rng(0)
    sim = HarvestSim.from_instances([inst], backend="numpy")
    while not bool(sim.done[0]):
        sim.step(np.array([random_legal(sim.action_mask()[0], rng)]))
    plan, truncated = sim.plans()[0], bool(sim.truncated[0])
    path = record_episode(
        tmp_path / "h.mcap", inst, sim.decisions(0), makespan=plan.makespan, truncated=truncated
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


def test_render_draws_from_the_log(tree_log, tmp_path):
    pytest.importorskip("matplotlib")
    from marl_harvest.logging.render import draw_scene

    out = draw_scene(tree_log[0], tmp_path / "scene.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
