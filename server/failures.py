"""The failures a tool call can end in, as the client sees them: a :class:`ToolRejection` carrying a
:class:`~ctm_mcp.schemas.tools.ToolFailure` (a failure code from the vocabulary, what went wrong, what to try next),
which the MCP layer turns into an error result.

:func:`robot_error_failure` maps what the robot raised to its code (``unknown_target``, ``invalid_arguments``,
``diverged``, ``not_available``, ``failed``, ``internal``); :func:`outcome_failure_code` the code of a motion that ran
and did not succeed, by its reason or its outcome class.
"""

from __future__ import annotations

import logging

from ctm_mcp.schemas import tools as T
from ctm_mcp.schemas.vocabulary import FailureCode, Reason

_log = logging.getLogger(__name__)

# What to try next, by the robot's reason (or our own failure code).
HINTS: dict[str, str] = {
    "unknown_target": "Call query_scene for the object and location names (e.g. coke, coke_2, water_bottle; "
                      "close counter, far counter, table, trash can, user).",
    "unreachable": "Move the base closer first (move_to the object or its location), or pick another target.",
    "no_ik": "Move the base to the object's location first (move_to it), then try again.",
    "no_path": "Try another target or a nearby x, y; something blocks every path there.",
    "hand_full": "Place what the hand holds first (query_scene shows what each hand holds), or use the other hand.",
    "hand_empty": "Grasp an object first; query_scene shows what each hand holds.",
    "already_held": "The object is in a hand already: move_to where it should go and place it.",
    "not_at_location": "move_to the object's location (or the place location) first, then try again.",
    "collision": "The motion was halted on contact; query_scene to see where things are, then try another "
                 "approach or reset_scene.",
    "torque_limit": "The arm needed more torque than its motors give; try the other hand or a lighter object.",
    "fell": "The robot fell and was put back where it last stood; query_scene, then try another approach (a "
            "lighter load, one hand at a time).",
    "diverged": "The simulation diverged and was restored to its last good state; try again, or reset_scene.",
    "slipped": "The object slipped out of the hand; query_scene to see where it is and grasp it again.",
    "not_held": "The fingers closed on nothing; move_to the object and grasp again.",
    "not_placed": "The object did not end up on the location; query_scene to see where it is.",
    "missed": "The hand did not reach its target; move_to the object and try again.",
    "stopped": "The motion was halted (stop or cancellation). If the e-stop is latched, call resume first.",
    "estop_latched": "Call resume to release the emergency stop, then try again.",
    "busy": "Wait for it to finish (query_scene shows 'busy'), call again with wait=true to queue, or call stop.",
    "refused_by_gate": "The gate predicted this call would not succeed; query_scene and choose another action.",
    "invalid_arguments": "Fix the arguments to match the tool's input schema.",
    "not_available": "Use a supported option (see the tool's description).",
    "internal": "This is a server bug; the server log has the details. query_scene to check the state.",
}


#: The failure code of a motion that ran and did not succeed: by its reason where the reason has its own code, else
#: by its outcome class.
_FAILURE_OF_REASON: dict[Reason, FailureCode] = {
    Reason.UNKNOWN_TARGET: "unknown_target", Reason.DIVERGED: "diverged", Reason.STOPPED: "stopped"}
_FAILURE_OF_CLASS: dict[str, FailureCode] = {"infeasible": "infeasible", "unsafe": "unsafe"}


class ToolRejection(Exception):
    """A call that fails in a way the client can act on."""

    def __init__(self, failure: T.ToolFailure) -> None:
        super().__init__(failure.message)
        self.failure = failure


def failure(tool: str, code: str, message: str, *, hint_key: str | None = None, hint: str | None = None,
            motion: T.MotionReport | None = None, gate: T.GateReport | None = None) -> ToolRejection:
    return ToolRejection(T.ToolFailure(tool=tool, error=code, message=message,
                                       hint=hint or HINTS.get(hint_key or code, HINTS["internal"]), motion=motion,
                                       gate=gate))


def robot_error_failure(tool: str, exc: BaseException) -> ToolRejection:
    """The failure of a call whose robot side raised (nothing ran, or the skill raised part way)."""
    from ctm_mcp.robot import (InvalidArgumentError, ModelNotFoundError, RobotError, SimulationDivergedError,
                               UnknownTargetError)

    text = str(exc) or type(exc).__name__
    if isinstance(exc, UnknownTargetError):
        return failure(tool, "unknown_target", text)
    if isinstance(exc, InvalidArgumentError):
        return failure(tool, "invalid_arguments", text)
    if isinstance(exc, SimulationDivergedError):
        return failure(tool, "diverged", f"{tool}: the simulation diverged ({text}); the state was restored to the "
                       "last good snapshot.")
    if isinstance(exc, ModelNotFoundError):
        return failure(tool, "not_available", text)
    if isinstance(exc, RobotError):
        return failure(tool, "failed", text, hint_key="internal",
                       hint="query_scene to see the state, then try another action.")
    _log.error("%s raised an unexpected exception", tool, exc_info=exc)
    return failure(tool, "internal", f"{tool} failed with an internal error: {type(exc).__name__}: {text}")


def outcome_failure_code(reason: Reason, outcome: str) -> FailureCode:
    """The failure code of a motion that ran and did not succeed."""
    return _FAILURE_OF_REASON.get(reason) or _FAILURE_OF_CLASS.get(outcome, "failed")


__all__ = ["HINTS", "ToolRejection", "failure", "outcome_failure_code", "robot_error_failure"]
