"""A tiny symbolic executor of the robot's tools, over a ``query_scene``-shaped world, and a shortest-plan search.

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
(``not_modelled``). Nothing here models physics: no collisions, no torque limits,
no drops.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from typing import Any

from ctm_mcp.robot.catalog import LOCATIONS, OBJECT_KINDS
from ctm_mcp.robot.scene_spec import SceneSpec, SceneSpecError, resolve_kind, resolve_location
from ctm_mcp.schemas.vocabulary import HAND_AUTO, HAND_FILL_ORDER, FailureCode, Reason

HANDS = HAND_FILL_ORDER   # auto fills the right hand first
#: The server's failure codes for a call refused while the e-stop is latched, and for malformed arguments.
ESTOP_LATCHED: FailureCode = "estop_latched"
INVALID_ARGUMENTS: FailureCode = "invalid_arguments"

from .goals import Goal, ObjectView, WorldView, uses_visited
from .plans import READ_ONLY_TOOLS, ToolCall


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


_OK = StepResult(True)


def _failed(reason: str) -> StepResult:
    return StepResult(False, "failed", reason)


def _invalid(reason: str) -> StepResult:
    return StepResult(False, "invalid", reason)


@dataclass(frozen=True)
class SymbolicState:
    """The symbolic world: where the robot is, the objects, the locations the base has stood at (oldest first)."""

    robot_at: str | None
    objects: tuple[SymbolicObject, ...]
    visited: tuple[str, ...]
    estop_latched: bool = False

    @classmethod
    def from_spec(cls, spec: SceneSpec) -> SymbolicState:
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

    def view(self) -> WorldView:
        """What a goal check reads of this state."""
        return WorldView(tuple(ObjectView(o.name, o.kind, o.location, o.held_by) for o in self.objects),
                         self.robot_at, self.visited)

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
                      "hands": {h: (o.name if (o := self.in_hand(h)) else None) for h in HANDS}},
            "locations": [{"name": n, "position": [*loc.center_xy_m, loc.height_m]} for n, loc in LOCATIONS.items()],
            "objects": [{"name": o.name, "kind": o.kind, "location": o.location, "held_by": o.held_by,
                         "position": ([*LOCATIONS[o.location].center_xy_m,
                                       LOCATIONS[o.location].height_m + OBJECT_KINDS[o.kind].half_height_m]
                                      if o.location else [x, y, 1.0])}
                        for o in self.objects],
        }

    def _with_object(self, new: SymbolicObject) -> SymbolicState:
        return replace(self, objects=tuple(new if o.name == new.name else o for o in self.objects))


def _hand_argument(arguments: Mapping[str, Any]) -> str | None:
    hand = arguments.get("hand", HAND_AUTO)
    return hand if hand in (HAND_AUTO, *HANDS) else None


def _grasp_target(state: SymbolicState, name: str) -> SymbolicObject | None:
    exact = state.object(name)
    if exact is not None:
        return exact
    try:
        kind = resolve_kind(name)
    except SceneSpecError:
        return None
    candidates = [o for o in state.objects if o.kind == kind and o.held_by is None]
    reachable = [o for o in candidates if o.location == state.robot_at and o.region != "back"]
    return next(iter(reachable or candidates), None)


def execute(state: SymbolicState, call: ToolCall | Mapping[str, Any]) -> tuple[SymbolicState, StepResult]:
    """Apply one tool call; returns the next state (the same one when the call did not succeed) and its result."""
    if not isinstance(call, ToolCall):
        call = ToolCall(tool=call["tool"], arguments=dict(call.get("arguments") or {}))
    tool, args = call.tool, call.arguments
    if tool in READ_ONLY_TOOLS:
        return state, _OK
    if tool == "stop":
        return replace(state, estop_latched=True), _OK
    if tool == "resume":
        return replace(state, estop_latched=False), _OK
    if tool not in ("move_to", "grasp", "place"):
        return state, _invalid("unknown_tool" if tool != "reset_scene" else "not_modelled")
    if tool == "move_to":
        if "target" in args and args["target"] is not None:
            obj = state.object(str(args["target"]))
            try:
                target = resolve_location(str(args["target"])) if obj is None else obj.location
            except SceneSpecError:
                return state, _invalid(Reason.UNKNOWN_TARGET.value)
            if state.estop_latched:
                return state, _failed(ESTOP_LATCHED)
            if obj is not None and obj.held_by is not None:
                return state, _failed(Reason.ALREADY_HELD.value)
            if obj is not None and (target is None or LOCATIONS[target].is_bin):
                return state, _failed(Reason.UNREACHABLE.value)
            visited = state.visited if state.robot_at == target else (*state.visited, target)
            return replace(state, robot_at=target, visited=visited), _OK
        if all(k in args for k in ("x", "y")):
            if state.estop_latched:
                return state, _failed(ESTOP_LATCHED)
            return replace(state, robot_at=None), _OK
        return state, _invalid(INVALID_ARGUMENTS)
    hand = _hand_argument(args)
    if hand is None:
        return state, _invalid(INVALID_ARGUMENTS)
    if tool == "grasp":
        obj = _grasp_target(state, str(args.get("object", "")))
        if obj is None:
            return state, _invalid(Reason.UNKNOWN_TARGET.value)
        if state.estop_latched:
            return state, _failed(ESTOP_LATCHED)
        if obj.held_by is not None:
            return state, _failed(Reason.ALREADY_HELD.value)
        if state.robot_at is None or obj.location != state.robot_at:
            return state, _failed(Reason.NOT_AT_LOCATION.value)
        if obj.region == "back":
            return state, _failed(Reason.UNREACHABLE.value)
        if hand == HAND_AUTO:
            free = [h for h in HANDS if state.in_hand(h) is None]
            if not free:
                return state, _failed(Reason.HAND_FULL.value)
            hand = free[0]
        elif state.in_hand(hand) is not None:
            return state, _failed(Reason.HAND_FULL.value)
        return state._with_object(replace(obj, location=None, held_by=hand, region="front")), _OK
    # place
    try:
        location = resolve_location(str(args.get("location", "")))
    except SceneSpecError:
        return state, _invalid(Reason.UNKNOWN_TARGET.value)
    if state.estop_latched:
        return state, _failed(ESTOP_LATCHED)
    if state.robot_at != location:
        return state, _failed(Reason.NOT_AT_LOCATION.value)
    holding = [h for h in HANDS if state.in_hand(h) is not None]
    if hand == HAND_AUTO and not holding:
        return state, _failed(Reason.HAND_EMPTY.value)
    obj = state.in_hand(holding[0] if hand == HAND_AUTO else hand)
    if obj is None:
        return state, _failed(Reason.HAND_EMPTY.value)
    return state._with_object(replace(obj, location=location, held_by=None, region="front")), _OK


def run_plan(state: SymbolicState,
             plan: Iterable[ToolCall | Mapping[str, Any]]) -> tuple[SymbolicState, list[StepResult]]:
    """Apply a plan call by call; a call that does not succeed leaves the state as it was."""
    results = []
    for call in plan:
        state, result = execute(state, call)
        results.append(result)
    return state, results


def _successors(state: SymbolicState) -> Iterator[tuple[ToolCall, SymbolicState]]:
    """Every motion call that succeeds from ``state``, with explicit hands, and where it leads."""
    for name in LOCATIONS:
        if name != state.robot_at:
            yield ToolCall(tool="move_to", arguments={"target": name}), replace(
                state, robot_at=name, visited=(*state.visited, name))
    if state.robot_at is None:
        return
    free = [h for h in HANDS if state.in_hand(h) is None]
    for obj in state.objects:
        if obj.held_by is None and obj.location == state.robot_at and obj.region != "back":
            for hand in free:
                yield ToolCall(tool="grasp", arguments={"object": obj.name, "hand": hand}), state._with_object(
                    replace(obj, location=None, held_by=hand, region="front"))
    for hand in HANDS:
        carried = state.in_hand(hand)
        if carried is not None:
            yield ToolCall(tool="place", arguments={"location": state.robot_at, "hand": hand}), state._with_object(
                replace(carried, location=state.robot_at, held_by=None, region="front"))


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
        return (ToolCall(tool="resume"), *rest)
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
