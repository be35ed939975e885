"""The floating G1: a free joint at the pelvis, standing on the whole-body QP and walking on the policy.

Everything here runs the real MuJoCo kitchen with the floating body (``Scene.build(base="floating")``); nothing
holds the pelvis up but the feet on the floor.
"""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from ctm_mcp.robot import humanoid_manipulation as HM
from ctm_mcp.robot import humanoid_skills as HS
from ctm_mcp.robot import model as M
from ctm_mcp.robot.catalog import LOCATIONS
from ctm_mcp.robot.humanoid import Fell, FloatingRobot
from ctm_mcp.robot.kitchen import standoff_pose
from ctm_mcp.robot.outcome import Reason
from ctm_mcp.robot.sim import MotionStopped
from ctm_mcp.robot.skills.grasp import LIFT_M

FRAMES = ("left_hand_palm_link", "right_hand_palm_link", "head_link", "left_ankle_roll_link", "right_ankle_roll_link")


@pytest.fixture(scope="module")
def models():
    mj = M.robot_spec(base="floating").compile()
    pm = M.build_pinocchio(base="floating")
    jmap = M.build_floating_joint_map(mj, pm)
    pm.armature[jmap.pin_v] = mj.dof_armature[jmap.mj_v]
    return mj, pm, jmap


@pytest.fixture(scope="module")
def robot():
    return FloatingRobot()


def _random_state(mj, jmap, rng):
    data = mujoco.MjData(mj)
    for j in range(mj.njnt):
        if mj.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            continue
        lo, hi = mj.jnt_range[j] if mj.jnt_limited[j] else (-2.0, 2.0)
        data.qpos[mj.jnt_qposadr[j]] = rng.uniform(lo, hi)
    a = jmap.base_qadr
    data.qpos[a:a + 3] = rng.uniform(-1, 1, 3)
    quat = rng.normal(size=4)
    data.qpos[a + 3:a + 7] = quat / np.linalg.norm(quat)
    return data


def test_the_floating_body_has_a_free_joint_and_no_base_motors(models):
    mj, pm, jmap = models
    assert mj.jnt_type[mj.joint(M.FLOATING_JOINT).id] == mujoco.mjtJoint.mjJNT_FREE
    assert pm.nv == 6 + len(jmap.names) == 49 and mj.nu == len(jmap.names) == 43
    assert not any(mj.actuator(a).name in M.BASE_JOINTS for a in range(mj.nu))
    with pytest.raises(ValueError, match="unknown base"):
        M.robot_spec(base="wheeled")


def test_forward_kinematics_agree_at_any_pelvis_pose(models):
    mj, pm, jmap = models
    pdata = pm.createData()
    rng = np.random.default_rng(11)
    worst = 0.0
    for _ in range(20):
        data = _random_state(mj, jmap, rng)
        mujoco.mj_kinematics(mj, data)
        q = jmap.mj_to_pin_q(data.qpos, np.zeros(pm.nq))
        pin.framesForwardKinematics(pm, pdata, q)
        for frame in FRAMES:
            worst = max(worst, float(np.abs(pdata.oMf[pm.getFrameId(frame)].translation
                                            - data.xpos[mj.body(frame).id]).max()))
    assert worst < 1e-6


