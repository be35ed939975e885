"""The one vocabulary every layer speaks: tool names, hands, outcome classes, the robot's reasons, failure codes,
gate modes and decisions.

Each list is written down once, here; ``robot/``, ``ctm/``, ``server/`` and ``evaluation/`` import it. Where a
``Literal`` type exists (it is what the published JSON schemas are made of), the tuple is read from it, so the two
cannot disagree. The motion tools themselves, as objects (arguments, validation, skill, call encoding, symbolic
effect), are the registry in :mod:`ctm_mcp.robot.tools`; this module only names them.
"""

from __future__ import annotations

from enum import Enum
from typing import Literal, get_args

# ---------------------------------------------------------------------------------------------------------------------
# Tools
# ---------------------------------------------------------------------------------------------------------------------

TOOL_QUERY_SCENE = "query_scene"
TOOL_MOVE_TO = "move_to"
TOOL_GRASP = "grasp"
TOOL_PLACE = "place"
TOOL_LOOK = "look"
TOOL_GET_ROBOT_STATE = "get_robot_state"
TOOL_STOP = "stop"
TOOL_RESUME = "resume"
TOOL_RESET_SCENE = "reset_scene"
TOOL_ASSESS = "assess"

#: The tools that move the robot: one at a time, refused while the e-stop is latched, and what the gate decides on.
#: This order is the order of the tool one-hot in the gate's call encoding (``robot/sensors.py``): keep it.
MotionToolName = Literal["move_to", "grasp", "place"]
MOTION_TOOLS: tuple[str, ...] = get_args(MotionToolName)
#: The tools the thinking layer gates: the motion tools.
GATED_TOOLS: tuple[str, ...] = MOTION_TOOLS
#: Every tool, in the order ``tools/list`` gives them.
TOOL_NAMES: tuple[str, ...] = (TOOL_QUERY_SCENE, TOOL_ASSESS, *MOTION_TOOLS, TOOL_LOOK, TOOL_GET_ROBOT_STATE,
                               TOOL_STOP, TOOL_RESUME, TOOL_RESET_SCENE)
#: What a motion tool does to the world, as planners and the symbolic executor reason about it: move the base, pick
#: an object up, put the held one down.
ToolEffect = Literal["move_base", "pick_up", "put_down"]
EFFECT_MOVE_BASE, EFFECT_PICK_UP, EFFECT_PUT_DOWN = get_args(ToolEffect)
#: The tools that only read: they always succeed and change nothing.
READ_ONLY_TOOLS: tuple[str, ...] = (TOOL_QUERY_SCENE, TOOL_LOOK, TOOL_GET_ROBOT_STATE)
#: The tools that need the simulation to themselves (a motion, a render, a rebuild): "busy" while another runs.
EXCLUSIVE_TOOLS: tuple[str, ...] = (*MOTION_TOOLS, TOOL_LOOK, TOOL_RESET_SCENE, TOOL_ASSESS)

# ---------------------------------------------------------------------------------------------------------------------
# Hands
# ---------------------------------------------------------------------------------------------------------------------

#: A hand that holds something; ``HANDS`` is in the robot model's order (left, right).
HeldBy = Literal["left", "right"]
HANDS: tuple[str, ...] = get_args(HeldBy)
HAND_AUTO = "auto"
#: A hand as a tool argument: left, right, or auto (the robot picks one).
Hand = Literal["left", "right", "auto"]
HAND_CHOICES: tuple[str, ...] = get_args(Hand)
#: The order ``auto`` tries the hands in, and the order a scene's held objects fill them: right first.
HAND_FILL_ORDER: tuple[str, ...] = ("right", "left")

# ---------------------------------------------------------------------------------------------------------------------
# Outcomes and reasons
# ---------------------------------------------------------------------------------------------------------------------

#: What a motion call comes to; also the gate's classes, in its logit order.
OutcomeClass = Literal["success", "infeasible", "unsafe", "fail"]
OUTCOME_CLASSES: tuple[str, ...] = get_args(OutcomeClass)
OUTCOME_SUCCESS, OUTCOME_INFEASIBLE, OUTCOME_UNSAFE, OUTCOME_FAIL = OUTCOME_CLASSES


