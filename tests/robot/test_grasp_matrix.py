"""Every object kind can be picked up and set down again at every surface (slow: about four minutes)."""

from __future__ import annotations

import pytest

from ctm_mcp.robot import KitchenRobot, Reason
from ctm_mcp.robot.catalog import OBJECT_KINDS

SURFACES = ("table", "close counter", "far counter", "user")


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(OBJECT_KINDS))
def test_pick_and_place_every_kind_on_every_surface(kind):
    for location in SURFACES:
        robot = KitchenRobot(f"robot at {location}, {kind} on {location}", seed=0)
        name = robot.sim.object_names[0]
        grasp = robot.grasp(name)
        assert grasp.reason == Reason.GRASPED, (location, grasp.message)
        place = robot.place(location)
        assert place.reason == Reason.PLACED, (location, place.message)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["coke", "jalapeno chips", "apple"])
def test_throw_away_into_the_trash_can(kind):
    robot = KitchenRobot(f"robot at close counter, {kind} on close counter", seed=0)
    assert robot.grasp(robot.sim.object_names[0]).success
    assert robot.navigate(target="trash can").success
    outcome = robot.place("trash can")
    assert outcome.reason == Reason.PLACED, outcome.message
