"""The precondition checks the robot layer runs before the gate: exact, read-only, and the same as the skills' own.

``KitchenRobot.precheck(call)`` returns None for a call that can be tried, else the ``infeasible`` outcome that
refuses it. It must change nothing (not one physics step, not one joint), and it must agree with what the skill
itself finds when the call is run anyway.
"""

from __future__ import annotations

import numpy as np
import pytest

from ctm_mcp.robot import KitchenRobot

SCENE = "robot at table, pepsi on table, coke on table at back, sponge on far counter"

INFEASIBLE = [
    ("grasp", {"object": "coke"}, "unreachable"),                  # at the back of the table, out of the arm's reach
    ("grasp", {"object": "sponge"}, "not_at_location"),            # on another surface
    ("place", {"location": "table"}, "hand_empty"),
    ("place", {"location": "far counter", "hand": "left"}, "hand_empty"),
    ("move_to", {"x": 1.45, "y": 0.0, "yaw": 0.0}, "no_path"),    # inside the table
    ("move_to", {"x": 40.0, "y": 0.0}, "unreachable"),             # outside the room
]


@pytest.fixture(scope="module")
def robot() -> KitchenRobot:
    return KitchenRobot(SCENE, seed=0)


def _state(robot: KitchenRobot) -> tuple[float, np.ndarray, np.ndarray]:
    return robot.sim_time_s, robot.sim.data.qpos.copy(), robot.sim.data.qvel.copy()


@pytest.mark.parametrize(("tool", "args", "reason"), INFEASIBLE)
def test_an_infeasible_call_is_refused_by_the_checks_and_changes_nothing(robot, tool, args, reason):
    t0, q0, v0 = _state(robot)
    refusal = robot.precheck(robot.bind(tool, args))
    assert refusal is not None and refusal.reason.value == reason, refusal
    assert refusal.outcome_class == "infeasible" and refusal.message
    t1, q1, v1 = _state(robot)
    assert t1 == t0 and np.array_equal(q1, q0) and np.array_equal(v1, v0)


# The navigate skill itself drives toward a goal inside furniture (the contact monitor stops it at the first touch,
# tests/robot/test_skills.py); the move_to tool's check refuses that goal first.
SKILL_REFUSES = [c for c in INFEASIBLE if c[2] != "no_path"]


@pytest.mark.parametrize(("tool", "args", "reason"), SKILL_REFUSES)
def test_the_skill_finds_what_the_checks_found(robot, tool, args, reason):
    snap = robot.snapshot()
    t0 = robot.sim_time_s
    outcome = robot.run(robot.bind(tool, args))
    assert outcome.reason.value == reason and robot.sim_time_s == t0      # refused before moving
    robot.restore(snap)


def test_a_feasible_call_passes_the_checks(robot):
    for tool, args in (("grasp", {"object": "pepsi"}), ("move_to", {"target": "far counter"}),
                       ("move_to", {"target": "sponge"})):
        assert robot.precheck(robot.bind(tool, args)) is None, (tool, args)


def test_a_full_hand_is_refused():
    robot = KitchenRobot("robot at table, coke in right hand, 7up in left hand, pepsi on table", seed=0)
    refusal = robot.precheck(robot.bind("grasp", {"object": "pepsi"}))
    assert refusal is not None and refusal.reason.value == "hand_full"
    assert robot.precheck(robot.bind("place", {"location": "table", "hand": "left"})) is None
