"""The symbolic world the motion tools act on when nothing is simulated: named locations, objects resting on them
or held, the locations the base has stood at, the e-stop.

Each tool says what it does here (:meth:`MotionTool.symbolic`, :meth:`MotionTool.successors`); the evaluation's
executor and plan search (:mod:`ctm_mcp.evaluation.symbolic`) run plans over it. A call that breaks a precondition
fails with the robot's reason (``not_at_location``, ``hand_full``, ``hand_empty``, ``already_held``,
``unreachable``) or the server's ``estop_latched``, and changes nothing; one naming an unknown object or location is
invalid (``unknown_target``), as is one with a bad hand or no target (``invalid_arguments``). Nothing here models
physics.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from ctm_mcp.schemas.vocabulary import HAND_AUTO, HAND_FILL_ORDER, FailureCode

from ..catalog import LOCATIONS, OBJECT_KINDS
from ..scene_spec import SceneSpec

#: The server's failure codes for a motion refused while the e-stop is latched, and for malformed arguments.
ESTOP_LATCHED: FailureCode = "estop_latched"
INVALID_ARGUMENTS: FailureCode = "invalid_arguments"


@dataclass(frozen=True)
class SymbolicObject:
    """One object of the symbolic world."""

    name: str
    kind: str
    location: str | None
    held_by: str | None = None
    region: str = "front"


@dataclass(frozen=True)
class StepResult:
    """How one call went: ``ok``, or an ``error_kind`` (``"failed"`` / ``"invalid"``) with a ``reason``."""

    ok: bool
    error_kind: str | None = None
    reason: str | None = None


OK = StepResult(True)


def failed(reason: str) -> StepResult:
    return StepResult(False, "failed", reason)


def invalid(reason: str) -> StepResult:
    return StepResult(False, "invalid", reason)


@dataclass(frozen=True)
class SymbolicWorld:
    """Where the robot is, the objects, the locations the base has stood at (oldest first), the e-stop. Steps
    return a copy (``dataclasses.replace``), so a subclass stays itself."""

    robot_at: str | None
    objects: tuple[SymbolicObject, ...]
    visited: tuple[str, ...]
    estop_latched: bool = False

    @classmethod
    def from_spec(cls, spec: SceneSpec) -> Any:
        """The start state a :class:`SceneSpec` describes."""
        objects = [SymbolicObject(o.name, o.kind, o.location, None, o.region) for o in spec.objects]
        objects += [SymbolicObject(h.name, h.kind, None, h.hand) for h in spec.holding]
        return cls(spec.robot_at, tuple(objects), (spec.robot_at,))

    def object(self, name: str) -> SymbolicObject | None:
        """The object with this instance name, if any."""
        return next((o for o in self.objects if o.name == name), None)

    def in_hand(self, hand: str) -> SymbolicObject | None:
        """The object a hand holds, if any."""
        return next((o for o in self.objects if o.held_by == hand), None)

    def with_object(self, new: SymbolicObject) -> Any:
        """This state with ``new`` in place of the object of its name."""
        return replace(self, objects=tuple(new if o.name == new.name else o for o in self.objects))

    def query_scene(self) -> dict[str, Any]:
        """This state in the shape of ``query_scene``'s structured result (poses are location centres)."""
        def pose(location: str | None) -> tuple[float, float, float]:
            if location is None:
                return (0.0, 0.0, 0.0)
            loc = LOCATIONS[location]
            return (loc.center_xy_m[0], loc.center_xy_m[1], loc.approach_yaw_rad)

        x, y, yaw = pose(self.robot_at)
        return {
            "robot": {"x": x, "y": y, "yaw": yaw, "location": self.robot_at, "estop_latched": self.estop_latched,
                      "hands": {h: (o.name if (o := self.in_hand(h)) else None) for h in HAND_FILL_ORDER}},
            "locations": [{"name": n, "position": [*loc.center_xy_m, loc.height_m]} for n, loc in LOCATIONS.items()],
            "objects": [{"name": o.name, "kind": o.kind, "location": o.location, "held_by": o.held_by,
                         "position": ([*LOCATIONS[o.location].center_xy_m,
                                       LOCATIONS[o.location].height_m + OBJECT_KINDS[o.kind].half_height_m]
                                      if o.location else [x, y, 1.0])}
                        for o in self.objects],
        }


def hand_argument(arguments: Mapping[str, Any]) -> str | None:
    """The ``hand`` argument (``auto`` when left out), or None when it names no hand."""
    hand = arguments.get("hand", HAND_AUTO)
    return hand if hand in (HAND_AUTO, *HAND_FILL_ORDER) else None


__all__ = ["ESTOP_LATCHED", "INVALID_ARGUMENTS", "OK", "StepResult", "SymbolicObject", "SymbolicWorld", "failed",
           "hand_argument", "invalid"]
