"""What the dispatcher passes between the event loop and the robot thread: a call in flight, a job's cancellation
token, a motion's result (and the tool report or failure it becomes), the progress bridge, and the small
conversions they need."""

from __future__ import annotations

import asyncio
import io
import logging
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import anyio
import numpy as np

from ctm_mcp.schemas import log as L
from ctm_mcp.schemas import tools as T
from ctm_mcp.schemas.vocabulary import HALTED_REASONS
from ctm_mcp.server.failures import failure, outcome_failure_code, robot_error_failure
from ctm_mcp.server.gate import GateVerdict

_log = logging.getLogger("ctm_mcp.server.dispatch")

ProgressSink = Callable[[float, str | None], Awaitable[None]]


@dataclass
class CallTrace:
    """One call in flight, for the ``/mcp/calls`` record."""

    call_id: int
    tool: str
    arguments: dict[str, Any]
    wall_start_ns: int
    sim_start_s: float | None
    partial_result: dict[str, Any] | None = None  # what a cancelled call did before it ended (for the log)


@dataclass
class LookFrame:
    """What ``look`` returns: the report and the PNG bytes."""

    report: T.LookReport
    png: bytes


@dataclass
class MotionResult:
    """How a motion call ended on the robot thread: its outcome, or the error it raised, or the gate's refusal."""

    outcome: Any = None  # SkillOutcome
    error: BaseException | None = None
    verdict: GateVerdict | None = None
    refused: bool = False
    summary: T.RobotSummary | None = None
    sim_time_s: float = 0.0
    gate_record: L.GateMsg | None = None

    def report(self, tool: str, summary: T.RobotSummary) -> T.MotionReport:
        """The tool's report of a motion that succeeded; raises :class:`ToolRejection` for every other ending (the
        e-stop latched, refused by the gate, an error, an outcome that did not succeed). ``summary``: the robot as
        the report shows it."""
        gate = self.verdict.report() if self.verdict is not None else None
        if isinstance(self.error, _Latched):
            raise failure(tool, "estop_latched", f"{tool} refused: the emergency stop is latched.")
        if self.refused:
            v = self.verdict
            raise failure(tool, "refused_by_gate", f"{tool} refused by the gate: {v.message if v else ''}".strip(),
                          gate=gate)
        if self.error is not None:
            raise robot_error_failure(tool, self.error)
        o = self.outcome
        report = T.MotionReport(
            skill=o.skill, success=bool(o.success), reason=o.reason.value, outcome=o.outcome_class,
            message=str(o.message), duration_s=round(o.duration_s, 4), final_error=round(o.final_error, 5),
            details=L.to_jsonable(o.details or {}), robot=summary, sim_time_s=self.sim_time_s, gate=gate,
        )
        if report.success:
            return report
        reason = report.reason
        code = outcome_failure_code(o.reason, report.outcome)
        raise failure(tool, code, f"{tool} did not succeed ({reason}): {report.message}", hint_key=reason,
                      motion=report)


def _float(v: Any, default: float = 0.0) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return default
    return f if math.isfinite(f) else default


_JOINT_FIELDS = frozenset(L.JointStateMsg.model_fields) - {"timestamp"}


def _joint_state(sample: dict[str, Any]) -> L.JointStateMsg:
    return L.JointStateMsg(**{k: v for k, v in sample.items() if k in _JOINT_FIELDS})


def _png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="PNG", compress_level=3)
    return buf.getvalue()


class _ProgressBridge:
    """Carries the robot's progress callbacks (robot thread) to the event loop, newest value wins."""

    def __init__(self, sink: ProgressSink | None) -> None:
        self._sink = sink
        self._loop = asyncio.get_running_loop()
        self._event = anyio.Event()
        self._latest: tuple[float, str | None] | None = None
        self._sent = 0.0
        self._message: str | None = None

    def from_robot(self, fraction: float, message: str = "") -> None:
        """The robot's ``progress`` callback; runs on the robot thread, never blocks it."""
        self._latest = (_float(fraction), message or None)
        try:
            self._loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # loop closed at shutdown
            pass

    def _wake(self) -> None:
        self._event.set()  # the pump's current event (it replaces it after each wake)

    async def pump(self) -> None:
        if self._sink is None:
            return
        while True:
            await self._event.wait()
            self._event = anyio.Event()
            latest, self._latest = self._latest, None
            if latest is None:
                continue
            fraction = max(min(max(latest[0], 0.0), 1.0), self._sent)  # progress never goes back
            if fraction == self._sent and latest[1] == self._message:
                continue
            self._sent, self._message = fraction, latest[1]
            try:
                await self._sink(fraction, latest[1])
            except Exception:  # a broken client stream must not break the motion
                _log.debug("progress notification failed", exc_info=True)


def damp_if_halted(robot: Any, outcome: Any) -> None:
    """After a motion halted by a stop, a cancellation or a safety monitor, damp the robot to rest where it is
    (``robot.stop()``: 0.3 s of sim time with every trajectory dropped), so it holds still. The re-run of a log
    does the same, which keeps it deterministic."""
    reason = getattr(getattr(outcome, "reason", None), "value", getattr(outcome, "reason", None))
    if reason in HALTED_REASONS:
        robot.stop()


class JobToken:
    """One exclusive job's cancellation flag: set on the event loop by a cancelled call, read by that job alone on
    the robot thread, so a cancel can neither be lost to the job's own stop-clearing nor leak into the next job."""

    __slots__ = ("cancelled",)

    def __init__(self) -> None:
        self.cancelled = False


class _Latched(Exception):
    """The e-stop was latched between the call's check and its job starting."""


__all__ = ["CallTrace", "LookFrame", "JobToken", "ProgressSink", "damp_if_halted"]
