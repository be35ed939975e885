"""What the dispatcher needs from a gate (:class:`MotionGate`), and the gate of ``--gate off`` (:class:`NoGate`).

Every method runs on the robot thread (the thread that owns the simulation, so a gate may read the sensors and
render). The dispatcher calls them in this order for a motion: the call is bound first (an unknown name is an
``unknown_target`` error, never a verdict); then

* :meth:`MotionGate.decide` before anything moves: ``None``, or a :class:`~.verdict.GateVerdict` whose decision is
  ``execute`` / ``safe_pass`` (the motion runs) or ``refuse`` (in mode ``on`` the call returns ``refused_by_gate``
  and nothing moves; in ``shadow`` it runs anyway);
* :meth:`MotionGate.after_motion` with the outcome (``None`` when it never ran): the
  :class:`~ctm_mcp.schemas.log.GateMsg` to log on ``/ctm/gate``, so a shadow gate's prediction sits beside what
  happened.

:meth:`MotionGate.assess` judges a call without running it or advancing the thinking state (the ``assess`` tool);
:meth:`MotionGate.reset` starts the thinking over in a new world; :meth:`MotionGate.last_trace` is the
``ctm://last_trace`` resource.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from ctm_mcp.schemas.vocabulary import GateMode

if TYPE_CHECKING:  # the robot layer is the dispatcher's to import, not this contract's
    from ctm_mcp.robot import KitchenRobot, SkillOutcome
    from ctm_mcp.robot.tools import MotionCall
    from ctm_mcp.schemas.log_messages import GateMsg

    from .verdict import GateVerdict


class GateUnavailableError(RuntimeError):
    """The requested gate cannot run (no or mismatched weights), or the gate that runs cannot do what was asked
    (``assess`` with ``--gate off``)."""


@runtime_checkable
class MotionGate(Protocol):
    """A gate on the motion tools (``isinstance`` checks that an object has every member)."""

    mode: GateMode

    def decide(self, call_id: int, call: MotionCall, robot: KitchenRobot) -> GateVerdict | None:
        """Decide on a bound call before anything moves (the thinking state advances)."""
        ...

    def after_motion(self, verdict: GateVerdict | None, outcome: SkillOutcome | None,
                     is_error: bool) -> GateMsg | None:
        """The motion's outcome (``None`` when it never ran: refused, or the robot raised); returns what to log."""
        ...

    def assess(self, call: MotionCall, robot: KitchenRobot) -> GateVerdict:
        """The verdict on a bound call without running it and without advancing the thinking state;
        :class:`GateUnavailableError` when this gate does not think."""
        ...

    def reset(self) -> None:
        """A new world: the thinking starts over."""
        ...

    def last_trace(self) -> dict[str, Any] | None:
        """The latest decision with its per-slab trace and, once known, the call's outcome (None before any)."""
        ...


class NoGate:
    """``--gate off``: every motion runs, nothing is decided or logged, and there is nothing to assess."""

    mode: GateMode = "off"

    def decide(self, call_id: int, call: MotionCall, robot: Any) -> GateVerdict | None:
        return None

    def after_motion(self, verdict: GateVerdict | None, outcome: Any, is_error: bool) -> GateMsg | None:
        return None

    def assess(self, call: MotionCall, robot: Any) -> GateVerdict:
        raise GateUnavailableError("assess needs the thinking layer, and this server runs with --gate off.")

    def reset(self) -> None:
        return None

    def last_trace(self) -> dict[str, Any] | None:
        return None


__all__ = ["GateUnavailableError", "MotionGate", "NoGate"]
