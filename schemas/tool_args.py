"""The arguments' half of the tool contract (:mod:`ctm_mcp.schemas.tools`, which re-exports every name here): one
pydantic model per tool's arguments, :data:`TOOL_ARGS`. Every model forbids unknown fields and every float must be
finite, so a malformed call is rejected before anything moves; every length and count a client controls has a
bound.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ctm_mcp.schemas.vocabulary import (
    TOOL_ASSESS,
    TOOL_GET_ROBOT_STATE,
    TOOL_GRASP,
    TOOL_LOOK,
    TOOL_MOVE_TO,
    TOOL_PLACE,
    TOOL_QUERY_SCENE,
    TOOL_RESET_SCENE,
    TOOL_RESUME,
    TOOL_STOP,
    Hand,
    MotionToolName,
)

#: A float that must be a real number: NaN and +-infinity are rejected (also when sent as the strings "nan"/"inf").
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]

_WAIT_DESCRIPTION = (
    "If another motion, render or reset is running: false (default) returns a 'busy' error at once; true waits "
    "for it to finish and then runs (still refused if the emergency stop is latched by then)."
)


class _Args(BaseModel):
    """Base of every argument model: unknown fields are an error, not silently dropped."""

    model_config = ConfigDict(extra="forbid")


def _name(value: str | None) -> str | None:
    if value is None:
        return None
    text = " ".join(value.split())
    if not text:
        raise ValueError("must not be empty or blank")
    return text


# ---------------------------------------------------------------------------------------------------------------------
# Arguments
# ---------------------------------------------------------------------------------------------------------------------


class QuerySceneArgs(_Args):
    """query_scene takes no arguments."""


class MoveToArgs(_Args):
    """Where to drive the base: a named 'target' (a location such as 'table' or 'user', or an object such as
    'coke'), or a pose 'x', 'y' (metres, world frame) with an optional heading 'yaw' (radians). Not both."""

    target: str | None = Field(
        default=None, max_length=200,
        description="A location name (close counter, far counter, table, trash can, user) or an object name "
        "(coke, coke_2, water_bottle, ...; see query_scene). Leave out when giving x and y.")
    x: FiniteFloat | None = Field(default=None, description="World x of the base in metres (needs y).")
    y: FiniteFloat | None = Field(default=None, description="World y of the base in metres (needs x).")
    yaw: FiniteFloat | None = Field(default=None, description="Heading in radians (only with x, y; default: keep).")
    wait: bool = Field(default=False, description=_WAIT_DESCRIPTION)

    _target = field_validator("target")(lambda v: _name(v))

    @model_validator(mode="after")
    def _target_or_pose(self) -> MoveToArgs:
        pose = [v is not None for v in (self.x, self.y)]
        if self.target is not None and (any(pose) or self.yaw is not None):
            raise ValueError("give either 'target' or 'x' and 'y' (with an optional 'yaw'), not both")
        if self.target is None:
            if not all(pose):
                raise ValueError("give a 'target' name, or both 'x' and 'y' (metres)")
        return self


class GraspArgs(_Args):
    """Which object to pick up, and with which hand."""

    object: str = Field(max_length=200,
                        description="The object's name, e.g. coke, coke_2, water_bottle (see query_scene).")
    hand: Hand = Field(default="auto", description="left, right, or auto (the free hand nearer the object).")
    wait: bool = Field(default=False, description=_WAIT_DESCRIPTION)

    _object = field_validator("object")(lambda v: _name(v))


class PlaceArgs(_Args):
    """Where to put the held object down, and from which hand."""

    location: str = Field(max_length=200,
                          description="A location name: close counter, far counter, table, trash can, user.")
    hand: Hand = Field(default="auto", description="left, right, or auto (the hand that holds something).")
    wait: bool = Field(default=False, description=_WAIT_DESCRIPTION)

    _location = field_validator("location")(lambda v: _name(v))


class LookArgs(_Args):
    """Which camera to render, at what size."""

    camera: str = Field(default="head", max_length=100, description="The camera to render (the robot's 'head').")
    width: int = Field(default=320, ge=16, le=1280, description="Image width in pixels.")
    height: int = Field(default=240, ge=16, le=960, description="Image height in pixels.")
    wait: bool = Field(default=False, description=_WAIT_DESCRIPTION)

    _camera = field_validator("camera")(lambda v: _name(v))


class RobotStateArgs(_Args):
    """get_robot_state takes no arguments."""


class StopArgs(_Args):
    """stop takes no arguments."""


class ResumeArgs(_Args):
    """resume takes no arguments."""


class ResetSceneArgs(_Args):
    """The world to rebuild. Left out, 'scene' and 'seed' keep their current values (so reset_scene with no
    arguments restarts the current scene)."""

    scene: str | None = Field(
        default=None, max_length=4000,
        description="A scene spec such as 'coke on table, sponge on far counter, robot at user' (objects on "
        "locations, optional 'robot at L', 'X in right hand'; 'nav only' is an empty kitchen).")
    seed: int | None = Field(default=None, ge=0, le=2**32 - 1, description="Seed of the object placement.")
    wait: bool = Field(default=False, description=_WAIT_DESCRIPTION)


#: The argument model of each tool.
class AssessArgs(_Args):
    """A motion call to judge without running it: the tool and the arguments it would be called with."""

    tool: MotionToolName = Field(description="The motion tool to assess.")
    arguments: dict[str, Any] = Field(default_factory=dict, max_length=16,
                                      description="Its arguments, exactly as the tool would take them.")
    wait: bool = Field(default=False, description=_WAIT_DESCRIPTION)


TOOL_ARGS: dict[str, type[_Args]] = {
    TOOL_QUERY_SCENE: QuerySceneArgs, TOOL_MOVE_TO: MoveToArgs, TOOL_GRASP: GraspArgs, TOOL_PLACE: PlaceArgs,
    TOOL_LOOK: LookArgs, TOOL_GET_ROBOT_STATE: RobotStateArgs, TOOL_STOP: StopArgs, TOOL_RESUME: ResumeArgs,
    TOOL_RESET_SCENE: ResetSceneArgs, TOOL_ASSESS: AssessArgs,
}


__all__ = ["TOOL_ARGS", "AssessArgs", "FiniteFloat", "GraspArgs", "LookArgs", "MoveToArgs", "PlaceArgs",
           "QuerySceneArgs", "ResetSceneArgs", "ResumeArgs", "RobotStateArgs", "StopArgs"]
