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
