"""The pybullet world (marl_harvest.physics): real physics, no mocks, each test a few seconds."""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

pb = pytest.importorskip("pybullet")

from marl_harvest.errors import HarvestError  # noqa: E402
from marl_harvest.physics.calibrate import calibrate, fit_margin  # noqa: E402
from marl_harvest.physics.robot import JOINTS, ScaraParams, load_scara, scara_urdf  # noqa: E402
from marl_harvest.physics.world import MoveResult, PhysicsConfig, PhysicsWorld  # noqa: E402
from marl_harvest.problem import Instance  # noqa: E402
from marl_harvest.scenario import load_scenario  # noqa: E402

TREE = Path(__file__).resolve().parent.parent / "scenarios" / "tree_2arm.toml"


@pytest.fixture(scope="module")
def tree() -> Instance:
    (inst,) = load_scenario(TREE).generate(1, 7)
    return inst


def test_urdf_loads_with_named_joints_and_limits():
    params = ScaraParams(
        l1=0.5,
        l2=0.4,
        rail_range=(0.1, 1.9),
        shoulder_range=(-2.5, 2.5),
        rail_velocity=0.8,
        elbow_force=123.0,
    )
    text = scara_urdf(params, "arm_x")
    root = ET.fromstring(text)
    assert root.get("name") == "arm_x"
    assert [j.get("name") for j in root.iter("joint")] == list(JOINTS)
    assert scara_urdf(params, "arm_x") == text  # the same text every time
    with pytest.raises(ValueError, match="l1"):
        scara_urdf(ScaraParams())
    c = pb.connect(pb.DIRECT)
    try:
        body = load_scara(c, params, (1.0, 2.0, 0.0), "arm_x")
        left = [f for f in os.listdir(tempfile.gettempdir()) if f.startswith("arm_x_")]
        assert left == []  # the temporary URDF is gone
        info = {
            pb.getJointInfo(body, j, physicsClientId=c)[1].decode(): pb.getJointInfo(
                body, j, physicsClientId=c
            )
            for j in range(pb.getNumJoints(body, physicsClientId=c))
        }
        assert set(info) == set(JOINTS)
        kinds = {n: info[n][2] for n in info}
        assert kinds["rail"] == pb.JOINT_PRISMATIC and kinds["gripper"] == pb.JOINT_FIXED
        assert kinds["shoulder"] == kinds["elbow"] == kinds["wrist"] == pb.JOINT_REVOLUTE
        assert kinds["finger_left"] == kinds["finger_right"] == pb.JOINT_PRISMATIC
        # (lower, upper, max force, max velocity) as configured.
        assert info["rail"][8:12] == pytest.approx((0.1, 1.9, params.rail_force, 0.8))
        assert info["shoulder"][8:10] == pytest.approx((-2.5, 2.5))
        assert info["elbow"][10] == pytest.approx(123.0)
        assert info["finger_left"][9] == pytest.approx(params.finger_open)
        assert info["rail"][13] == pytest.approx((0, 0, 1))  # joint axis: vertical
        # At zero joint angles the tip is l1 + l2 out along x, at the rail height.
        pb.resetJointState(body, info["rail"][0], 0.7, physicsClientId=c)
        tip = pb.getLinkState(
            body, info["gripper"][0], computeForwardKinematics=True, physicsClientId=c
        )[0]
        assert tip == pytest.approx((1.9, 2.0, 0.7))
    finally:
        pb.disconnect(c)


def test_ik_reaches_random_points_in_physics():
    rng = np.random.default_rng(0)
    home = np.array([0.0, 0.0, 1.0])
    r = rng.uniform(0.1, 0.9, 12)
    a = rng.uniform(-math.pi, math.pi, 12)
    pts = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0.3, 1.7, 12)])
    inst = Instance(homes=home[None], targets=pts)
    cfg = PhysicsConfig(reach_tolerance=0.005, dwell=0.1, eager_visuals=True)
    with PhysicsWorld(inst, cfg) as w:
        assert w.gripper_position(0) == pytest.approx(home, abs=1e-6)  # starts at its home
        for j in range(len(pts)):
            w.begin(0, j)
            (res,) = w.advance()
            assert not res.failed and res.reason == "picked" and res.end == w.time
            tip = pb.getLinkState(
                w.bodies[0], 6, computeForwardKinematics=True, physicsClientId=w.client
            )[0]
            assert np.linalg.norm(np.asarray(tip) - pts[j]) <= 0.005 + 1e-3  # the dwell holds
            assert w.joint_positions(0)["fingers"] < ScaraParams().finger_open
            if j == 5:
                assert w.render(32, 24).shape == (24, 32, 3)
        assert w.picked.all() and w.moving == []
        with pytest.raises(ValueError, match="already picked"):
            w.begin(0, 0)


