"""The random planner: valid-looking tool calls drawn at random, a floor for the other planners.

It reads the scene once (``query_scene``, recorded as a call of the episode) for the object names, then issues
:func:`~ctm_mcp.evaluation.episode.step_budget` motion calls (twice the gold plan's, at least 4), each drawn with the
episode's seeded RNG: a tool uniformly from the motion tools (move_to / grasp / place), then its subject argument
uniformly from the names it takes: ``move_to`` a location or an object, ``grasp`` an object, ``place`` at a
location, the hand left to ``auto``. The names always exist (the calls are valid); whether they make sense is left
to chance. It never says "done" early.
"""

from __future__ import annotations

from ctm_mcp.robot.catalog import LOCATIONS
from ctm_mcp.robot.tools import REGISTRY

from .episode import EpisodeContext


class RandomPlanner:
    """Uniformly random move_to / grasp / place calls with existing names, a fixed budget, a seeded RNG."""

    name = "random"

    async def run(self, ctx: EpisodeContext) -> None:
        scene = await ctx.call("query_scene", {})
        objects = sorted(o["name"] for o in scene.content.get("objects", []))
        locations = list(LOCATIONS)
        # Every motion tool that has something to act on (no grasp in a scene without objects).
        tools = [t for t in REGISTRY.values() if t.subject_names(locations, objects)]
        for _ in range(ctx.budget):
            tool = ctx.rng.choice(tools)
            await ctx.call(tool.name, {tool.subject: ctx.rng.choice(tool.subject_names(locations, objects))})


__all__ = ["RandomPlanner"]
