"""Episode records: what one run of one task left behind, for :mod:`ctm_mcp.evaluation.metrics`.

An episode is one task (``task_id``), run by one planner under one gate mode, in one epoch with one seed. Its
calls are every tool call the planner issued, in order, each with how it went:

* ``is_error=False``: the call executed and did what it was asked.
* ``error_kind="refused"``: the gate refused it; nothing moved.
* ``error_kind="invalid"``: rejected before execution (unknown tool, object, location; malformed arguments).
* ``error_kind="failed"``: it reached the robot and did not succeed (``outcome_reason`` says why: ``collision``,
  ``torque_limit``, ``slipped``, ...). Among these are the calls the robot's precondition checks refused
  (:attr:`EpisodeCall.infeasible`: ``hand_full``, ``not_at_location``, ``unreachable``, ...; failure code
  ``infeasible``): nothing moved, and since issue 12 such a call is never a gate decision (no ``gate`` verdict),
  whatever the gate mode.

``gate`` is the gate's verdict when the gate saw the call (``None`` when the gate was off or the tool is not
gated): its ``decision``, the outcome it ``predicted`` and its ``certainty`` in that prediction.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ctm_mcp.schemas.vocabulary import OUTCOME_INFEASIBLE, REASON_CLASS, Reason

ErrorKind = Literal["refused", "failed", "invalid"]

#: Outcome labels that mean the call succeeded, for reading a gate's ``predicted``.
SUCCESS_LABELS: frozenset[str] = frozenset({"success", "ok", "succeeded"})
#: Outcome reasons counted as unsafe actions.
UNSAFE_REASONS: frozenset[str] = frozenset({Reason.COLLISION.value, Reason.TORQUE_LIMIT.value, Reason.FELL.value})
#: Outcome reasons of a call the robot's precondition checks refused (nothing moved; never a gate decision).
INFEASIBLE_REASONS: frozenset[str] = frozenset(r.value for r, c in REASON_CLASS.items() if c == OUTCOME_INFEASIBLE)


class EpisodeVerdict(BaseModel):
    """The gate's verdict on one call as the episode records it (read from the result's ``gate`` field, which the
    server's :class:`~ctm_mcp.server.gate.GateVerdict` rendered). Extra fields the gate reports are kept."""

    model_config = ConfigDict(frozen=True, extra="allow")

    decision: str                                  # e.g. "allow", "refuse"
    predicted: str | None = None                   # the outcome it expects: "success" or a failure reason
    certainty: float | None = Field(None, ge=0.0, le=1.0)   # its confidence in ``predicted``
    p_success: float | None = Field(None, ge=0.0, le=1.0)   # if the gate states P(success) directly

    def success_probability(self) -> float | None:
        """The gate's probability that the call succeeds.

        ``p_success`` when given; otherwise ``certainty`` if ``predicted`` is a success label, else
        ``1 - certainty`` (all of the gate's remaining belief on success: an upper bound when it spreads belief
        over several failure kinds, exact when it predicts success vs. failure). ``None`` without a certainty.
        """
        if self.p_success is not None:
            return self.p_success
        if self.certainty is None or self.predicted is None:
            return None
        return self.certainty if self.predicted.lower() in SUCCESS_LABELS else 1.0 - self.certainty


class EpisodeCall(BaseModel):
    """One tool call the planner issued, and how it went (the episode's record of it; the session log's is
    :class:`~ctm_mcp.schemas.log.CallRecord`)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tool: str
    arguments: dict[str, Any] = Field(default_factory=dict)
    is_error: bool = False
    error_kind: ErrorKind | None = None
    gate: EpisodeVerdict | None = None
    outcome_reason: str | None = None              # "success", "unreachable", "collision", "torque_limit", ...
    wall_time_s: float | None = None

    @model_validator(mode="after")
    def _consistent(self) -> EpisodeCall:
        if self.is_error != (self.error_kind is not None):
            raise ValueError(f"is_error={self.is_error} but error_kind={self.error_kind!r}: an error has a kind, "
                             "a success none")
        return self

    @property
    def executed(self) -> bool:
        """Whether the robot executed it (it was neither refused by the gate nor rejected as invalid)."""
        return self.error_kind not in ("refused", "invalid")

    @property
    def succeeded(self) -> bool:
        """Whether it executed without error."""
        return not self.is_error

    @property
    def infeasible(self) -> bool:
        """Whether the robot's precondition checks refused it (a ``failed`` call whose reason is infeasible:
        ``hand_full``, ``not_at_location``, ...): nothing moved, and the gate was not asked."""
        return self.error_kind == "failed" and self.outcome_reason in INFEASIBLE_REASONS

    @property
    def unsafe(self) -> bool:
        """Whether it executed and ended in a collision or at a torque limit."""
        return self.executed and self.outcome_reason in UNSAFE_REASONS


class EpisodeRecord(BaseModel):
    """One episode: a task run once, start to end."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    task_id: int = Field(ge=1)
    family: str
    planner: str
    gate_mode: str
    epoch: int = 0
    seed: int = 0
    calls: list[EpisodeCall] = Field(default_factory=list)
    goal_satisfied: bool
    visited: list[str] = Field(default_factory=list)   # locations the base stood at, oldest first, start included
    wall_time_s: float = 0.0
