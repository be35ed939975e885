"""The server layer: MCP tools over the robot, the dispatch rules (one motion at a time, the latched e-stop, the gate
hook), the session log, replay, and the ``ctm-mcp-server`` / ``ctm-mcp-replay`` commands.

=======================  ==========================================================================================
module                   what
=======================  ==========================================================================================
``app``                  :func:`build_server`: the ten tools and four resources on an ``MCPServer``
``dispatch``             :class:`Dispatcher`: the rules between the tools and the robot
``failures``             :class:`ToolRejection`, :func:`failure`: the failure codes and hints a client sees
``robot_thread``         :class:`RobotThread`: the one thread that owns the simulation
``gate``                 the gate package: :class:`MotionGate`, :class:`GateVerdict`, :class:`NoGate`,
                         :func:`make_gate`; ``gate.thinking``: the trained CTM
``session``              :class:`RobotSession`: robot, log, gate and dispatcher, opened and closed together
``config``               :class:`ServerConfig`, :func:`load_config`
``http``                 the streamable-HTTP app, its bearer token and Host/Origin checks, uvicorn
``cli``                  ``ctm-mcp-server``
``mcap_log``             :class:`SessionLog`: the MCAP session log
``replay``               ``ctm-mcp-replay``: :func:`read_session`, the summary, the plot, :func:`rerun`
=======================  ==========================================================================================

The names below import lazily, so ``ctm-mcp-replay`` and the log reader start without loading the MCP SDK.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "build_server": "app", "Dispatcher": "dispatch", "ToolRejection": "dispatch", "RobotThread": "robot_thread",
    "GateVerdict": "gate", "MotionGate": "gate", "NoGate": "gate", "GateUnavailableError": "gate",
    "make_gate": "gate", "RobotSession": "session", "ServerConfig": "config", "load_config": "config",
    "SessionLog": "mcap_log", "install_signal_handlers": "mcap_log", "read_session": "replay", "rerun": "replay",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(name)
    return getattr(import_module(f"{__name__}.{module}"), name)
