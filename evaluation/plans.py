"""Tool calls as data, and a one-line text form for writing plans by hand.

A plan is a sequence of :class:`ToolCall` (``{"tool": "move_to", "arguments": {"target": "table"}}``). Task tables
write them as text, one call per ``;``-separated step::

    "move_to table; grasp coke; move_to user; place user"
    "grasp coke hand=right; grasp coke_2 hand=left; move_to trash can; place trash can hand=right"

A motion tool's words name its subject argument (:attr:`~ctm_mcp.robot.tools.MotionTool.subject`):
``move_to <location>`` -> ``{"target": <location>}``; ``grasp <object> [hand=<hand>]`` ->
``{"object": ..., "hand": ...}``; ``place <location> [hand=<hand>]`` -> ``{"location": ..., "hand": ...}``; any
other tool takes no arguments (``query_scene``, ``stop``). A hand left out means the tool's ``hand='auto'``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from ctm_mcp.robot.tools import SUBJECT_OBJECT, find_motion_tool
from ctm_mcp.schemas import vocabulary as V

MOTION_TOOLS: frozenset[str] = frozenset(V.MOTION_TOOLS)
READ_ONLY_TOOLS: frozenset[str] = frozenset(V.READ_ONLY_TOOLS)
#: The tools a plan may call: every tool but ``assess`` (a question to the gate, not a step).
TOOLS: frozenset[str] = frozenset(V.TOOL_NAMES) - {V.TOOL_ASSESS}


class PlanSyntaxError(ValueError):
    """A plan text step that does not read as a tool call."""


class ToolCall(BaseModel):
    """One call of an MCP tool, by name, with its arguments."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tool: str
    arguments: dict[str, Any] = Field(default_factory=dict)

    def __hash__(self) -> int:
        return hash((self.tool, tuple(sorted(self.arguments.items()))))

    def as_text(self) -> str:
        """The step in the text form of :func:`parse_plan`."""
        args = dict(self.arguments)
        motion = find_motion_tool(self.tool)
        head = motion.subject if motion is not None else None
        words = [self.tool]
        if head and head in args:
            words.append(str(args.pop(head)))
        words += [f"{k}={v}" for k, v in args.items()]
        return " ".join(words)


def parse_plan(text: str) -> tuple[ToolCall, ...]:
    """Parse ``"move_to table; grasp coke; ..."`` into tool calls (see the module docstring)."""
    calls = []
    for step in filter(None, (s.strip() for s in text.split(";"))):
        words = step.split()
        tool, rest = words[0], words[1:]
        extras = {}
        while rest and "=" in rest[-1]:
            key, _, value = rest.pop().partition("=")
            extras[key] = value
        motion = find_motion_tool(tool)
        args: dict[str, Any]
        if motion is not None:
            # The subject: one word for an object (instance names have no spaces), the rest of the step for a name
            # that may be a location.
            if motion.subject_kinds == (SUBJECT_OBJECT,) and len(rest) != 1:
                raise PlanSyntaxError(f"{tool} takes one object name, in {step!r}")
            if not rest:
                raise PlanSyntaxError(f"{tool} needs a {motion.subject}, in {step!r}")
            args = {motion.subject: " ".join(rest)}
        elif tool in TOOLS:
            if rest:
                raise PlanSyntaxError(f"{tool} takes no positional arguments, in {step!r}")
            args = {}
        else:
            raise PlanSyntaxError(f"unknown tool {tool!r} in {step!r}; tools: {sorted(TOOLS)}")
        calls.append(ToolCall(tool=tool, arguments={**args, **dict(reversed(extras.items()))}))
    return tuple(calls)


def format_plan(calls: Iterable[ToolCall]) -> str:
    """The text form of a plan; ``parse_plan(format_plan(p)) == p``."""
    return "; ".join(c.as_text() for c in calls)
