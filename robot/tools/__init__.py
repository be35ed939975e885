"""The motion tools as objects, and the one registry every layer looks them up in (see :mod:`.base`).

Nothing outside this package branches on a motion tool's name: the dispatcher binds and runs
``REGISTRY[name]``, the sensors encode ``call.tool``, the data generator draws and runs calls through it, the
evaluation's symbolic executor applies ``tool.symbolic``, and the MCP server publishes one tool per entry.
"""

from __future__ import annotations

from ctm_mcp.schemas.vocabulary import MOTION_TOOLS

from .base import SUBJECT_LOCATION, SUBJECT_OBJECT, CallTarget, MotionCall, MotionTool, Progress
from .grasp import GRASP, GraspCall
from .move_to import MOVE_TO, MoveToCall
from .place import PLACE, PlaceCall

#: Every motion tool by name, in the vocabulary's order (the order of the tool one-hot in the gate's call encoding).
REGISTRY: dict[str, MotionTool] = {tool.name: tool for tool in (MOVE_TO, GRASP, PLACE)}

if tuple(REGISTRY) != MOTION_TOOLS:  # pragma: no cover - a tool added to one and not the other
    raise ImportError(f"the motion tool registry {tuple(REGISTRY)} differs from the vocabulary's {MOTION_TOOLS}")


def motion_tool(name: str) -> MotionTool:
    """The motion tool of this name; ``KeyError`` naming the motion tools when there is none."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"{name!r} is not a motion tool (motion tools: {', '.join(REGISTRY)})") from None


def find_motion_tool(name: object) -> MotionTool | None:
    """The motion tool of this name, or None (also for a name that is not a string)."""
    return REGISTRY.get(name) if isinstance(name, str) else None


__all__ = ["REGISTRY", "CallTarget", "MotionCall", "MotionTool", "Progress", "SUBJECT_LOCATION", "SUBJECT_OBJECT",
           "GraspCall", "MoveToCall", "PlaceCall", "find_motion_tool", "motion_tool"]
