"""The contract of the MCP tools: one pydantic model for each tool's arguments and one for its result.

These models *are* the schemas the server publishes (``inputSchema`` / ``outputSchema`` in ``tools/list``); nothing
here is hand-written JSON Schema. Every argument model forbids unknown fields and every float argument must be
finite, so a malformed call is rejected before anything moves.

===================  =======================  =========================  ==============================================
tool                 arguments                result                     what it does
===================  =======================  =========================  ==============================================
``query_scene``      :class:`QuerySceneArgs`  :class:`SceneReport`       robot, locations and objects
``move_to``          :class:`MoveToArgs`      :class:`MotionReport`      walk to a location, an object, or x, y, yaw
``grasp``            :class:`GraspArgs`       :class:`MotionReport`      pick an object up
``place``            :class:`PlaceArgs`       :class:`MotionReport`      put the held object down on a location
``look``             :class:`LookArgs`        :class:`LookReport`        render a camera (the PNG is image content)
``get_robot_state``  :class:`RobotStateArgs`  :class:`RobotStateReport`  joints, torques, PWM, base, contacts
``stop``             :class:`StopArgs`        :class:`StopReport`        latch the emergency stop, halting any motion
``resume``           :class:`ResumeArgs`      :class:`ResumeReport`      release the emergency stop
``reset_scene``      :class:`ResetSceneArgs`  :class:`ResetReport`       rebuild the world from a scene spec and a seed
===================  =======================  =========================  ==============================================

A call that fails (unknown name, unreachable, e-stop latched, busy, ...) returns a result flagged ``isError`` whose
text says what went wrong and what to try; its structured content is a :class:`ToolFailure`. So the ``outputSchema``
each tool publishes is "its result model or a ToolFailure" (:data:`TOOL_OUTPUTS`): some clients (the TypeScript SDK)
check the structured content of error results against it too.
"""

from __future__ import annotations

import copy
import functools
import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ctm_mcp.schemas.vocabulary import (
    EXCLUSIVE_TOOLS,
    MOTION_TOOLS,
    TOOL_ASSESS,
    TOOL_GET_ROBOT_STATE,
    TOOL_GRASP,
    TOOL_LOOK,
    TOOL_MOVE_TO,
    TOOL_NAMES,
    TOOL_PLACE,
    TOOL_QUERY_SCENE,
    TOOL_RESET_SCENE,
    TOOL_RESUME,
    TOOL_STOP,
    FailureCode,
    GateDecisionKind,
    Hand,
    HeldBy,
    OutcomeClass,
)

# ---------------------------------------------------------------------------------------------------------------------
# Names (the tool names, hands, outcome classes and failure codes are the vocabulary's)
# ---------------------------------------------------------------------------------------------------------------------

RESOURCE_ROBOT_STATE = "robot://state"
RESOURCE_SCENE_OBJECTS = "scene://objects"
RESOURCE_LOG_CURRENT = "log://current"
RESOURCE_CTM_LAST_TRACE = "ctm://last_trace"

from ctm_mcp.schemas.tool_args import (  # the arguments' half of the contract, re-exported
    TOOL_ARGS,
    AssessArgs,
    FiniteFloat,
    GraspArgs,
    LookArgs,
    MoveToArgs,
    PlaceArgs,
    QuerySceneArgs,
    ResetSceneArgs,
    ResumeArgs,
    RobotStateArgs,
    StopArgs,
)

# ---------------------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------------------


