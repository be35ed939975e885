"""One episode: reset the world to a task's start, let a planner act through MCP, check the goal, keep a record.

:func:`run_episode` does, on one :class:`~ctm_mcp.evaluation.session.EvalServer`:

1. ``reset_scene(task.scene, seed)`` (the seed is the run's seed plus the epoch);
2. the planner's turn: every call it makes through :meth:`EpisodeContext.call` is recorded, in order, as a
   :class:`~ctm_mcp.evaluation.records.EpisodeCall`, and the robot's location after each ``move_to`` (the one its
   report gives, success or not) extends the visited list, which starts with the location after the reset;
3. ``query_scene`` and the task's goal check over it and the visited list.

The reset and the final query are the harness's, not the planner's: they are not in the record's calls, so they
count in no metric. A planner may also ask questions that are not robot actions (SayCan's affordance: ``assess``,
or the symbolic fallback's ``query_scene``) through :meth:`EpisodeContext.probe`; those are kept out of the calls
too (they play the part of SayCan's value functions, not of the robot's steps) and counted in the episode's trace.

The trace (a JSON-able dict beside the record) holds what the record has no field for: the final scene, the
planner's own notes (the SayCan scores of each step, which affordance it used and why), the probes' count.
"""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

from ctm_mcp.robot.tools import find_motion_tool
from ctm_mcp.schemas.vocabulary import EFFECT_MOVE_BASE, MOTION_TOOLS

from .goals import goal_satisfied
from .records import EpisodeCall, EpisodeRecord
from .session import EvalServer, ServerDied, ToolOutcome
from .tasks import EvalTask


class EpisodeSetupError(RuntimeError):
    """The world could not be reset to the task's start (the scene spec was refused)."""


class Planner(Protocol):
    """What the runner needs of a planner: a name and one episode's worth of acting."""

    name: str

    async def run(self, ctx: EpisodeContext) -> None:
        """Act through ``ctx.call`` until done (or out of budget)."""
        ...


def step_budget(gold_length: int) -> int:
    """The motion calls a searching planner (random, SayCan) may issue: twice the gold plan, at least 4."""
    return max(4, 2 * gold_length)


def episode_seed(seed: int, epoch: int) -> int:
    """The scene seed of an epoch: the run's seed plus the epoch."""
    return seed + epoch


@dataclass
class EpisodeContext:
    """The planner's view of one episode: the instruction, the robot's tools, a seeded RNG and a step budget.

    ``task`` is there for the oracle (its gold plan) and the harness; the SayCan planner reads ``instruction`` only.
    """

    server: EvalServer
    task: EvalTask
    epoch: int
    seed: int
    rng: random.Random
    budget: int
    start: dict[str, Any]                       # the reset_scene report
    calls: list[EpisodeCall] = field(default_factory=list)
    visited: list[str] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)
    probes: dict[str, int] = field(default_factory=dict)
    messages: list[str | None] = field(default_factory=list)   # each call's error text (None when it succeeded)

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def tools(self) -> frozenset[str]:
        """The tools the server lists."""
        return self.server.tools

    @property
    def motion_calls(self) -> int:
        """Motion calls issued so far (the budget counts these)."""
        return sum(1 for c in self.calls if c.tool in MOTION_TOOLS)

    async def call(self, tool: str, arguments: dict[str, Any] | None = None) -> ToolOutcome:
        """Issue one tool call as a step of the episode: recorded, and a call that moves the base (``move_to``)
        updates the visited list."""
        outcome = await self.server.call(tool, arguments)
        self.calls.append(outcome.call_record())
        self.messages.append(_short(outcome.text) if outcome.is_error else None)
        motion = find_motion_tool(tool)
        if motion is not None and motion.effect == EFFECT_MOVE_BASE:
            location = (outcome.robot or {}).get("location")
            if location is not None and (not self.visited or self.visited[-1] != location):
                self.visited.append(location)
        return outcome

    async def probe(self, tool: str, arguments: dict[str, Any] | None = None) -> ToolOutcome:
        """Ask the server something that is not a step of the episode (counted in the trace, not in the calls)."""
        self.probes[tool] = self.probes.get(tool, 0) + 1
        return await self.server.call(tool, arguments)


@dataclass
class EpisodeResult:
    """The record of an episode and its trace."""

    record: EpisodeRecord
    trace: dict[str, Any]


def _rng_seed(seed: int, task_id: int, epoch: int) -> int:
    return (seed * 1_000_003 + task_id * 10_007 + epoch * 101) % (2**32)


async def run_episode(server: EvalServer, planner: Planner, task: EvalTask, *, epoch: int, seed: int,
                      gate_mode: str) -> EpisodeResult:
    """Run ``task`` once with ``planner`` on ``server`` (see the module docstring). Raises :class:`ServerDied`
    when the server dies on the way (the caller restarts it) and :class:`EpisodeSetupError` when the reset fails."""
    t0 = time.perf_counter()
    scene_seed = episode_seed(seed, epoch)
    reset = await server.call("reset_scene", {"scene": task.scene, "seed": scene_seed})
    if reset.is_error:
        raise EpisodeSetupError(f"task {task.id}: reset_scene({task.scene!r}, {scene_seed}) failed: {reset.text}")
    ctx = EpisodeContext(server, task, epoch, scene_seed, random.Random(_rng_seed(seed, task.id, epoch)),
                         step_budget(task.gold_length), reset.content)
    start_location = (reset.content.get("robot") or {}).get("location")
    if start_location is not None:
        ctx.visited.append(start_location)
    planner_error = None
    try:
        await planner.run(ctx)
    except ServerDied:
        raise
    except Exception as exc:  # a planner bug must not take the run down: it ends the episode and is on record
        planner_error = f"{type(exc).__name__}: {exc}"
    final = await server.call("query_scene", {})
    if final.is_error:
        raise ServerDied(f"the final query_scene of task {task.id} failed: {final.text}")
    satisfied = goal_satisfied(task.goal, final.content, ctx.visited)
    wall = time.perf_counter() - t0
    record = EpisodeRecord(task_id=task.id, family=task.family, planner=planner.name, gate_mode=gate_mode,
                           epoch=epoch, seed=scene_seed, calls=ctx.calls, goal_satisfied=satisfied,
                           visited=ctx.visited, wall_time_s=round(wall, 3))
    trace = {
        "task_id": task.id, "epoch": epoch, "instruction": task.instruction, "scene": task.scene,
        "goal": task.goal.describe(), "gold_length": task.gold_length, "budget": ctx.budget,
        "final_scene": {"robot": final.content.get("robot"),
                        "objects": [{k: o.get(k) for k in ("name", "kind", "location", "held_by")}
                                    for o in final.content.get("objects", [])]},
        "probes": ctx.probes, "planner_notes": ctx.notes, "planner_error": planner_error,
        "error_messages": ctx.messages,
    }
    return EpisodeResult(record, trace)


def _short(text: str, n: int = 300) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


__all__ = ["EpisodeContext", "EpisodeResult", "EpisodeSetupError", "Planner", "run_episode", "step_budget",
           "episode_seed"]
