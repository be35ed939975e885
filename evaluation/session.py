"""One ``ctm-mcp-server --sim`` subprocess and the SDK's own MCP client on its stdio, as the evaluation uses them.

An :class:`EvalServer` starts the real server (``python -m ctm_mcp.server.cli --sim --gate MODE``), connects the
official client (:class:`mcp.Client` over :func:`mcp.client.stdio.stdio_client`) and turns every tool result into a
:class:`ToolOutcome`. It is reused across the episodes of a run (``reset_scene`` between them); when the process
dies or the transport breaks, :meth:`EvalServer.call` raises :class:`ServerDied` and :meth:`EvalServer.restart`
brings up a fresh one.

How a result becomes a :class:`~ctm_mcp.evaluation.records.EpisodeCall` (:meth:`ToolOutcome.call_record`):

=============================================  ================  ===================================================
result                                         ``error_kind``    ``outcome_reason``
=============================================  ================  ===================================================
not an error                                   none              the motion report's ``reason`` (``reached``, ...)
``refused_by_gate``                            ``refused``       ``refused_by_gate``
``invalid_arguments``, ``unknown_target``      ``invalid``       the code
any other code (``infeasible``, ``unsafe``,    ``failed``        the motion report's ``reason`` when the robot
``failed``, ``diverged``, ``stopped``, ...)                      reported one (``collision``, ``no_ik``, ...), else
                                                                 the code
=============================================  ================  ===================================================

An ``infeasible`` call (the robot's precondition checks refused it: ``hand_full``, ``not_at_location``, ...) moved
nothing and, since issue 12, never reaches the gate in any mode: it carries no ``gate`` verdict and is not a
``refused_by_gate`` (``EpisodeCall.infeasible`` tells it apart from the calls that ran and failed).

The gate's verdict comes from the motion report's ``gate`` field (executed calls, gate ``on`` or ``shadow``) or
the failure's ``gate`` field (refused calls).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from mcp import Client
from mcp.client.stdio import StdioServerParameters, stdio_client

from .records import EpisodeCall, EpisodeVerdict

#: Failure codes that mean the call never reached the robot because its names or arguments were wrong.
INVALID_CODES: frozenset[str] = frozenset({"invalid_arguments", "unknown_target"})
#: The failure code of a call the gate refused.
REFUSED_CODE = "refused_by_gate"
#: Seconds a single tool call may take before the client gives up (a long motion runs a few seconds of wall time).
DEFAULT_CALL_TIMEOUT_S = 600.0
#: Seconds the server gets to start (it builds the MuJoCo model and loads the gate's weights).
DEFAULT_START_TIMEOUT_S = 180.0


class ServerDied(RuntimeError):
    """The server process exited, or its transport broke, in the middle of a call."""


@dataclass(frozen=True)
class ToolOutcome:
    """What one tool call returned: its structured content, and whether it was an error."""

    tool: str
    arguments: dict[str, Any]
    is_error: bool
    content: dict[str, Any]          # the structured content (the result model, or a ToolFailure)
    text: str                        # the first line of the text block
    wall_time_s: float

    @property
    def failure_code(self) -> str | None:
        """The ``ToolFailure.error`` code of an error result (``"unparsed"`` when it carries none)."""
        if not self.is_error:
            return None
        return str(self.content.get("error") or "unparsed")

    @property
    def motion(self) -> dict[str, Any] | None:
        """The motion report: the result of a motion that succeeded, or the one inside a failure."""
        if not self.is_error:
            return self.content if "skill" in self.content else None
        return self.content.get("motion")

    @property
    def robot(self) -> dict[str, Any] | None:
        """The robot summary after the call (location, holding), when the result carries one."""
        motion = self.motion
        if motion is not None:
            return motion.get("robot")
        return self.content.get("robot") if not self.is_error else None

    @property
    def gate(self) -> dict[str, Any] | None:
        """The gate's report on the call, if the gate saw it."""
        motion = self.motion
        if motion is not None and motion.get("gate"):
            return motion["gate"]
        return self.content.get("gate") if self.is_error else None

    @property
    def error_kind(self) -> str | None:
        code = self.failure_code
        if code is None:
            return None
        if code == REFUSED_CODE:
            return "refused"
        if code in INVALID_CODES:
            return "invalid"
        return "failed"

    @property
    def outcome_reason(self) -> str | None:
        motion = self.motion
        if motion is not None and motion.get("reason"):
            return str(motion["reason"])
        return self.failure_code

    def gate_verdict(self) -> EpisodeVerdict | None:
        """The gate's report as a :class:`EpisodeVerdict` of the episode record."""
        gate = self.gate
        if not gate:
            return None
        probabilities = gate.get("probabilities") or {}
        p_success = probabilities.get("success")
        certainty = gate.get("certainty")
        return EpisodeVerdict(decision=str(gate.get("decision")), predicted=gate.get("predicted"),
                           certainty=None if certainty is None else min(max(float(certainty), 0.0), 1.0),
                           p_success=None if p_success is None else min(max(float(p_success), 0.0), 1.0))

    def call_record(self) -> EpisodeCall:
        """This call as a record of the episode (see the module docstring for the mapping)."""
        return EpisodeCall(tool=self.tool, arguments=dict(self.arguments), is_error=self.is_error,
                          error_kind=self.error_kind, gate=self.gate_verdict(), outcome_reason=self.outcome_reason,
                          wall_time_s=round(self.wall_time_s, 4))


