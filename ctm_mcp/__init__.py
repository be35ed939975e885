"""ctm-mcp: an MCP server for a simulated humanoid, with a Continuous Thought Machine gating every motion.

The layers live in the repository's top-level folders and install as subpackages of this one:
``ctm_mcp.schemas`` (the contract), ``ctm_mcp.robot`` (simulation, model, control, skills),
``ctm_mcp.ctm`` (the thinking layer), ``ctm_mcp.server`` (MCP, gate dispatch, logging, CLI) and
``ctm_mcp.evaluation`` (SayCan tasks, planners, metrics).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ctm-mcp")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
