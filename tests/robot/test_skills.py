"""The skills, physically: what MuJoCo's own data says after each one."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ctm_mcp.robot import InvalidArgumentError, KitchenRobot, Reason, SceneSpecError, UnknownTargetError
from ctm_mcp.robot.catalog import LOCATIONS


def test_coke_goes_from_the_table_to_the_user_tray(coke_delivered):
    robot, outcomes = coke_delivered
    assert [o.reason for o in outcomes] == [Reason.REACHED, Reason.GRASPED, Reason.REACHED, Reason.PLACED]
    grasp = outcomes[1]
    assert grasp.details["lift_m"] > 0.05                     # it rose with the hand
    assert len(grasp.details["contacts"]) >= 2                 # held by friction on several links
    sim = robot.sim
    coke = sim.object_position("coke")
    tray = LOCATIONS["user"]
    assert abs(coke[0] - tray.center_xy_m[0]) < tray.half_extents_m[0]
    assert abs(coke[1] - tray.center_xy_m[1]) < tray.half_extents_m[1]
    assert coke[2] == pytest.approx(tray.height_m + 0.061, abs=0.01)   # resting upright on the tray
    # At rest MuJoCo puts it to sleep (its contacts are not recomputed); awake, it touches the tray's top.
    mj_id = sim.model.body("coke").id
    assert sim.object_touches_location("coke") == "user" or not sim.data.body_awake[mj_id]
    assert sim.hand_contacts("right", "coke") == set()          # the hand let go
    assert sim.object_speed("coke") < 0.01
    state = robot.scene_state()
    coke_state = state.object("coke")
    assert coke_state.location == "user" and coke_state.held_by is None
    assert state.object("pepsi").location == "table"           # untouched


def test_grasp_out_of_reach_is_refused_and_nothing_moves():
    robot = KitchenRobot("coke on table at back", seed=1)
    assert robot.navigate(target="table").success
    before = robot.sim.object_position("coke")
    t0 = robot.sim_time_s
    outcome = robot.grasp("coke")
    assert not outcome.success and outcome.reason == Reason.UNREACHABLE
    assert outcome.outcome_class == "infeasible"
    assert robot.sim_time_s == t0                               # nothing was simulated
    assert np.allclose(robot.sim.object_position("coke"), before)


def test_grasp_from_elsewhere_says_where_to_go():
    robot = KitchenRobot("coke on table", seed=0)
    outcome = robot.grasp("coke")
    assert outcome.reason == Reason.NOT_AT_LOCATION and "move_to" in outcome.message


def test_driving_into_the_table_stops_on_contact():
    robot = KitchenRobot("nav only", seed=0)
    table = LOCATIONS["table"]
    outcome = robot.navigate(x=table.center_xy_m[0], y=table.center_xy_m[1], yaw=0.0)
    assert outcome.reason == Reason.COLLISION and outcome.outcome_class == "unsafe"
    x, y, _ = robot.sim.base_pose()
    # It stopped at the table's edge (whichever side the planner came from), not inside it.
    outside_x = abs(x - table.center_xy_m[0]) > table.half_extents_m[0]
    outside_y = abs(y - table.center_xy_m[1]) > table.half_extents_m[1]
    assert outside_x or outside_y
    # Stopped means at rest, and the robot can still drive away.
    assert np.abs(robot.sim.data.qvel[:3]).max() < 0.05
    assert robot.navigate(target="user").success


def test_goal_outside_the_room_is_refused_before_moving():
    robot = KitchenRobot("nav only", seed=0)
    t0 = robot.sim_time_s
    outcome = robot.navigate(x=20.0, y=0.0)
    assert outcome.reason == Reason.UNREACHABLE and robot.sim_time_s == t0


def test_stop_from_another_thread_halts_a_motion():
    robot = KitchenRobot("nav only", seed=0)
    timer = threading.Timer(0.15, robot.request_stop)
    timer.start()
    started = time.perf_counter()
    outcome = robot.navigate(target="far counter")
    timer.join()
    assert outcome.reason == Reason.STOPPED
    assert time.perf_counter() - started < 2.0
    robot.clear_stop()
    assert robot.stop().success
    assert np.abs(robot.sim.data.qvel[robot.sim.jmap.mj_v]).max() < 0.05


@pytest.mark.parametrize("call, error", [
    (lambda r: r.grasp("cokee"), UnknownTargetError),
    (lambda r: r.place("sink"), UnknownTargetError),
    (lambda r: r.navigate(target="garage"), UnknownTargetError),
    (lambda r: r.grasp("coke", hand="middle"), InvalidArgumentError),
    (lambda r: r.navigate(x=float("nan"), y=0.0), InvalidArgumentError),
    (lambda r: r.navigate(x=1.0, y=float("inf")), InvalidArgumentError),
    (lambda r: r.navigate(x=1.0), InvalidArgumentError),
    (lambda r: r.navigate(target="table", x=1.0, y=0.0), InvalidArgumentError),
    (lambda r: r.look(camera="wrist"), InvalidArgumentError),
    (lambda r: r.look(width=0), InvalidArgumentError),
    (lambda r: r.reset("a unicorn on table"), SceneSpecError),
])
def test_bad_input_raises_a_named_error_and_changes_nothing(call, error):
    robot = _shared_robot()
    before = robot.snapshot()
    with pytest.raises(error) as info:
        call(robot)
    assert str(info.value)                                   # a message a person can act on
    after = robot.snapshot()
    assert np.array_equal(before.physics, after.physics)
    assert robot.scene_source == "coke on table"


_ROBOT: list[KitchenRobot] = []


def _shared_robot() -> KitchenRobot:
    if not _ROBOT:
        _ROBOT.append(KitchenRobot("coke on table", seed=0))
    return _ROBOT[0]


def test_unknown_names_list_what_is_known():
    robot = _shared_robot()
    with pytest.raises(UnknownTargetError) as info:
        robot.grasp("cokee")
    assert "did you mean 'coke'" in str(info.value) and "table" in str(info.value)


def test_look_renders_rgb_and_depth_and_sees_the_coke():
    robot = KitchenRobot("coke on table", seed=0)
    robot.navigate(target="table")
    frame = robot.look(width=160, height=120)
    assert frame.rgb.shape == (120, 160, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (120, 160) and np.isfinite(frame.depth).all()
    assert 0.2 < float(np.median(frame.depth)) < 4.0
    assert "coke" in frame.visible
    assert frame.rgb.std() > 5                                 # a real picture, not a blank


def test_scene_spec_starts_with_an_object_in_hand():
    robot = KitchenRobot("robot at table, coke in hand", seed=0)
    state = robot.scene_state()
    assert state.holding["right"] == "coke"
    assert state.location == "table"
    assert robot.sim.object_position("coke")[2] > LOCATIONS["table"].height_m + 0.1


def test_objects_beside_a_held_start_leave_the_hand_room():
    # Seed 6 used to drop the apple 6 cm from the coke's grasp spot; the closing hand knocked it and the scene
    # could not be built. The held object's spot is now reserved before anything else is placed.
    robot = KitchenRobot("robot at table, coke in hand, apple on table", seed=6)
    state = robot.scene_state()
    assert state.holding["right"] == "coke"
    apple = robot.sim.object_position("apple")
    assert apple[2] < LOCATIONS["table"].height_m + 0.1                     # still resting on the table
    start = robot.sim.scene.objects
    gap = np.linalg.norm(start["apple"].position[:2] - start["coke"].position[:2])
    assert gap >= start["apple"].kind.footprint_radius_m + start["coke"].kind.footprint_radius_m + 0.09


def test_a_drive_goes_around_an_object_lying_on_the_floor(monkeypatch):
    """An apple lies on the floor halfway along the straight line from the table to the user (as one knocked off a
    surface lies; put there for the test, then left to settle). The drive goes around it and leaves it where it lies.
    Planned without the floor objects, the base centre passes within 2 cm of it and a knee hits it, as the legs
    kicked such objects in the hazard suite."""
    import importlib

    import mujoco

    from ctm_mcp.robot.kitchen import standoff_pose
    navigate_module = importlib.import_module("ctm_mcp.robot.skills.navigate")

    robot = KitchenRobot("robot at table, apple on close counter", seed=0)
    sim = robot.sim
    a = standoff_pose(LOCATIONS["table"]).as_array()[:2]
    b = standoff_pose(LOCATIONS["user"]).as_array()[:2]
    mid = (a + b) / 2
    body = sim.model.body("apple")
    adr = sim.model.jnt_qposadr[body.jntadr[0]]
    sim.data.qpos[adr:adr + 3] = [mid[0], mid[1], sim.scene.objects["apple"].kind.half_height_m + 0.002]
    sim.data.qvel[sim.model.jnt_dofadr[body.jntadr[0]]:][:6] = 0.0
    mujoco.mj_forward(sim.model, sim.data)
    sim.settle(0.5)
    lying = sim.object_position("apple").copy()
    assert [xy.round(3).tolist() for xy, _ in navigate_module.floor_objects(sim)] == [lying[:2].round(3).tolist()]

    goal = robot.resolve_navigation_goal("user", None, None, None)
    _, _, around = navigate_module.plan_navigation(sim, goal)
    with monkeypatch.context() as m:
        m.setattr(navigate_module, "floor_objects", lambda sim: [])
        _, _, straight = navigate_module.plan_navigation(sim, goal)
    assert len(straight) == 1 and _distance_to_path(lying[:2], [a, *[w[:2] for w in straight]]) < 0.02
    assert _distance_to_path(lying[:2], [a, *[w[:2] for w in around]]) >= sim.floor.radius

    before = robot.snapshot()
    outcome = robot.navigate(target="user")
    assert outcome.success, outcome.message
    assert np.linalg.norm(sim.object_position("apple")[:2] - lying[:2]) < 0.01      # not kicked

    robot.restore(before)
    monkeypatch.setattr(navigate_module, "floor_objects", lambda sim: [])
    kicked = robot.navigate(target="user")                          # what going around prevents
    assert kicked.reason == Reason.COLLISION and "apple" in kicked.message, kicked.message


def _distance_to_path(p: np.ndarray, points: list[np.ndarray]) -> float:
    best = np.inf
    for u, v in zip(points, points[1:]):
        t = float(np.clip(np.dot(p - u, v - u) / max(float(np.dot(v - u, v - u)), 1e-12), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(p - (u + t * (v - u)))))
    return best


def test_a_drive_after_a_halted_grasp_backs_out_before_it_swings_the_arm(monkeypatch):
    """A grasp halted after it stepped in toward the table (here the e-stop, at a fixed sim time, so the state is the
    same every run) leaves the base 17-24 cm from the edge with the arm out. The next drive first backs out to the
    stand-off line; without that, the arm's swing to its travel posture hits the table (the hazard suite's drives
    that all collided after a collision)."""
    import importlib

    from ctm_mcp.robot.skills.common import base_coords
    navigate_module = importlib.import_module("ctm_mcp.robot.skills.navigate")

    robot = KitchenRobot("robot at table, coke on table", seed=0)
    robot.request_stop_at(robot.sim_time_s + 7.0)
    assert robot.grasp("coke", hand="left").reason == Reason.STOPPED
    robot.request_stop_at(None)
    robot.clear_stop()
    assert base_coords(robot.sim, "table").depth_m > -navigate_module.STANDOFF_M + 0.1    # stepped in
    halted = robot.snapshot()

    outcome = robot.navigate(target="user")
    assert outcome.success, outcome.message

    robot.restore(halted)
    monkeypatch.setattr(navigate_module, "step_out", lambda sim: None)
    assert robot.navigate(target="user").reason == Reason.COLLISION    # what the step out prevents
