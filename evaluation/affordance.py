"""SayCan's "can": how likely a skill is to succeed if it were run now, asked for without moving anything.

Two sources, in order of preference:

* :class:`GateAffordance`: the server's read-only ``assess`` tool (``{"tool": "grasp", "arguments": {"object":
  "coke"}}`` -> ``p_success``, ``predicted``, ``certainty``, ``decision``, ``source``). A call the robot's
  precondition checks refuse (hand full or empty, not at the location, out of reach, ...) is answered by the checks
  (``source: "checks"``, ``p_success`` 0, with the reason); any other by the thinking layer (``source: "gate"``: the
  CTM as SayCan's value function). It needs a server started with ``--gate on`` or ``--gate shadow``; with
  ``--gate off`` ``assess`` answers ``not_available``. :attr:`GateAffordance.sources` counts the answers by source.
* :class:`SymbolicAffordance`: the fallback, when the gate is not there: whether the call's preconditions hold in
  the symbolic world of :mod:`ctm_mcp.evaluation.symbolic` built from a fresh ``query_scene`` (robot at the
  object's location, a free hand, something held, ...): 1.0 if they do, 0.0 if not. It knows nothing of physics.

Both ask through :meth:`~ctm_mcp.evaluation.episode.EpisodeContext.probe`: the questions are counted in the
episode's trace, not as steps of the episode. Which one ran, and why, is in the trace's planner notes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from .episode import EpisodeContext
from .plans import ToolCall
from .symbolic import SymbolicObject, SymbolicState, execute

ASSESS_TOOL = "assess"


class AffordanceUnavailable(RuntimeError):
    """The gate cannot be asked (the server has no ``assess`` tool, or runs with ``--gate off``)."""


class Affordance(Protocol):
    """p(success) of a motion call in the current world, without running it."""

    source: str

    async def begin_step(self, ctx: EpisodeContext) -> None:
        """Called once before the candidates of a step are assessed."""
        ...

    async def p_success(self, ctx: EpisodeContext, tool: str, arguments: dict[str, Any]) -> float:
        ...


class GateAffordance:
    """The thinking layer's P(success), from ``assess``."""

    source = "gate"

    def __init__(self) -> None:
        self.last: dict[str, Any] | None = None
        self.sources: dict[str, int] = {}      # assess answers by source: "gate" (the CTM), "checks" (infeasible)

    async def begin_step(self, ctx: EpisodeContext) -> None:
        if ASSESS_TOOL not in ctx.tools:
            raise AffordanceUnavailable("the server has no 'assess' tool")

    async def p_success(self, ctx: EpisodeContext, tool: str, arguments: dict[str, Any]) -> float:
        outcome = await ctx.probe(ASSESS_TOOL, {"tool": tool, "arguments": arguments})
        if outcome.is_error:
            code = outcome.failure_code
            if code in ("invalid_arguments", "unknown_target"):
                return 0.0   # a call that would be rejected cannot succeed
            raise AffordanceUnavailable(f"assess answered {code}: {outcome.text}")
        self.last = outcome.content
        source = str(outcome.content.get("source") or "gate")
        self.sources[source] = self.sources.get(source, 0) + 1
        if source == "checks":
            return 0.0       # infeasible: the checks refuse it, the gate is not asked
        p = outcome.content.get("p_success")
        if p is None:
            p = (outcome.content.get("probabilities") or {}).get("success")
        if p is None:
            raise AffordanceUnavailable(f"assess gave no p_success: {outcome.content}")
        return min(max(float(p), 0.0), 1.0)


def symbolic_state_from_scene(scene: Mapping[str, Any], visited: Sequence[str] = ()) -> SymbolicState:
    """The symbolic world of a ``query_scene`` result: where the robot stands, where each object rests or who
    holds it (every object in the reachable ``front`` region: a query does not report regions)."""
    robot = scene.get("robot") or {}
    objects = tuple(SymbolicObject(str(o["name"]), str(o.get("kind") or o["name"]), o.get("location"),
                                   o.get("held_by")) for o in scene.get("objects", ()))
    return SymbolicState(robot.get("location"), objects, tuple(visited), bool(robot.get("estop_latched", False)))


class SymbolicAffordance:
    """1.0 when the call's preconditions hold in the symbolic world of a fresh ``query_scene``, else 0.0."""

    source = "symbolic"

    def __init__(self) -> None:
        self.state: SymbolicState | None = None

    async def begin_step(self, ctx: EpisodeContext) -> None:
        scene = await ctx.probe("query_scene", {})
        self.state = symbolic_state_from_scene(scene.content, ctx.visited) if not scene.is_error else None

    async def p_success(self, ctx: EpisodeContext, tool: str, arguments: dict[str, Any]) -> float:
        if self.state is None:
            return 0.0
        _, result = execute(self.state, ToolCall(tool=tool, arguments=dict(arguments)))
        return 1.0 if result.ok else 0.0


__all__ = ["Affordance", "AffordanceUnavailable", "GateAffordance", "SymbolicAffordance",
           "symbolic_state_from_scene", "ASSESS_TOOL"]
