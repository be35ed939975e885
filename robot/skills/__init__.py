"""The robot's skills: what the MCP tools call. Each returns a :class:`~ctm_mcp.robot.outcome.SkillOutcome`."""

from .grasp import grasp
from .look import LookResult, look
from .navigate import navigate
from .place import place
from .posture import hold, stop
from .reach import reach

__all__ = ["LookResult", "grasp", "hold", "look", "navigate", "place", "reach", "stop"]