class _Report(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _finite_list(values: Any) -> Any:
    """Numbers from numpy arrays, tuples or lists, with NaN and infinity as null (JSON has neither)."""
    if values is None:
        return []
    if hasattr(values, "tolist"):
        values = values.tolist()
    if not isinstance(values, (list, tuple)):
        return values
    return [None if v is None else _finite_or_none(float(v)) if isinstance(v, (int, float)) else v for v in values]


class BasePose(_Report):
    """The base in the world: x, y in metres, yaw in radians (the planar base's joints, or the floating pelvis)."""

    x: float
    y: float
    yaw: float


class BalanceReport(_Report):
    """The floating body's balance sensors: the pelvis IMU and the floor's push on each foot."""

    imu_angular_velocity: list[float] = Field(description="Pelvis angular velocity in the pelvis frame (rad/s).")
    imu_gravity: list[float] = Field(description="Gravity's unit direction in the pelvis frame (level: 0, 0, -1).")
    foot_forces_n: list[float] = Field(description="The floor's normal force on the left and right foot (N).")


class Holding(_Report):
    """What each hand holds (an object name, or null)."""

    left: str | None = None
    right: str | None = None


class RobotSummary(_Report):
    """Where the robot is, what it holds, and what the server is doing with it."""

    base: BasePose
    location: str | None = Field(default=None, description="The named location the robot stands at, if any.")
    holding: Holding
    estop_latched: bool = Field(description="The emergency stop is latched: motions refuse until 'resume'.")
    busy: str | None = Field(default=None, description="The tool running on the robot now (e.g. 'move_to'), or null.")


class LocationReport(_Report):
    name: str
    position: list[float] = Field(description="World x, y, z of the location's surface centre (m).")


class ObjectReport(_Report):
    name: str = Field(description="Instance name to use in grasp / move_to (coke, coke_2, water_bottle, ...).")
    kind: str | None = Field(default=None, description="Catalog kind (coke, water bottle, ...).")
    position: list[float | None] = Field(description="World x, y, z of the object (m).")
    location: str | None = Field(default=None, description="The location it rests on or in, or null.")
    held_by: HeldBy | None = Field(default=None, description="The hand holding it, or null.")

    _pos = field_validator("position", mode="before")(lambda v: _finite_list(v))


class SceneReport(_Report):
    """``query_scene``: the robot, the named locations and every object."""

    robot: RobotSummary
    locations: list[LocationReport]
    objects: list[ObjectReport]
    scene: str = Field(description="The scene spec the world was built from (canonical form).")
    seed: int
    sim_time_s: float = Field(description="Simulated time of this snapshot (s).")
    stale: bool = Field(
        default=False,
        description="True when answered during a motion from the last snapshot taken inside the control loop "
        "(at most ~0.05 s of sim time old) instead of a fresh read.")


class GateReport(_Report):
    """What the thinking layer's gate decided about this call (null while the gate is off)."""

    mode: Literal["on", "shadow"]
    decision: GateDecisionKind
    predicted: OutcomeClass | None = None
    certainty: float | None = Field(None, description="1 − normalised entropy of the merged logits, in [0, 1].")
    epsilon: float | None = Field(None, description="The affect-modulated halting threshold ε = ε0(1 + α‖e‖).")
    gamma: float | None = Field(None, description="The certainty an execute needs (policy gate).")
    slabs: int | None = Field(None, description="Slabs of ticks the CTM thought for.")
    ticks: int | None = None
    branches: int | None = None
    winner: int | None = Field(None, description="The branch that crossed ε first (or the most certain).")
    probabilities: dict[str, float] | None = None
    latency_ms: float | None = Field(None, description="Wall time of the CTM's decision (sensing excluded).")
    sense_ms: float | None = Field(None, description="Wall time to read the sensors (rendering included).")
    details: dict[str, Any] = Field(default_factory=dict, description="The per-slab trace, timeout flags, ...")


class AssessReport(_Report):
    """``assess``: how the thinking layer judges a motion call, without running it or advancing its state."""

    tool: str
    arguments: dict[str, Any]
    decision: Literal["execute", "refuse"] = Field(description="What the gate would do with the call now.")
    source: Literal["gate", "checks"] = Field(
        "gate", description="'checks': the robot's exact precondition checks refuse the call (infeasible: the "
        "reason and message say why) and the thinking layer is not asked; 'gate': the CTM's verdict.")
    reason: str | None = Field(None, description="For source 'checks': the infeasible reason (hand_full, "
                               "not_at_location, unreachable, ...).")
    message: str = ""
    predicted: OutcomeClass
    p_success: float = Field(description="The CTM's probability that the call succeeds (0 when the checks refuse "
                             "it).")
    certainty: float
    epsilon: float
    gamma: float
    slabs: int
    ticks: int
    branches: int
    winner: int | None = None
    probabilities: dict[str, float]
    latency_ms: float
    sense_ms: float


class MotionReport(_Report):
    """``move_to`` / ``grasp`` / ``place``: how the skill ended and where the robot is now."""

    skill: str = Field(description="The robot skill that ran (navigate, grasp, place).")
    success: bool
    reason: str = Field(description="Why it ended: reached, grasped, placed; or unreachable, no_ik, no_path, "
                        "hand_full, hand_empty, not_at_location, collision, torque_limit, diverged, slipped, "
                        "not_held, not_placed, missed, stopped.")
    outcome: OutcomeClass = Field(description="The reason's class: success, infeasible, unsafe, fail.")
    message: str
    duration_s: float = Field(description="Simulated time the skill ran (s).")
    final_error: float = Field(description="Final base / hand position error or object displacement (m).")
    details: dict[str, Any] = Field(default_factory=dict)
    robot: RobotSummary = Field(description="The robot after the motion.")
    sim_time_s: float
    gate: GateReport | None = None
    halted_at_s: float | None = Field(
        default=None, description="Sim time (s) of the control step where a stop, a cancellation or a safety monitor "
        "halted the motion (duration_s also counts the settling after it); null when nothing halted it.")

    _floats = field_validator("duration_s", "final_error", mode="before")(lambda v: _finite_or_none(v) or 0.0)

    @model_validator(mode="before")
    @classmethod
    def _halted_from_details(cls, data: Any) -> Any:
        # The robot reports the halt time in the skill's details; lift it to the typed field.
        if isinstance(data, dict) and data.get("halted_at_s") is None:
            halted = (data.get("details") or {}).get("halted_at_s") if isinstance(data.get("details"), dict) else None
            if isinstance(halted, (int, float)) and not isinstance(halted, bool) and math.isfinite(halted):
                data = {**data, "halted_at_s": float(halted)}
        return data


class LookReport(_Report):
    """``look``: the facts about the frame (the PNG itself is the result's image content)."""

    camera: str
    width: int
    height: int
    format: Literal["png"] = "png"
    size_bytes: int = Field(description="Size of the PNG.")
    visible: list[str] = Field(description="Names of the objects in view.")
    depth_range_m: list[float | None] = Field(
        default_factory=list, description="Nearest and farthest finite depth in the frame (m), when rendered.")
    sim_time_s: float


class RobotStateReport(_Report):
    """``get_robot_state``: the joints (arrays in ``joint_names`` order), the base and the hand contacts."""

    sim_time_s: float
    joint_names: list[str]
    position: list[float | None] = Field(description="Joint angles (rad).")
    velocity: list[float | None] = Field(description="Joint velocities (rad/s).")
    torque_command: list[float | None] = Field(description="Commanded torque (N m).")
    torque_filtered: list[float | None] = Field(description="Torque after the compliance filter (N m).")
    pwm: list[float | None] = Field(description="Motor duty in [-1, 1].")
    base: BasePose
    hand_contacts: dict[str, float] = Field(description="Normal force on each hand link in contact (N).")
    balance: BalanceReport | None = Field(default=None, description="The IMU and foot forces (floating body; null on "
                                          "the planar body).")
    estop_latched: bool
    busy: str | None = None
    stale: bool = Field(default=False, description="True when answered from the control loop's last snapshot.")

    _arrays = field_validator("position", "velocity", "torque_command", "torque_filtered", "pwm", mode="before")(
        lambda v: _finite_list(v))


class StopReport(_Report):
    """``stop``: the emergency stop is latched."""

    estop_latched: Literal[True] = True
    halted: str | None = Field(default=None, description="The tool whose motion was halted, or null if idle.")
    message: str


class ResumeReport(_Report):
    """``resume``: the emergency stop is released."""

    estop_latched: Literal[False] = False
    was_latched: bool
    message: str


class ResetReport(_Report):
    """``reset_scene``: the world as rebuilt."""

    scene: str = Field(description="The scene spec, canonical form.")
    seed: int
    sim_time_s: float
    objects: list[str] = Field(description="Object instance names.")
    robot: RobotSummary




class ToolFailure(_Report):
    """The structured content of an error result."""

    tool: str
    error: FailureCode
    message: str = Field(description="What went wrong.")
    hint: str = Field(description="What to try next.")
    motion: MotionReport | None = Field(default=None, description="For a motion that ran or was refused by the "
                                        "robot: the full report.")
    gate: GateReport | None = Field(default=None, description="For a call the gate refused: its verdict.")


#: The result model of each tool.
TOOL_RESULTS: dict[str, type[_Report]] = {
    TOOL_ASSESS: AssessReport,
    TOOL_QUERY_SCENE: SceneReport, TOOL_MOVE_TO: MotionReport, TOOL_GRASP: MotionReport, TOOL_PLACE: MotionReport,
    TOOL_LOOK: LookReport, TOOL_GET_ROBOT_STATE: RobotStateReport, TOOL_STOP: StopReport, TOOL_RESUME: ResumeReport,
    TOOL_RESET_SCENE: ResetReport,
}


def _report_or_failure(report: type[_Report]) -> Any:
    """The type a tool's structured content has: its report, or the :class:`ToolFailure` of a failed call. Its JSON
    schema (pydantic's, from the two models) is an ``anyOf`` of the two, marked as an object at the top as
    ``outputSchema`` must be."""
    return Annotated[report | ToolFailure, Field(title=f"{report.__name__} or ToolFailure",
                                                 json_schema_extra={"type": "object"})]


#: The published output of each tool (its ``outputSchema``): the result model or a :class:`ToolFailure`.
TOOL_OUTPUTS: dict[str, Any] = {name: _report_or_failure(model) for name, model in TOOL_RESULTS.items()}


def output_schema(name: str) -> dict[str, Any]:
    """Tool ``name``'s ``outputSchema`` as listed: pydantic's schema of :data:`TOOL_OUTPUTS` (an ``anyOf`` of the
    report and :class:`ToolFailure`, each branch titled with its model's name), references inlined and optional
    fields as type lists (:func:`~ctm_mcp.schemas.json_schema.published`: the same schema, cheaper to check).
    Built once per process (the ten take 80 ms) and handed out as a copy of its own to each caller."""
    return copy.deepcopy(_output_schema(name))


@functools.cache
def _output_schema(name: str) -> dict[str, Any]:
    from pydantic import TypeAdapter

    from ctm_mcp.schemas.json_schema import published

    return published(TypeAdapter(TOOL_OUTPUTS[name]).json_schema())


class LogStatus(_Report):
    """``log://current``: the session's MCAP file and what it holds so far."""

    path: str
    closed: bool
    counts: dict[str, int] = Field(description="Messages written per topic.")
    errors: int
    dropped: int
    compression: str


__all__ = [
    "TOOL_QUERY_SCENE", "TOOL_MOVE_TO", "TOOL_GRASP", "TOOL_PLACE", "TOOL_LOOK", "TOOL_GET_ROBOT_STATE", "TOOL_STOP",
    "TOOL_RESUME", "TOOL_RESET_SCENE", "TOOL_ASSESS", "TOOL_NAMES", "MOTION_TOOLS", "EXCLUSIVE_TOOLS", "TOOL_ARGS",
    "TOOL_RESULTS", "TOOL_OUTPUTS", "output_schema",
    "RESOURCE_ROBOT_STATE", "RESOURCE_SCENE_OBJECTS", "RESOURCE_LOG_CURRENT",
    "Hand", "HeldBy", "OutcomeClass", "FiniteFloat", "FailureCode",
    "QuerySceneArgs", "MoveToArgs", "GraspArgs", "PlaceArgs", "LookArgs", "RobotStateArgs", "StopArgs", "ResumeArgs",
    "ResetSceneArgs", "BasePose", "Holding", "RobotSummary", "LocationReport", "ObjectReport", "SceneReport",
    "GateReport", "MotionReport", "LookReport", "RobotStateReport", "StopReport", "ResumeReport", "ResetReport",
    "ToolFailure", "LogStatus", "AssessArgs", "AssessReport",
]