def _first_text(result: Any) -> str:
    for block in getattr(result, "content", None) or ():
        if getattr(block, "type", "") == "text":
            return block.text
    return ""


def _structured(result: Any) -> dict[str, Any]:
    content = getattr(result, "structured_content", None)
    if isinstance(content, dict):
        return content
    text = _first_text(result)          # the sentence, then the same JSON (README: "Results")
    _, _, tail = text.partition("\n")
    with contextlib.suppress(ValueError):
        parsed = json.loads(tail)
        if isinstance(parsed, dict):
            return parsed
    return {"message": text}


def server_command(gate: str, log_dir: Path, extra_args: tuple[str, ...] = ()) -> list[str]:
    """The argv of the server an :class:`EvalServer` runs. Its log is written on a thread of the server
    (``--log-writer thread``; ``extra_args`` may say otherwise): the evaluation runs one server per core, so a
    writer process would find no idle core and only add the hand-over to the same work."""
    return [sys.executable, "-m", "ctm_mcp.server.cli", "--sim", "--gate", gate, "--log-dir", str(log_dir),
            "--log-writer", "thread", *extra_args]


@dataclass
class EvalServer:
    """One server subprocess and the client connected to it. Use from one task: start, call, restart, close."""

    gate: str
    log_dir: Path
    stderr_path: Path
    extra_args: tuple[str, ...] = ()
    call_timeout_s: float = DEFAULT_CALL_TIMEOUT_S
    start_timeout_s: float = DEFAULT_START_TIMEOUT_S
    restarts: int = 0
    tools: frozenset[str] = frozenset()
    _stack: contextlib.AsyncExitStack | None = field(default=None, repr=False)
    _client: Client | None = field(default=None, repr=False)
    _errlog: TextIO | None = field(default=None, repr=False)

    async def start(self) -> None:
        """Start the server and connect; lists its tools (so a planner can ask whether ``assess`` exists)."""
        import anyio

        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.stderr_path.parent.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        env.pop("CTM_MCP_AUTH_TOKEN", None)
        argv = server_command(self.gate, self.log_dir, self.extra_args)
        params = StdioServerParameters(command=argv[0], args=argv[1:], env=env)
        stack = contextlib.AsyncExitStack()
        try:
            self._errlog = stack.enter_context(open(self.stderr_path, "a", encoding="utf-8"))
            client = Client(stdio_client(params, errlog=self._errlog), read_timeout_seconds=self.call_timeout_s)
            # (the handshake inside enter_async_context is bounded by the client's read timeout; a cancel scope
            # must not straddle it, since the client opens its own task group there)
            self._client = await stack.enter_async_context(client)
            with anyio.fail_after(self.start_timeout_s):
                listed = await self._client.list_tools()
        except BaseException as exc:
            self._client = None
            with contextlib.suppress(Exception):
                await stack.aclose()
            if isinstance(exc, Exception):
                raise ServerDied(f"the server did not start: {type(exc).__name__}: {exc}; stderr: "
                                 f"{self.stderr_tail()}") from exc
            raise
        self._stack = stack
        self.tools = frozenset(t.name for t in listed.tools)

    async def close(self) -> None:
        """Disconnect; the SDK's stdio client ends the server process."""
        stack, self._stack, self._client = self._stack, None, None
        if stack is not None:
            with contextlib.suppress(Exception):
                await stack.aclose()

    async def restart(self) -> None:
        """A fresh server process, after one died."""
        await self.close()
        self.restarts += 1
        await self.start()

    async def call(self, tool: str, arguments: dict[str, Any] | None = None) -> ToolOutcome:
        """Call one tool. A tool failure is an outcome with ``is_error``; a dead server raises :class:`ServerDied`."""
        if self._client is None:
            raise ServerDied("the server is not running")
        arguments = dict(arguments or {})
        t0 = time.perf_counter()
        try:
            result = await self._client.call_tool(tool, arguments)
        except Exception as exc:   # transport closed, process gone, timeout: the session cannot be trusted
            raise ServerDied(f"{tool} {arguments}: {type(exc).__name__}: {exc}; stderr: {self.stderr_tail()}") from exc
        wall = time.perf_counter() - t0
        return ToolOutcome(tool, arguments, bool(result.is_error), _structured(result),
                           _first_text(result).split("\n", 1)[0], wall)

    def stderr_tail(self, n: int = 600) -> str:
        try:
            return " ".join(self.stderr_path.read_text(errors="replace")[-n:].split())
        except OSError:
            return ""


__all__ = ["EvalServer", "ToolOutcome", "ServerDied", "server_command", "INVALID_CODES", "REFUSED_CODE"]
