"""The oracle planner: the task's gold plan, call by call. It measures the execution layer alone.

Every call of the gold plan is issued, in order, whatever the earlier ones returned: a failed call is recorded and
the next one is issued anyway. Stopping at the first failure would hide how the later skills fare (a failed
``move_to`` that still ended at the location lets the grasp after it run); going on costs nothing in honesty, since
the follow-on failures are recorded as what they are (``not_at_location``, ``hand_empty``, ...) and the goal check
decides the episode.
"""

from __future__ import annotations

from .episode import EpisodeContext


class OraclePlanner:
    """Issues the gold plan of the episode's task, every call, in order."""

    name = "oracle"

    async def run(self, ctx: EpisodeContext) -> None:
        for call in ctx.task.gold_plan:
            await ctx.call(call.tool, dict(call.arguments))


__all__ = ["OraclePlanner"]
