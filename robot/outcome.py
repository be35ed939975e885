"""What a skill returns: success, a reason from a fixed set, how long it took in simulated time, and its final error."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Literal

OutcomeClass = Literal["success", "infeasible", "unsafe", "fail"]
OUTCOME_CLASSES: tuple[OutcomeClass, ...] = ("success", "infeasible", "unsafe", "fail")


class Reason(str, Enum):
    """Why a skill ended. Each reason belongs to one of the four outcome classes the thinking layer predicts."""

    # success
    REACHED = "reached"            # navigate / reach: at the target within tolerance
    GRASPED = "grasped"            # grasp: the object is held by friction and rose with the hand
    PLACED = "placed"              # place: the object rests on the location and the hand let go
    OK = "ok"                      # look / hold / stop
    # infeasible: refused before moving, nothing changed
    UNREACHABLE = "unreachable"    # outside the arm's workspace, or outside the room
    NO_IK = "no_ik"                # in range, but no joint configuration puts the hand there
    NO_PATH = "no_path"            # no collision-free base path
    UNKNOWN_TARGET = "unknown_target"
    HAND_FULL = "hand_full"        # grasp with no free hand
    HAND_EMPTY = "hand_empty"      # place with nothing held
    NOT_AT_LOCATION = "not_at_location"  # grasp/place of something not at the robot's location
    ALREADY_HELD = "already_held"  # grasp of an object already in a hand
    # unsafe: the motion was stopped because it became unsafe
    COLLISION = "collision"
    TORQUE_LIMIT = "torque_limit"
    DIVERGED = "diverged"          # the physics went unstable; state restored to the last good snapshot
    # fail: the motion ran but did not achieve its goal
    SLIPPED = "slipped"            # the object was grasped but fell out of the hand
    NOT_HELD = "not_held"          # the fingers closed on nothing
    NOT_PLACED = "not_placed"      # the object ended somewhere other than the location
    MISSED = "missed"              # the hand did not get to its target in time
    STOPPED = "stopped"            # halted by stop() / cancellation

    @property
    def outcome_class(self) -> OutcomeClass:
        return _CLASS[self]


_CLASS: dict[Reason, OutcomeClass] = {
    **{r: "success" for r in (Reason.REACHED, Reason.GRASPED, Reason.PLACED, Reason.OK)},
    **{r: "infeasible" for r in (Reason.UNREACHABLE, Reason.NO_IK, Reason.NO_PATH, Reason.UNKNOWN_TARGET,
                                  Reason.HAND_FULL, Reason.HAND_EMPTY, Reason.NOT_AT_LOCATION,
                                  Reason.ALREADY_HELD)},
    **{r: "unsafe" for r in (Reason.COLLISION, Reason.TORQUE_LIMIT, Reason.DIVERGED)},
    **{r: "fail" for r in (Reason.SLIPPED, Reason.NOT_HELD, Reason.NOT_PLACED, Reason.MISSED, Reason.STOPPED)},
}


@dataclass
class SkillOutcome:
    """The typed result of one skill call."""

    skill: str
    success: bool
    reason: Reason
    message: str
    duration_s: float = 0.0          # simulated time the skill ran
    final_error: float = 0.0         # metres (base or hand position error, or object displacement)
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def outcome_class(self) -> OutcomeClass:
        return self.reason.outcome_class

    def as_dict(self) -> dict[str, Any]:
        return {
            "skill": self.skill, "success": self.success, "reason": self.reason.value,
            "outcome": self.outcome_class, "message": self.message, "duration_s": round(self.duration_s, 4),
            "final_error": round(self.final_error, 5), "details": self.details,
        }