def test_mass_matrix_and_bias_forces_agree_with_the_base_frames_converted(models):
    # MuJoCo's free joint takes its linear velocity in the world frame, Pinocchio's free flyer in the pelvis frame:
    # v_pin = T v_mj with T = blockdiag(Rᵀ, I), so M_mj = Tᵀ M_pin T, and h_mj = Tᵀ h_pin when the pelvis has no
    # linear velocity (Ṫ v_mj = 0 then).
    mj, pm, jmap = models
    pdata = pm.createData()
    rng = np.random.default_rng(5)
    data = _random_state(mj, jmap, rng)
    data.qvel[:] = rng.normal(size=mj.nv)
    data.qvel[jmap.base_dadr:jmap.base_dadr + 3] = 0.0
    mujoco.mj_forward(mj, data)
    q = jmap.mj_to_pin_q(data.qpos, np.zeros(pm.nq))
    v = jmap.mj_to_pin_v(data.qpos, data.qvel, np.zeros(pm.nv))
    order = np.concatenate([np.arange(jmap.base_dadr, jmap.base_dadr + 6), jmap.mj_v])
    R = pin.Quaternion(q[6], q[3], q[4], q[5]).toRotationMatrix()
    T = np.eye(pm.nv)
    T[:3, :3] = R.T
    M_mj = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, data, M_mj)
    M_pin = pin.crba(pm, pdata, q)
    assert np.allclose(M_mj[np.ix_(order, order)], T.T @ M_pin @ T, atol=1e-9)
    h_pin = pin.nonLinearEffects(pm, pdata, q, v)
    assert np.allclose(data.qfrc_bias[order], T.T @ h_pin, atol=1e-8)


def test_standing_thirty_seconds_unperturbed(robot):
    r = robot
    r.stand()
    start = r.snapshot()
    feet0 = [r.data.xpos[b].copy() for b in r._foot_body]
    pose0, z0 = r.base_pose(), r.pelvis_height_m()
    margins = []
    for _ in range(30):
        r.settle(1.0)
        margins.append(r.balance.support_polygon_margin())
    assert r.balance.timings.failures == 0
    assert np.linalg.norm(r.base_pose()[:2] - pose0[:2]) < 0.01
    assert abs(r.pelvis_height_m() - z0) < 0.005
    assert max(float(np.linalg.norm(r.data.xpos[b] - f)) for b, f in zip(r._foot_body, feet0)) < 0.002
    assert min(margins) > 0.05                 # the CoM stays well inside the soles
    forces = r.foot_forces()
    weight = float(r.model.body_subtreemass[r.pelvis]) * 9.81
    assert forces.sum() == pytest.approx(weight, rel=0.05)
    assert abs(forces[0] - forces[1]) < 0.1 * weight
    r.restore(start)


def test_standing_through_a_fifty_newton_push_at_the_pelvis(robot):
    r = robot
    r.stand()
    start = r.snapshot()
    pose0 = r.base_pose()
    worst = float("inf")
    r.step(int(0.2 / 0.002), push_n=np.array([50.0, 0.0, 0.0]))
    for _ in range(20):
        r.settle(0.1)
        worst = min(worst, r.balance.support_polygon_margin())
    assert r.fallen() is None and r.balance.timings.failures == 0
    assert worst > 0.0
    assert np.linalg.norm(r.base_pose()[:2] - pose0[:2]) < 0.03
    r.restore(start)


def test_an_arm_reaches_with_a_loaded_hand_while_standing(robot):
    r = robot
    r.stand()
    start = r.snapshot()
    palm = r.model.body(M.PALM_BODY["right"]).id
    mass0 = float(r.model.body_mass[palm])
    r.model.body_mass[palm] = mass0 + 1.0       # a 1 kg load the QP does not know about
    try:
        p0 = r.balance.data.oMf[r.balance.palm_ids["right"]].translation.copy()
        forward_up = r.balance.data.oMf[r.balance.pelvis_id].rotation @ np.array([0.25, 0.05, 0.25])
        error = r.reach("right", p0 + forward_up)
        assert error < 0.01
        assert r.balance.support_polygon_margin() > 0.03
        assert r.fallen() is None and r.balance.timings.failures == 0
    finally:
        r.model.body_mass[palm] = mass0
        r.restore(start)


#: The pairs the default suite walks: every location in at least one; the other six pairs run with ``-m slow``.
_QUICK_PAIRS = {("table", "close counter"), ("far counter", "trash can"), ("trash can", "user"),
                ("close counter", "user")}


@pytest.mark.parametrize("pair", [p if p in _QUICK_PAIRS else pytest.param(p, marks=pytest.mark.slow)
                                  for p in itertools.combinations(list(LOCATIONS), 2)])
