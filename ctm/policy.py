"""Policy gate: turn a verdict into execute / refuse.

    execute  ⇔  predicted = success  ∧  certainty ≥ γ
    refuse   otherwise, with reason = the predicted failure class, or "uncertain" when success is predicted below γ

A timed-out verdict is decided the same way from its cached synchrony vector (the paper's safe-pass lets the action
proceed); ``refuse_on_timeout`` refuses it instead, with reason "timeout".
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel

from .verdict import Verdict

Reason = Literal["infeasible", "unsafe", "fail", "uncertain", "timeout"]


class GateDecision(BaseModel):
    """What the router does with a tool call."""

    decision: Literal["execute", "refuse"]
    reason: Reason | None = None
    predicted: str
    certainty: float
    gamma: float
    safe_pass: bool


def policy_gate(verdict: Verdict, gamma: float, refuse_on_timeout: bool = False) -> GateDecision:
    """Execute only a predicted success whose certainty reaches γ."""
    common = dict(predicted=verdict.predicted, certainty=verdict.certainty, gamma=gamma, safe_pass=verdict.safe_pass)
    if verdict.timed_out and (refuse_on_timeout or verdict.source == "none"):
        return GateDecision(decision="refuse", reason="timeout", **common)
    if verdict.predicted != "success":
        return GateDecision(decision="refuse", reason=verdict.predicted, **common)
    if verdict.certainty < gamma:
        return GateDecision(decision="refuse", reason="uncertain", **common)
    return GateDecision(decision="execute", **common)