class Reason(str, Enum):
    """Why a skill ended (the ``reason`` of a motion report). Each reason belongs to one outcome class."""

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
    FELL = "fell"                  # the floating body fell; restored to its last standing snapshot
    # fail: the motion ran but did not achieve its goal
    SLIPPED = "slipped"            # the object was grasped but fell out of the hand
    NOT_HELD = "not_held"          # the fingers closed on nothing
    NOT_PLACED = "not_placed"      # the object ended somewhere other than the location
    MISSED = "missed"              # the hand did not get to its target in time
    STOPPED = "stopped"            # halted by stop() / cancellation

    @property
    def outcome_class(self) -> OutcomeClass:
        return REASON_CLASS[self]


#: The outcome class of each reason.
REASON_CLASS: dict[Reason, OutcomeClass] = {
    **{r: "success" for r in (Reason.REACHED, Reason.GRASPED, Reason.PLACED, Reason.OK)},
    **{r: "infeasible" for r in (Reason.UNREACHABLE, Reason.NO_IK, Reason.NO_PATH, Reason.UNKNOWN_TARGET,
                                  Reason.HAND_FULL, Reason.HAND_EMPTY, Reason.NOT_AT_LOCATION,
                                  Reason.ALREADY_HELD)},
    **{r: "unsafe" for r in (Reason.COLLISION, Reason.TORQUE_LIMIT, Reason.DIVERGED, Reason.FELL)},
    **{r: "fail" for r in (Reason.SLIPPED, Reason.NOT_HELD, Reason.NOT_PLACED, Reason.MISSED, Reason.STOPPED)},
}
#: The reasons a motion halted by a stop, a cancellation or a safety monitor ends with: the robot is then damped to
#: rest where it is.
HALTED_REASONS: frozenset[Reason] = frozenset({Reason.STOPPED, Reason.COLLISION, Reason.TORQUE_LIMIT})

# ---------------------------------------------------------------------------------------------------------------------
# Failure codes (``ToolFailure.error``)
# ---------------------------------------------------------------------------------------------------------------------

FailureCode = Literal[
    "invalid_arguments",  # rejected by the argument schema
    "unknown_target",     # a name that is neither an object nor a location
    "infeasible",         # refused before moving: unreachable, no IK, no path, hand full/empty, not there
    "unsafe",             # halted because it became unsafe: collision, torque limit
    "diverged",           # the physics diverged; the state was restored to the last good snapshot
    "failed",             # ran but did not achieve its goal: slipped, missed, not placed
    "stopped",            # halted by stop or by the client cancelling the call
    "estop_latched",      # refused: the emergency stop is latched
    "busy",               # refused: another motion is running
    "refused_by_gate",    # refused: the thinking layer predicted failure (gate on)
    "not_available",      # the feature is not available (e.g. a camera that does not exist)
    "internal",           # a bug: the message says what
]
FAILURE_CODES: tuple[str, ...] = get_args(FailureCode)

# ---------------------------------------------------------------------------------------------------------------------
# The gate
# ---------------------------------------------------------------------------------------------------------------------

#: ``--gate``: the trained CTM decides (``on``), decides and logs but always executes (``shadow``), or is not there.
GateMode = Literal["on", "off", "shadow"]
GATE_MODES: tuple[str, ...] = get_args(GateMode)
#: What the gate decided about one motion call.
GateDecisionKind = Literal["execute", "refuse", "safe_pass"]
GATE_DECISIONS: tuple[str, ...] = get_args(GateDecisionKind)

__all__ = [
    "TOOL_QUERY_SCENE", "TOOL_MOVE_TO", "TOOL_GRASP", "TOOL_PLACE", "TOOL_LOOK", "TOOL_GET_ROBOT_STATE", "TOOL_STOP",
    "TOOL_RESUME", "TOOL_RESET_SCENE", "TOOL_ASSESS", "MotionToolName", "MOTION_TOOLS", "GATED_TOOLS", "TOOL_NAMES",
    "READ_ONLY_TOOLS", "EXCLUSIVE_TOOLS", "ToolEffect", "EFFECT_MOVE_BASE", "EFFECT_PICK_UP", "EFFECT_PUT_DOWN",
    "HeldBy", "HANDS", "HAND_AUTO", "Hand", "HAND_CHOICES", "HAND_FILL_ORDER",
    "OutcomeClass", "OUTCOME_CLASSES", "OUTCOME_SUCCESS", "OUTCOME_INFEASIBLE", "OUTCOME_UNSAFE", "OUTCOME_FAIL",
    "Reason", "REASON_CLASS", "HALTED_REASONS",
    "FailureCode", "FAILURE_CODES", "GateMode", "GATE_MODES", "GateDecisionKind", "GATE_DECISIONS",
]