def test_timeout_fails_and_puts_back():
    inst = Instance(homes=[[0.0, 0.0, 0.2]], targets=[[0.5, 0.3, 1.8]])
    with PhysicsWorld(inst, PhysicsConfig(move_timeout=0.5)) as w:
        w.begin(0, 0)
        (r,) = w.advance()
        assert r.failed and r.reason == "timeout" and r.other_arm is None
        assert r.end == pytest.approx(0.5, abs=2 * w.config.time_step)
        assert w.gripper_position(0) == pytest.approx([0.0, 0.0, 0.2], abs=1e-6)
        assert w.advance() == [] and w.advance(until=0.8) == [] and w.time >= 0.8 - 1e-9


def _crossing_instance() -> Instance:
    # Arm 0 (low) and arm 1 (high) both go to 0.8 m, to nearly the same place.
    homes = [[0.5, -0.3, 0.4], [0.5, -0.3, 1.2]]
    targets = [[0.45, 0.3, 0.8], [0.55, 0.3, 0.8], [0.5, 0.2, 0.3]]
    return Instance(homes=homes, targets=targets)


def test_collision_reported_and_arms_put_back():
    inst = _crossing_instance()
    cfg = PhysicsConfig(collision_penalty=0.5)
    with PhysicsWorld(inst, cfg) as w:
        start = [w.joint_positions(k) for k in range(2)]
        tips = [w.gripper_position(k) for k in range(2)]
        w.begin(0, 0)
        w.begin(1, 1)
        with pytest.raises(ValueError, match="already moving"):
            w.begin(0, 2)
        results = w.advance()
        assert sorted(r.arm for r in results) == [0, 1]
        by_arm = {r.arm: r for r in results}
        for k, other in ((0, 1), (1, 0)):
            r = by_arm[k]
            assert r.failed and r.reason == f"collision with arm_{other}" and r.other_arm == other
            assert r.target == k and r.start == 0.0 and r.end == w.time
            # Back at (and holding) the pose where the move began.
            assert w.gripper_position(k) == pytest.approx(tips[k], abs=2e-3)
            now = w.joint_positions(k)
            assert all(now[n] == pytest.approx(start[k][n], abs=2e-3) for n in now)
        contact = w.time - cfg.collision_penalty
        assert 0.0 < contact < 1.0  # they met on the way, then held for the penalty
        assert w.stats["collisions"] == 1 and w.stats["failed_moves"] == 2
        assert not w.picked.any()
        # The apples are still there: arm 0 takes its own now, alone.
        w.begin(0, 0)
        (r,) = w.advance()
        assert not r.failed and w.picked[0]


def test_collision_with_idle_arm_fails_only_the_mover():
    inst = _crossing_instance()
    with PhysicsWorld(inst) as w:
        w.begin(1, 1)  # arm 1 to 0.8 m
        (r,) = w.advance()
        assert not r.failed
        w.begin(0, 0)  # arm 0 up into idle arm 1
        (r,) = w.advance()
        assert r.arm == 0 and r.failed and r.other_arm == 1
        assert w.gripper_position(1) == pytest.approx(inst.targets[1], abs=0.011)


