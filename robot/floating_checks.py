"""The motion tools' preconditions on the floating body (``MotionTool.check_floating``): checked exactly before the
gate sees a call, as the planar body's are (``skills/grasp.py``, ``skills/place.py``); they read and change nothing."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from .catalog import LOCATIONS
from .motion import location_of_base, surface_coords
from .outcome import Reason, SkillOutcome
from .skills.common import free_hand, holding_hand, lateral_limit, object_location
from .skills.grasp import grasp_base_lateral

if TYPE_CHECKING:
    from .floating_kitchen import FloatingKitchenRobot

#: How far in from a surface's edge the standing robot's hand reaches an object (it works 0.22 m from the edge; the
#: hand reaches about 0.45 m ahead of the pelvis).
FLOATING_REACH_DEPTH_M = 0.25


class _Refused(Exception):
    def __init__(self, reason: Reason, message: str) -> None:
        super().__init__(message)
        self.reason, self.message = reason, message


def refuse(skill: str, check: Callable[[], None]) -> SkillOutcome | None:
    try:
        check()
    except _Refused as exc:
        return SkillOutcome(skill, False, exc.reason, exc.message)
    return None


def check_grasp(robot: FloatingKitchenRobot, obj: str, hand: str) -> SkillOutcome | None:
    """The planar grasp's preconditions on the standing body: the object not held, a free hand, the object on a
    surface (not in the bin) within reach of its edge, the robot at that location."""
    body = robot.sim

    def check() -> None:
        if obj in body.held.values():
            which = next(h for h, o in body.held.items() if o == obj)
            raise _Refused(Reason.ALREADY_HELD, f"{obj} is already in the {which} hand")
        chosen = free_hand(body, hand)
        if chosen is None:
            raise _Refused(Reason.HAND_FULL, f"the {hand} hand is full; place what it holds first"
                           if hand != "auto" else "both hands are full; place something first")
        where = object_location(body, obj)
        if where is None:
            raise _Refused(Reason.UNREACHABLE, f"{obj} is not on any surface the robot can reach")
        loc = LOCATIONS[where]
        if loc.is_bin:
            raise _Refused(Reason.UNREACHABLE, f"{obj} is inside the trash can, out of the hand's reach")
        here = location_of_base(body)
        if here != where:
            raise _Refused(Reason.NOT_AT_LOCATION,
                           f"{obj} is on the {where} but the robot is " + (f"at the {here}" if here else
                                                                        "not at any location")
                           + f"; call move_to with target '{where}' or '{obj}' first")
        at = surface_coords(loc, body.object_position(obj))
        if abs(grasp_base_lateral(chosen, at.lateral_m)) > lateral_limit(where) + 0.1:
            raise _Refused(Reason.UNREACHABLE, f"{obj} is too close to the end of the {where} to stand before")
        if at.depth_m > FLOATING_REACH_DEPTH_M:
            raise _Refused(Reason.UNREACHABLE, f"{obj} is {at.depth_m:.2f} m in from the {where}'s edge, beyond "
                           f"the standing robot's {FLOATING_REACH_DEPTH_M:.2f} m reach")

    return refuse("grasp", check)


def check_place(robot: FloatingKitchenRobot, location: str, hand: str) -> SkillOutcome | None:
    """A holding hand, and the robot at the location."""
    body = robot.sim

    def check() -> None:
        if holding_hand(body, hand) is None:
            raise _Refused(Reason.HAND_EMPTY, f"the {hand} hand holds nothing" if hand != "auto"
                           else "neither hand holds anything; grasp something first")
        here = location_of_base(body)
        if here != location:
            raise _Refused(Reason.NOT_AT_LOCATION,
                           f"the robot is {'at the ' + here if here else 'not at any location'}, not at the "
                           f"{location}; call move_to with target '{location}' first")

    return refuse("place", check)


__all__ = ["FLOATING_REACH_DEPTH_M", "check_grasp", "check_place"]