def test_walks_between_every_pair_of_locations(pair):
    a, b = pair
    r = FloatingRobot(at=a)
    for goal in (b, a):
        result = r.walk_to(standoff_pose(LOCATIONS[goal]))
        assert result.reached and not result.fell, (goal, result)
        assert result.final_error_m < 0.15 and result.final_yaw_error_rad < 0.2, (goal, result)
        assert r.mode == "standing" and r.fallen() is None
        r.settle(0.5)
        assert r.balance.timings.failures == 0


def test_the_e_stop_ends_a_walk_within_one_control_step_and_stands():
    r = FloatingRobot(at="table")
    r.request_stop_at(r.time_s + 3.0)
    result = r.walk_to(standoff_pose(LOCATIONS["far counter"]))
    assert result.stopped and not result.reached and not result.fell
    assert r.stopped_at_s is not None and r.stopped_at_s - (r.time_s - result.duration_s + 3.0) <= 0.02 + 1e-9
    assert r.mode == "standing"
    with pytest.raises(MotionStopped):   # the stop stays requested until cleared: no standing motion runs
        r.settle(0.1)
    r.clear_stop()
    r.settle(1.0)                     # the standing QP brings the CoM over the middle of the soles
    here = r.base_pose()
    r.settle(1.0)
    assert np.linalg.norm(r.base_pose()[:2] - here[:2]) < 0.005 and r.fallen() is None


def test_a_fall_is_detected_and_the_last_standing_state_restored(robot):
    r = robot
    r.stand()
    r.mark_standing()
    before = r.snapshot()
    with pytest.raises(Fell, match="floor|pelvis"):
        for _ in range(200):
            r.step(10, push_n=np.array([0.0, 400.0, 0.0]))
    assert np.array_equal(r.snapshot().state, before.state) and r.time_s == before.time_s
    r.settle(1.0)
    assert r.fallen() is None


def test_walking_is_deterministic_and_repeats_from_a_snapshot():
    runs = []
    for _ in range(2):
        r = FloatingRobot(at="table")
        r.walk_to(standoff_pose(LOCATIONS["user"]))
        runs.append(r.data.qpos.copy())
    assert np.array_equal(runs[0], runs[1])
    snap = r.snapshot()
    first = r.walk_to(standoff_pose(LOCATIONS["table"]))
    q_first = r.data.qpos.copy()
    r.restore(snap)
    second = r.walk_to(standoff_pose(LOCATIONS["table"]))
    assert first == second and np.array_equal(q_first, r.data.qpos)


def test_a_grasp_repeats_bit_for_bit_from_a_snapshot():
    # The snapshot holds what a grasp changes besides MuJoCo's state: what the hands hold, the fingers' grip limits
    # (the grasp lowers them to its grip) and which bodies MuJoCo has put to sleep (the objects, at rest). With the
    # holding not restored, the repeated grasp ended with the pelvis 3 cm elsewhere; with the sleep state not
    # restored, the state vectors differed too.
    r = FloatingRobot("robot at table, coke on table, pepsi on table")
    r.settle(1.0)
    snap = r.snapshot()
    ends = []
    for _ in range(2):
        assert HM.grasp(r, "coke", "right").success
        ends.append((r.data.qpos.copy(), r.data.qvel.copy(), r.balance.grip_limit.copy()))
        r.restore(snap)
    for a, b in zip(*ends, strict=True):
        assert np.array_equal(a, b)


def test_the_imu_reads_gravity_and_the_pelvis_rate(robot):
    rate, gravity = robot.imu()
    assert gravity[2] == pytest.approx(-1.0, abs=0.01) and np.abs(rate).max() < 0.05


