"""Shared robots for the robot-layer tests: building a kitchen costs about a second, a grasp a few."""

from __future__ import annotations

import pytest

from ctm_mcp.robot import KitchenRobot


@pytest.fixture(scope="module")
def coke_delivered() -> tuple[KitchenRobot, list]:
    """A robot that has carried the coke from the table to the user's tray, with the outcome of each skill."""
    robot = KitchenRobot("coke on table, pepsi on table", seed=0)
    outcomes = [
        robot.navigate(target="table"),
        robot.grasp("coke"),
        robot.navigate(target="user"),
        robot.place("user"),
    ]
    return robot, outcomes
