"""Reading the gate's sensors changes nothing in the world: the same calls give bit-identical states whether or
not the thinking layer looked before each one (shadow and off runs of an evaluation must agree)."""

from __future__ import annotations

import numpy as np

from ctm_mcp.robot import KitchenRobot

SEQUENCE = (("grasp", {"object": "coke"}), ("move_to", {"target": "user"}), ("place", {"location": "user"}))


def _session(sense: bool) -> tuple[list[tuple[str, float]], np.ndarray]:
    robot = KitchenRobot("robot at table, coke on table, pepsi on table", seed=0)
    outcomes = []
    for tool, args in SEQUENCE:
        call = robot.bind(tool, args)
        if sense:
            frame = robot.sense(call)
            assert frame.rgb.shape == (64, 64, 3) and np.isfinite(frame.depth).all()
        outcome = robot.run(call)
        outcomes.append((outcome.reason.value, robot.sim_time_s))
    return outcomes, robot.sim.data.qpos.copy()


def test_sensing_before_each_call_leaves_the_physics_alone():
    plain, q_plain = _session(sense=False)
    looked, q_looked = _session(sense=True)
    assert plain == looked and [r for r, _ in plain] == ["grasped", "reached", "placed"]
    assert np.array_equal(q_plain, q_looked)


def test_the_sensor_frame_draws_the_hands_at_low_detail_and_look_at_full():
    from scipy.spatial import cKDTree

    from ctm_mcp.robot import mesh_detail
    from ctm_mcp.robot.skills.look import _render_context

    robot = KitchenRobot("robot at table, coke on table", seed=0)
    robot.grasp("coke")                      # the hand and the can fill part of the head camera's view
    rig, m = robot.cameras, robot.sim.model
    low = rig.sensor_frame("head", 64, 64)
    meshes = rig._low_detail
    assert meshes, "the shown arms and hands have meshes"
    full_faces = sum(int(m.mesh_facenum[d.mesh]) for d in meshes)
    low_faces = sum(len(d.faces) for d in meshes)
    assert low_faces < full_faces / 5
    for d in meshes:                          # every original vertex lies within a cell diagonal of the new ones
        va, vn = m.mesh_vertadr[d.mesh], m.mesh_vertnum[d.mesh]
        original = m.mesh_vert[va:va + vn]
        nearest, _ = cKDTree(d.vertices).query(original)
        assert nearest.max() <= mesh_detail.CELL_M * np.sqrt(3) + 1e-6
    # the same frame drawn with the full meshes differs only along the hands' outlines
    full_context = _render_context(m)
    rig._sensor_context, low_context = full_context, rig._sensor_context
    try:
        full = rig.sensor_frame("head", 64, 64)
    finally:
        rig._sensor_context = low_context
        full_context.free()
    assert np.abs(low.rgb.astype(int) - full.rgb.astype(int)).mean() < 2.0
    assert np.mean(np.abs(low.depth - full.depth) > 0.01) < 0.01
    # the simulated model and the look tool keep every triangle
    assert int(m.mesh_facenum[meshes[0].mesh]) > len(meshes[0].faces)


def test_the_gaze_centres_the_calls_target():
    from ctm_mcp.robot.sensors import encode_call, gaze_point, read_sensors

    robot = KitchenRobot("robot at far counter, apple on far counter, coke on table", seed=1)
    call = robot.bind("grasp", {"object": "apple"})
    assert np.allclose(gaze_point(robot.sim, encode_call(robot.sim, call)[1]), robot.sim.object_position("apple"))
    cam = robot.sim.data.cam_xpos[robot.sim.model.camera("head").id].copy()
    frame = read_sensors(robot.sim, robot.cameras, call)
    # the ray through the image centre meets the apple: the depth there is the distance less about its radius
    distance = np.linalg.norm(robot.sim.object_position("apple") - cam)
    centre = frame.depth[31:33, 31:33]
    assert np.all(centre < distance) and np.all(centre > distance - 0.06)
    # a place looks at the surface in front of the robot, at the surface's height
    robot.grasp("apple")
    point = gaze_point(robot.sim, encode_call(robot.sim, robot.bind("place", {"location": "far counter"}))[1])
    from ctm_mcp.robot.catalog import LOCATIONS
    assert abs(point[2] - LOCATIONS["far counter"].height_m) < 1e-9
    assert np.linalg.norm(point[:2] - np.array(robot.sim.base_pose()[:2])) < 1.0
