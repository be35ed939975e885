"""Tool calls as data, and a one-line text form for writing plans by hand.

A plan is a sequence of :class:`ToolCall` (``{"tool": "move_to", "arguments": {"target": "table"}}``). Task tables
write them as text, one call per ``;``-separated step::

    "move_to table; grasp coke; move_to user; place user"
    "grasp coke hand=right; grasp coke_2 hand=left; move_to trash can; place trash can hand=right"

``move_to <location>`` -> ``{"target": <location>}``; ``grasp <object> [hand=<hand>]`` ->
``{"object": ..., "hand": ...}``; ``place <location> [hand=<hand>]`` -> ``{"location": ..., "hand": ...}``; any
other tool takes no arguments (``query_scene``, ``stop``). A hand left out means the tool's ``hand='auto'``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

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
        head = {"move_to": "target", "grasp": "object", "place": "location"}.get(self.tool)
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
        if tool == "move_to":
            if not rest:
                raise PlanSyntaxError(f"move_to needs a target, in {step!r}")
            args: dict[str, Any] = {"target": " ".join(rest)}
        elif tool == "grasp":
            if len(rest) != 1:
                raise PlanSyntaxError(f"grasp takes one object name, in {step!r}")
            args = {"object": rest[0]}
        elif tool == "place":
            if not rest:
                raise PlanSyntaxError(f"place needs a location, in {step!r}")
            args = {"location": " ".join(rest)}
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
