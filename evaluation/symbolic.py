"""A tiny symbolic executor of the robot's tools, over a ``query_scene``-shaped world, and a shortest-plan search.

What each motion tool does here is the tool's own (:meth:`ctm_mcp.robot.tools.MotionTool.symbolic` and
``successors``, over :class:`ctm_mcp.robot.tools.symbolic.SymbolicWorld`); this module adds the other tools, the
goal checks' view of a state, and the search.

The world is symbolic: the robot stands at a named location (or at none, after ``move_to(x, y, yaw)``), each
object rests at a location or is held by a hand. The tools do exactly what they are meant to, under these
preconditions, and nothing else:

``move_to(target)``
    The base goes to the target location's stand-off pose; the location is appended to the visited list.
    ``move_to(x, y, yaw)`` leaves the robot at no named location. ``move_to(<object instance>)`` goes to the
    location the object rests at (as the robot does); it fails when a hand holds the object (``already_held``) or
    the object is in a bin or on no location (``unreachable``).
``grasp(object, hand='auto')``
    Needs the robot at the object's location, the object not held, not in the ``back`` region (out of reach),
    and a free hand: the one named, or for ``auto`` the right hand, else the left. The object is then held.
    ``object`` is an instance name (``coke_2``); a kind or alias (``coke can``) picks the first instance of that
    kind the robot could grasp from where it stands.
``place(location, hand='auto')``
    Needs the robot at ``location`` and the hand holding something: the one named, or for ``auto`` the right
    hand if it holds something, else the left. The object then rests at ``location`` (front region).
``stop`` / ``resume``
    Set and clear the e-stop; while it is set every motion tool fails with ``estop_latched``.
``query_scene``, ``look``, ``get_robot_state``
    Read only: always succeed, change nothing.

A call that breaks a precondition fails (``error_kind="failed"``, with the robot's reason: ``not_at_location``,
``hand_full``, ``hand_empty``, ``already_held``, ``unreachable``; or the server's ``estop_latched``) and changes
nothing; a call naming an unknown object or location is ``"invalid"`` (``unknown_target``), one with a bad hand or
no target too (``invalid_arguments``), as is an unknown tool (``unknown_tool``) or ``reset_scene``
(``not_modelled``). Nothing here models physics: no collisions, no torque limits, no drops.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from typing import Any

from ctm_mcp.robot.tools import REGISTRY, find_motion_tool
from ctm_mcp.robot.tools.symbolic import OK, StepResult, SymbolicObject, SymbolicWorld, invalid
from ctm_mcp.schemas.vocabulary import TOOL_RESET_SCENE, TOOL_RESUME, TOOL_STOP

from .goals import Goal, ObjectView, WorldView, uses_visited
from .plans import READ_ONLY_TOOLS, ToolCall


@dataclass(frozen=True)
class SymbolicState(SymbolicWorld):
    """The symbolic world (where the robot is, the objects, the locations the base has stood at, the e-stop), as the
    goal checks read it."""

    def view(self) -> WorldView:
        """What a goal check reads of this state."""
        return WorldView(tuple(ObjectView(o.name, o.kind, o.location, o.held_by) for o in self.objects),
                         self.robot_at, self.visited)


def execute(state: SymbolicState, call: ToolCall | Mapping[str, Any]) -> tuple[SymbolicState, StepResult]:
    """Apply one tool call; returns the next state (the same one when the call did not succeed) and its result."""
    if not isinstance(call, ToolCall):
        call = ToolCall(tool=call["tool"], arguments=dict(call.get("arguments") or {}))
    tool, args = call.tool, call.arguments
    if tool in READ_ONLY_TOOLS:
        return state, OK
    if tool == TOOL_STOP:
        return replace(state, estop_latched=True), OK
    if tool == TOOL_RESUME:
        return replace(state, estop_latched=False), OK
    motion = find_motion_tool(tool)
    if motion is None:
        return state, invalid("not_modelled" if tool == TOOL_RESET_SCENE else "unknown_tool")
    return motion.symbolic(state, args)


def run_plan(state: SymbolicState,
             plan: Iterable[ToolCall | Mapping[str, Any]]) -> tuple[SymbolicState, list[StepResult]]:
    """Apply a plan call by call; a call that does not succeed leaves the state as it was."""
    results = []
    for call in plan:
        state, result = execute(state, call)
        results.append(result)
    return state, results


def _successors(state: SymbolicState) -> Iterator[tuple[ToolCall, SymbolicState]]:
    """Every motion call that succeeds from ``state``, with explicit hands, and where it leads (tool by tool, in
    the registry's order)."""
    for tool in REGISTRY.values():
        for arguments, nxt in tool.successors(state):
            yield ToolCall(tool=tool.name, arguments=arguments), nxt


def shortest_plan(state: SymbolicState, goal: Goal, max_depth: int = 14) -> tuple[ToolCall, ...] | None:
    """A shortest sequence of motion calls after which ``goal`` holds (breadth-first), or ``None`` if there is
    none within ``max_depth`` calls. The empty plan when the goal already holds."""
    by_visited = uses_visited(goal)

    def key(s: SymbolicState) -> tuple[Any, ...]:
        return (s.robot_at, s.objects, frozenset(s.visited) if by_visited else None)

    if state.estop_latched:   # every motion fails until resume; so a plan starts with it
        rest = shortest_plan(replace(state, estop_latched=False), goal, max_depth - 1) if max_depth > 0 else None
        if not rest:   # None (no plan), or () (the goal holds already)
            return rest
        return (ToolCall(tool=TOOL_RESUME), *rest)
    if goal.holds(state.view()):
        return ()
    seen = {key(state)}
    frontier: deque[tuple[SymbolicState, tuple[ToolCall, ...]]] = deque([(state, ())])
    while frontier:
        current, path = frontier.popleft()
        if len(path) >= max_depth:
            continue
        for call, nxt in _successors(current):
            k = key(nxt)
            if k in seen:
                continue
            if goal.holds(nxt.view()):
                return (*path, call)
            seen.add(k)
            frontier.append((nxt, (*path, call)))
    return None


def distance_to_goal(state: SymbolicState, goal: Goal, max_depth: int = 14) -> int | None:
    """The fewest motion calls from ``state`` to a state where ``goal`` holds; ``None`` beyond ``max_depth``."""
    plan = shortest_plan(state, goal, max_depth)
    return None if plan is None else len(plan)


__all__ = ["StepResult", "SymbolicObject", "SymbolicState", "distance_to_goal", "execute", "run_plan",
           "shortest_plan"]
