"""The gate on the motion tools (``--gate on|off|shadow``): one protocol, one verdict, two gates.

Data flows one way: sensors -> ``ctm/`` -> gate verdict -> ``server/`` dispatch -> ``robot/`` skill -> log.

==================  =================================================================================================
module              what
==================  =================================================================================================
``protocol``        :class:`MotionGate` (``decide``, ``after_motion``, ``assess``, ``reset``, ``last_trace``; all on
                    the robot thread), :class:`NoGate` (``--gate off``), :class:`GateUnavailableError`
``verdict``         :class:`GateVerdict`: one decision on one call; it renders the result's ``gate`` field, the
                    ``assess`` report, the ``/ctm/gate`` message and the ``ctm://last_trace`` resource
``thinking``        :class:`~.thinking.ThinkingGate`: ``on`` and ``shadow``, the trained CTM (loads torch)
==================  =================================================================================================

:func:`make_gate` builds the gate of a mode; it raises :class:`GateUnavailableError` when the weights are missing or
do not match. Importing this package does not load the thinking layer: ``thinking`` is imported for ``on`` and
``shadow`` only.
"""

from __future__ import annotations

from pathlib import Path

from ctm_mcp.schemas.vocabulary import GATE_MODES, GateMode

from .protocol import GateUnavailableError, MotionGate, NoGate
from .verdict import GateVerdict, checks_assessment


def make_gate(mode: str, weights: Path | None = None, gamma: float | None = None,
              deadline_s: float | None = None) -> MotionGate:
    """The gate for ``--gate MODE``; :class:`GateUnavailableError` when it cannot run (no or mismatched weights)."""
    if mode == "off":
        return NoGate()
    if mode in ("on", "shadow"):
        from .thinking import ThinkingGate

        return ThinkingGate(mode, weights=weights, gamma=gamma, deadline_s=deadline_s)  # type: ignore[arg-type]
    raise GateUnavailableError(f"unknown gate mode {mode!r}: use one of {', '.join(GATE_MODES)}")


__all__ = ["GATE_MODES", "GateMode", "GateUnavailableError", "GateVerdict", "MotionGate", "NoGate", "checks_assessment",
           "make_gate"]
