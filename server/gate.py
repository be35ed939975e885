"""The hook where the thinking layer's gate decides on a motion before it runs (``--gate on|off|shadow``).

Data flows one way: sensors -> ``ctm/`` -> gate verdict -> ``server/`` dispatch -> ``robot/`` skill -> log. The
dispatcher calls :meth:`MotionGate.before_motion` on the robot thread (the thread that owns the simulation, so the
gate may read sensors and render) right before a motion tool's skill runs, with the tool name, its validated
arguments and the robot. Nothing has moved yet:

* ``None``, or a :class:`GateVerdict` with ``decision`` ``execute`` / ``safe_pass``: the motion runs;
* ``refuse``: in mode ``on`` the call returns an error result (``refused_by_gate``) with the verdict's message and
  nothing moves; in mode ``shadow`` the motion runs anyway (the verdict is only recorded).

After the motion (or the refusal) :meth:`MotionGate.after_motion` gets the outcome, so a shadow gate can score its
prediction; the :class:`~ctm_mcp.schemas.log.GateMsg` it returns is logged on ``/ctm/gate``.

``on`` and ``shadow`` are :class:`~ctm_mcp.server.thinking.ThinkingGate` (the trained CTM); ``off`` is
:class:`NoGate`. :func:`make_gate` raises :class:`GateUnavailableError` when the weights are missing or do not match.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

from pydantic import BaseModel

from ctm_mcp.schemas.log import GateMsg

if TYPE_CHECKING:  # the robot layer is imported by the dispatcher, not by this contract
    from ctm_mcp.robot import KitchenRobot, SkillOutcome

GateMode = Literal["on", "off", "shadow"]
GATE_MODES: tuple[str, ...] = ("on", "off", "shadow")


class GateUnavailableError(RuntimeError):
    """The requested gate mode cannot run (the thinking layer is not wired in, or its weights are missing)."""


@dataclass
class GateVerdict:
    """One decision of the gate about one motion call."""

    decision: Literal["execute", "refuse", "safe_pass"]
    message: str = ""  # for a refusal: why, in words the client can act on
    predicted: str | None = None  # success / infeasible / unsafe / fail
    certainty: float | None = None
    probabilities: dict[str, float] | None = None
    latency_ms: float | None = None
    details: dict[str, Any] = field(default_factory=dict)  # slabs, ticks, trace: copied into the tool result


class MotionGate(Protocol):
    """What the dispatcher needs from a gate. Both methods run on the robot thread."""

    mode: GateMode

    def before_motion(self, call_id: int, tool: str, arguments: BaseModel, robot: KitchenRobot) -> GateVerdict | None:
        """Decide on ``tool`` called with ``arguments`` (the validated argument model) before anything moves."""
        ...

    def after_motion(
        self,
        call_id: int,
        tool: str,
        arguments: BaseModel,
        verdict: GateVerdict | None,
        outcome: SkillOutcome | None,
        is_error: bool,
    ) -> GateMsg | None:
        """The motion's outcome (``None`` when it never ran: refused, or the robot raised); returns what to log."""
        ...


class NoGate:
    """``--gate off``: every motion runs, nothing is decided or logged."""

    mode: GateMode = "off"

    def before_motion(self, call_id: int, tool: str, arguments: BaseModel, robot: Any) -> GateVerdict | None:
        return None

    def after_motion(self, call_id: int, tool: str, arguments: BaseModel, verdict: GateVerdict | None,
                     outcome: Any, is_error: bool) -> GateMsg | None:
        return None


def make_gate(mode: str, weights: Path | None = None, gamma: float | None = None,
              deadline_s: float | None = None) -> MotionGate:
    """The gate for ``--gate MODE``; :class:`GateUnavailableError` when it cannot run (no or mismatched weights)."""
    if mode == "off":
        return NoGate()
    if mode in ("on", "shadow"):
        from ctm_mcp.server.thinking import ThinkingGate

        return ThinkingGate(mode, weights=weights, gamma=gamma, deadline_s=deadline_s)  # type: ignore[arg-type]
    raise GateUnavailableError(f"unknown gate mode {mode!r}: use one of {', '.join(GATE_MODES)}")


__all__ = ["GATE_MODES", "GateMode", "GateUnavailableError", "GateVerdict", "MotionGate", "NoGate", "make_gate"]
