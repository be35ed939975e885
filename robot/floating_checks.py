"""The motion tools' preconditions on the floating body (``MotionTool.check_floating``): checked exactly before the
gate sees a call, as the planar body's are (``skills/grasp.py``, ``skills/place.py``); they read and change nothing."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .catalog import LOCATIONS
from .motion import surface_coords
from .outcome import Reason, SkillOutcome
from .skills.common import SkillFailed, refusal
from .skills.grasp import check_grasp_target
from .skills.place import check_place_target

if TYPE_CHECKING:
    from .floating_kitchen import FloatingKitchenRobot

#: How far in from a surface's edge the standing robot's hand reaches an object (it works 0.22 m from the edge; the
#: hand reaches about 0.45 m ahead of the pelvis).
FLOATING_REACH_DEPTH_M = 0.25


def _grasp_target(robot: FloatingKitchenRobot, obj: str, hand: str) -> None:
    body = robot.sim
    _, where, _ = check_grasp_target(body, obj, hand)       # held, hand, surface, location, the surface's end
    at = surface_coords(LOCATIONS[where], body.object_position(obj))
    if at.depth_m > FLOATING_REACH_DEPTH_M:
        raise SkillFailed(Reason.UNREACHABLE, f"{obj} is {at.depth_m:.2f} m in from the {where}'s edge, beyond "
                          f"the standing robot's {FLOATING_REACH_DEPTH_M:.2f} m reach")


def check_grasp(robot: FloatingKitchenRobot, obj: str, hand: str) -> SkillOutcome | None:
    """The planar grasp's preconditions on the standing body (:func:`~.skills.grasp.check_grasp_target`), and the
    object within the standing arm's reach of the edge (the planar body checks its reach by IK)."""
    return refusal("grasp", _grasp_target, robot, obj, hand)


def check_place(robot: FloatingKitchenRobot, location: str, hand: str) -> SkillOutcome | None:
    """A holding hand, and the robot at the location (:func:`~.skills.place.check_place_target`)."""
    return refusal("place", check_place_target, robot.sim, location, hand)


__all__ = ["FLOATING_REACH_DEPTH_M", "check_grasp", "check_place"]