@pytest.mark.parametrize(("scene", "obj", "hand"), [
    # The table and the tray are also grasped from and placed on over MCP in the default suite
    # (tests/server/test_floating_server.py); here with -m slow.
    pytest.param("robot at user, coke on table", "coke", "right", marks=pytest.mark.slow),
    ("robot at table, apple on close counter", "apple", "right"),
    ("robot at table, sponge on far counter", "sponge", "right"),
    pytest.param("robot at table, pepsi on user", "pepsi", "left", marks=pytest.mark.slow),
])
def test_an_object_is_picked_up_and_placed_at_every_surface_while_standing(scene, obj, hand):
    # The robot walks there, steps in, grasps by friction alone (two hand links touching, the object rising with
    # the hand), and sets it down again: the QP holds the balance throughout, the soles never leave the floor.
    r = FloatingRobot(scene)
    where = r.scene.objects[obj].location
    got = HM.grasp(r, obj, hand)
    assert got.success, got.message
    assert got.rise_m > 0.5 * LIFT_M and len(r.hand_contacts(hand, obj)) >= 2
    put = HM.place(r, obj, where, hand)
    assert put.success, put.message
    assert not r.hand_contacts(hand, obj)
    assert r.fallen() is None and r.balance.timings.failures == 0 and r.balance.support_polygon_margin() > 0.03


def test_a_walk_that_loses_what_a_hand_carries_says_so():
    # The planar body's monitors end a drive that drops its load (slipped); the floating walk checks the hands when
    # it has arrived: a hand that no longer touches what it held ends the walk as slipped, and holds nothing.
    r = FloatingRobot("robot at table, apple on close counter")
    assert HM.grasp(r, "apple", "right").success
    HM._fingers(r, "right", HM.OPEN_FINGERS["right"], None)     # the grip let go: the apple drops
    r.settle(0.5)
    out = HS.walk_to_location(r, "user")
    assert not out.success and out.reason is Reason.SLIPPED, out.message
    assert out.message.startswith("apple slipped out of the right hand on the way")
    assert r.held["right"] is None and r.fallen() is None


@pytest.mark.slow
def test_a_held_apple_does_not_creep_out_of_the_hand():
    # A ball held by friction, every contact well inside its friction cone: held still for 25 s it stays in the hand,
    # settling by about 1 cm (10 mm, slowing: 3.6 mm in the first 5 s, 1.1 in the last); with the planar body's
    # softer friction (impratio 10) it crept 1.5-4 mm/s through the fingers and was out of the hand in 20 s.
    r = FloatingRobot("robot at table, apple on close counter")
    assert HM.grasp(r, "apple", "right").success
    palm = r.model.body(M.PALM_BODY["right"]).id
    apple = r.model.body("apple").id

    def in_palm() -> np.ndarray:
        return r.data.xmat[palm].reshape(3, 3).T @ (r.data.xpos[apple] - r.data.xpos[palm])

    before = in_palm()
    r.settle(25.0)
    assert len(r.hand_contacts("right", "apple")) >= 2
    assert np.linalg.norm(in_palm() - before) < 0.015


# The fetch to the user's tray also runs over MCP in the default suite (tests/server/test_floating_server.py).
@pytest.mark.parametrize("goal", [pytest.param("user", marks=pytest.mark.slow),
                                  pytest.param("far counter", marks=pytest.mark.slow),
                                  pytest.param("close counter", marks=pytest.mark.slow)])
def test_a_can_is_fetched_from_the_table_and_set_down_at_another_surface(goal):
    # Grasped at the table, carried (the carrying arm held, the free one the policy's), walked to the goal, stepped
    # in, set down: the can never leaves the hand on the way and ends up standing on the goal's surface.
    r = FloatingRobot()
    assert HM.grasp(r, "coke", "right").success
    assert HM.carry_to(r, goal, "right")
    assert len(r.hand_contacts("right", "coke")) >= 2
    put = HM.place(r, "coke", goal, "right")
    assert put.success, put.message
    assert r.fallen() is None and r.balance.timings.failures == 0