def test_tree_all_picked_by_sequential_driver(tree):
    z = tree.targets[:, 2]
    order = np.argsort(z, kind="stable")
    low, high = order[: len(order) // 2], order[len(order) // 2 :]
    with PhysicsWorld(tree) as w:
        assert w.reachable.all() and w.skeleton is not None
        results = []
        # Arm 1 first, upwards (it ends at the top), then arm 0 downwards.
        for arm, seq in ((1, high), (0, low[::-1])):
            for j in seq:
                w.begin(arm, int(j))
                results += w.advance()
        assert [r.failed for r in results] == [False] * tree.n_targets
        assert w.picked.all() and w.stats["collisions"] == 0
        dur = np.array([r.duration for r in results])
        assert np.all(dur >= w.dwell) and np.all(dur < w.dwell + 3.0)
        img = w.render(64, 48)
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0


def test_unreachable_apples_raise():
    homes = [[0.5, -0.3, 0.5], [0.5, -0.3, 1.0]]
    targets = [[0.5, 0.0, 0.5], [0.5, 1.5, 0.8], [0.5, 0.0, 2.5], [0.6, 0.0, 1.0]]
    inst = Instance(homes=homes, targets=targets)
    small = PhysicsConfig(robot=ScaraParams(l1=0.4, l2=0.4))
    with pytest.raises(HarvestError, match=r"apples \[1, 2\] are outside the workspace of every"):
        PhysicsWorld(inst, small)
    # Arm 0's rail stands at x = 0.4, arm 1's at 0.6: (-0.3, -0.3) is 0.7 m from the first,
    # 0.9 m from the second, and the arms reach 0.8 m.
    one = Instance(homes=homes, targets=[[0.5, 0.0, 0.5], [-0.3, -0.3, 0.8]])
    cfg = PhysicsConfig(robot=ScaraParams(l1=0.4, l2=0.4))
    with pytest.raises(HarvestError, match=r"apples \[1\] are outside the workspace of arm 1"):
        PhysicsWorld(one, cfg)
    with pytest.raises(HarvestError, match="arms 0 and 1 touch at their homes"):
        PhysicsWorld(Instance(homes=[[0.5, 0, 0.5], [0.5, 0, 0.53]], targets=[[0.5, 0.3, 1]]))
    loose = PhysicsConfig(robot=ScaraParams(l1=0.4, l2=0.4), require_all_reachable=False)
    with PhysicsWorld(one, loose) as w:
        assert w.reachable.tolist() == [[True, True], [True, False]]
        with pytest.raises(ValueError, match="outside the workspace of arm 1"):
            w.begin(1, 1)


def _scripted_run(inst: Instance) -> tuple[list[MoveResult], list[float]]:
    out: list[MoveResult] = []
    with PhysicsWorld(inst, PhysicsConfig(collision_penalty=0.3)) as w:
        w.begin(0, 0)
        w.begin(1, 1)  # a collision
        out += w.advance()
        w.begin(1, 1)
        out += w.advance(until=w.time + 0.37)  # stops part-way
        w.begin(0, 2)
        while w.moving:
            out += w.advance()
        w.begin(0, 0)
        out += w.advance()
        q = [v for k in range(2) for v in w.joint_positions(k).values()]
        return out, q + [w.time]


def test_two_runs_repeat_bit_for_bit():
    inst = _crossing_instance()
    a, qa = _scripted_run(inst)
    b, qb = _scripted_run(inst)
    assert len(a) == 5 and any(r.failed for r in a)
    assert a == b  # dataclass equality: the same floats, to the bit
    assert qa == qb


def test_calibrate_fits(tree):
    cal = calibrate(tree, moves=12, seed=3)
    assert len(cal.samples) == 12 and cal.failed == 0
    assert cal.velocity > 0 and cal.r2 > 0.5
    assert 0 < cal.mae < 0.5 and 0 < cal.mre < 0.5
    assert cal.predict(cal.distances).shape == cal.durations.shape
    again = calibrate(tree, moves=12, seed=3)
    assert again.velocity == cal.velocity and np.array_equal(again.durations, cal.durations)


def test_the_instance_margin_is_no_contact_distance(tree):
    # Contacts are touching links, whatever margin the rule keeps: two arms reaching over each
    # other a little more than their thickness apart in height do not touch, margin or not.
    gap = 2 * ScaraParams().carriage_size
    for margin in (0.0, gap):
        inst = Instance(tree.homes, tree.targets, tree.velocity, tree.grasp_time, margin)
        with PhysicsWorld(inst) as w:
            assert w.contact_distance == 0.0
            w.place_arm(0, (0.5, 0.3, 1.0))
            w.place_arm(1, (0.5, 0.3, 1.0 + gap))
            assert not w.arms_touch(0, 1)
            w.place_arm(1, (0.5, 0.3, 1.0))
            assert w.arms_touch(0, 1)
    with PhysicsWorld(tree, PhysicsConfig(contact_distance=gap)) as w:
        w.place_arm(0, (0.5, 0.3, 1.0))
        w.place_arm(1, (0.5, 0.3, 1.0 + gap))
        assert w.arms_touch(0, 1)
    with pytest.raises(ValueError, match="contact_distance"):
        PhysicsConfig(contact_distance=-1.0)


def test_fit_margin_covers_the_thickness_and_repeats(tree):
    fit = fit_margin(tree, encounters=40, seed=5)
    assert fit.encounters == 40 and 0 < fit.touching <= 40
    robot = ScaraParams()
    with PhysicsWorld(tree) as w:
        clearance = w.clearance
    # Links crossing touch up to the arm's thickness apart; nothing touches past the pre-filter.
    assert 2 * robot.link_radius - 1e-3 <= fit.touch < clearance
    assert fit.margin >= fit.safety * fit.touch and fit.margin - fit.safety * fit.touch < 1e-4
    assert fit_margin(tree, encounters=40, seed=5) == fit
    with pytest.raises(ValueError, match="encounters"):
        fit_margin(tree, encounters=0, seed=5)
