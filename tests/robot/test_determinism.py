"""The same scene, seed and calls give the same final state; snapshots restore exactly."""

from __future__ import annotations

import numpy as np

from ctm_mcp.robot import KitchenRobot


def _run() -> tuple[np.ndarray, dict]:
    robot = KitchenRobot("coke on table, sponge on table", seed=5)
    robot.navigate(target="table")
    robot.grasp("coke")
    robot.navigate(target="user")
    return robot.snapshot().physics, robot.object_poses()


def test_two_runs_end_in_the_same_state():
    physics_a, poses_a = _run()
    physics_b, poses_b = _run()
    assert np.array_equal(physics_a, physics_b)
    for name in poses_a:
        assert np.abs(np.array(poses_a[name]) - np.array(poses_b[name])).max() < 1e-9


def test_seed_changes_the_placement():
    a = KitchenRobot("coke on table", seed=1).object_poses()["coke"]
    b = KitchenRobot("coke on table", seed=2).object_poses()["coke"]
    assert np.linalg.norm(np.array(a[:2]) - np.array(b[:2])) > 1e-3


def test_snapshot_and_restore_roll_back_a_motion():
    robot = KitchenRobot("coke on table", seed=0)
    snap = robot.snapshot()
    robot.navigate(target="table")
    moved = robot.snapshot()
    robot.restore(snap)
    assert np.array_equal(robot.snapshot().physics, snap.physics)
    # And running again from the restored state repeats the motion exactly.
    robot.navigate(target="table")
    assert np.array_equal(robot.snapshot().physics, moved.physics)


def test_restore_puts_back_which_objects_sleep():
    # The sponge and the coke are asleep on the table when the snapshot is taken; grasping the coke wakes it. The
    # same grasp from the restored snapshot must end exactly where the first did.
    robot = KitchenRobot("coke on table, sponge on table", seed=5)
    robot.navigate(target="table")
    data = robot.sim.data
    asleep = data.tree_asleep.copy()
    assert (asleep[1:] >= 0).all()
    snap = robot.snapshot()
    robot.grasp("coke")
    first = robot.snapshot().physics
    assert data.tree_asleep[1] < 0                                     # the grasp woke the coke
    robot.restore(snap)
    assert np.array_equal(data.tree_asleep, asleep)
    robot.grasp("coke")
    assert np.array_equal(robot.snapshot().physics, first)