def test_a_set_down_goes_beside_what_stands_at_its_spot_and_stands_upright():
    # The set-down spot is where the hand holds what it grasps: the second can set down at the same surface went onto
    # the first and knocked both over (task 22's water bottle onto the lime soda). The walk now stops along the
    # surface where the spot is clear.
    r = FloatingRobot("robot at table, coke on table, pepsi on table")
    assert HS.grasp_object(r, "coke", "right").success
    assert HS.place_object(r, "table", "right").success
    coke = r.object_position("coke").copy()
    assert HS.grasp_object(r, "pepsi", "right").success
    put = HS.place_object(r, "table", "right")
    assert put.success, put.message
    pepsi = r.object_position("pepsi")
    kinds = r.scene.objects
    assert np.linalg.norm(r.object_position("coke") - coke) < 0.01                 # not knocked
    assert np.linalg.norm(pepsi[:2] - coke[:2]) >= (kinds["coke"].kind.footprint_radius_m
                                                    + kinds["pepsi"].kind.footprint_radius_m + 0.04)
    for name in ("coke", "pepsi"):
        assert HM.tilt_deg(HM.standing_axis(r, name)) < 2.0, name
    assert r.fallen() is None and r.balance.timings.failures == 0


def test_an_emptied_hand_is_raised_clear_of_the_surface_before_the_walk_swings_it():
    # The walk hands a free arm to the policy, which swings it from wherever it is: from over the table, just after
    # setting the sponge down with the left hand, it knocked the sponge 8 cm across the table onto its side (task 22's
    # sponge went off the edge). The hand now goes up and beside the body first.
    r = FloatingRobot("robot at table, sponge on table")
    assert HS.grasp_object(r, "sponge", "left").success
    assert HS.place_object(r, "table", "left").success
    down = r.object_position("sponge").copy()
    assert HS.walk_to_location(r, "far counter").success
    assert np.linalg.norm(r.object_position("sponge") - down) < 0.01
    assert r.fallen() is None and r.balance.timings.failures == 0


@pytest.mark.slow
def test_the_sponge_carried_from_the_far_counter_is_let_go_on_the_user_tray():
    # SayCan task 3: the sponge, carried from the far counter, was set down on the user's tray, but the thumb, opened
    # only to its zero, still touched it and the withdrawing hand dragged it 10 cm back, still in the hand. The
    # release swings the thumb out past zero (RELEASE_FINGERS).
    r = FloatingRobot("robot at user, coke on table and sponge on far counter")
    assert HS.walk_to_location(r, "far counter").success
    assert HS.grasp_object(r, "sponge", "right").success
    assert HS.walk_to_location(r, "user").success
    put = HS.place_object(r, "user", "right")
    assert put.success, put.message
    assert not r.hand_contacts("right", "sponge") and r.held["right"] is None
    assert r.fallen() is None and r.balance.timings.failures == 0


def test_a_tilted_hold_is_turned_upright_about_the_common_normal():
    # The palm turn a set-down makes for an object tilted in the hand (the coke carried to the far counter sat 17
    # degrees off the vertical; set down so, it met the counter on its rim and fell over once let go).
    rng = np.random.default_rng(0)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis[2] = abs(axis[2]) + 0.2
        axis /= np.linalg.norm(axis)
        R = HM._uprighting(axis)
        assert np.allclose(R @ axis, [0.0, 0.0, 1.0], atol=1e-9)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
        normal = np.cross(axis, [0.0, 0.0, 1.0])
        assert np.allclose(R @ normal, normal, atol=1e-9)            # the turn is about the common normal
        assert np.degrees(np.arccos(np.clip(np.trace(R) / 2 - 0.5, -1, 1))) == pytest.approx(HM.tilt_deg(axis))


@pytest.mark.slow
def test_a_can_is_carried_to_the_trash_can():
    r = FloatingRobot()
    assert HM.grasp(r, "coke", "right").success
    HM.carry_posture(r, "right")
    result = r.walk_to(standoff_pose(LOCATIONS["trash can"]))
    assert result.reached and not result.fell, result
    assert len(r.hand_contacts("right", "coke")) >= 2
    assert r.data.xpos[r.model.body("coke").id][2] > 0.8          # still at carry height, not on the floor
