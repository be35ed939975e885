"""The random planner: valid-looking tool calls drawn at random, a floor for the other planners.

It reads the scene once (``query_scene``, recorded as a call of the episode) for the object names, then issues
:func:`~ctm_mcp.evaluation.episode.step_budget` motion calls (twice the gold plan's, at least 4), each drawn with the
episode's seeded RNG: a tool uniformly from move_to / grasp / place, then its argument uniformly: ``move_to`` a
location or an object, ``grasp`` an object, ``place`` at a location, the hand left to ``auto``. The names always
exist (the calls are valid); whether they make sense is left to chance. It never says "done" early.
"""

from __future__ import annotations

from ctm_mcp.robot.catalog import LOCATIONS

from .episode import EpisodeContext


class RandomPlanner:
    """Uniformly random move_to / grasp / place calls with existing names, a fixed budget, a seeded RNG."""

    name = "random"

    async def run(self, ctx: EpisodeContext) -> None:
        scene = await ctx.call("query_scene", {})
        objects = sorted(o["name"] for o in scene.content.get("objects", []))
        locations = list(LOCATIONS)
        for _ in range(ctx.budget):
            tool = ctx.rng.choice(("move_to", "grasp", "place") if objects else ("move_to", "place"))
            if tool == "move_to":
                await ctx.call(tool, {"target": ctx.rng.choice(locations + objects)})
            elif tool == "grasp":
                await ctx.call(tool, {"object": ctx.rng.choice(objects)})
            else:
                await ctx.call(tool, {"location": ctx.rng.choice(locations)})


__all__ = ["RandomPlanner"]
