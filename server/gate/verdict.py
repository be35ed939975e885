"""The gate's one verdict type: a decision on one motion call, and every form it is shown in.

The thinking layer's :class:`~ctm_mcp.ctm.verdict.Verdict` (what the CTM predicts, how sure it is, its per-slab
trace) plus what the gate made of it (the decision under γ, the policy's reason, the refusal message) and the call
it is about. It renders itself as

* :meth:`GateVerdict.report`: the ``gate`` field of a motion's result (:class:`~ctm_mcp.schemas.tools.GateReport`);
* :meth:`GateVerdict.assessment`: the ``assess`` tool's result (:class:`~ctm_mcp.schemas.tools.AssessReport`);
* :meth:`GateVerdict.log_message`: the ``/ctm/gate`` message (:class:`~ctm_mcp.schemas.log.GateMsg`), with the
  call's real outcome;
* :meth:`GateVerdict.trace_record`: the ``ctm://last_trace`` resource.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ctm_mcp.schemas import tools as T
from ctm_mcp.schemas.log_messages import GateMsg
from ctm_mcp.schemas.vocabulary import OUTCOME_SUCCESS, GateDecisionKind, GateMode

if TYPE_CHECKING:
    from ctm_mcp.ctm.verdict import Verdict
    from ctm_mcp.robot import SkillOutcome
    from ctm_mcp.robot.tools import MotionCall


@dataclass(frozen=True, eq=False)
class GateVerdict:
    """One decision of the gate about one motion call."""

    mode: GateMode                  # on / shadow
    decision: GateDecisionKind      # execute / refuse / safe_pass (assess: execute / refuse)
    thought: Verdict                # the CTM's verdict
    call: MotionCall
    gamma: float                    # the certainty an execute needs
    sense_ms: float                 # wall time of the sensor read (rendering included)
    reason: str | None = None       # the policy's reason for a refusal (a failure class, uncertain, timeout)
    message: str = ""               # for a refusal: why, in words the client can act on
    call_id: int | None = None
    sim_time_s: float | None = None  # when it was decided

    @property
    def refuses(self) -> bool:
        """Whether the call must not run: refused by a gate that is ``on`` (``shadow`` only records)."""
        return self.decision == "refuse" and self.mode == "on"

    def report(self) -> T.GateReport:
        """The ``gate`` field of the motion's result (or of the failure of a refused one)."""
        v = self.thought
        return T.GateReport(
            mode=self.mode, decision=self.decision, predicted=v.predicted, certainty=v.certainty,
            epsilon=round(v.epsilon, 4), gamma=self.gamma, slabs=v.slabs, ticks=v.ticks, branches=v.branches,
            winner=v.winner, probabilities=dict(v.probabilities), latency_ms=v.latency_ms,
            sense_ms=round(self.sense_ms, 3),
            details={"trace": [t.model_dump() for t in v.trace], "timed_out": v.timed_out, "halted": v.halted,
                     "reason": self.reason})

    def assessment(self) -> T.AssessReport:
        """The ``assess`` tool's result: how the gate judges the call, without running it."""
        v = self.thought
        probabilities = _rounded(v.probabilities)
        return T.AssessReport(
            tool=self.call.name, arguments=self.call.args.model_dump(exclude={"wait"}), decision=self.decision,
            predicted=v.predicted, p_success=probabilities.get(OUTCOME_SUCCESS, 0.0),
            certainty=round(v.certainty, 4), epsilon=round(v.epsilon, 4), gamma=self.gamma, slabs=v.slabs,
            ticks=v.ticks, branches=v.branches, winner=v.winner, probabilities=probabilities,
            latency_ms=round(v.latency_ms, 3), sense_ms=round(self.sense_ms, 3))

    def log_message(self, outcome: SkillOutcome | None, is_error: bool) -> GateMsg:
        """The ``/ctm/gate`` message: the verdict beside the call's real outcome (None: it never ran)."""
        return GateMsg.from_verdict(
            self.thought, tool=self.call.name, decision=self.decision, arguments=self.call.arguments(),
            call_id=self.call_id, sim_time_s=self.sim_time_s, mode=self.mode, gamma=self.gamma,
            outcome=None if outcome is None else outcome.outcome_class,
            outcome_is_error=is_error if outcome is not None else None)

    def trace_record(self, outcome: SkillOutcome | None) -> dict[str, Any]:
        """The ``ctm://last_trace`` resource: the decision with its per-slab trace and the call's outcome."""
        v = self.thought
        return {
            "decision": self.decision, "predicted": v.predicted, "certainty": round(v.certainty, 4),
            "epsilon": round(v.epsilon, 4), "gamma": self.gamma, "slabs": v.slabs, "ticks": v.ticks,
            "branches": v.branches, "winner": v.winner, "latency_ms": round(v.latency_ms, 3),
            "sense_ms": round(self.sense_ms, 3), "probabilities": _rounded(v.probabilities),
            "timed_out": v.timed_out, "halted": v.halted, "mode": self.mode, "reason": self.reason,
            "trace": [t.model_dump() for t in v.trace],
            "call_id": self.call_id, "tool": self.call.name, "arguments": self.call.arguments(),
            "outcome": None if outcome is None else outcome.outcome_class,
            "outcome_reason": None if outcome is None else outcome.reason.value,
        }


def checks_assessment(call: MotionCall, refusal: SkillOutcome, gamma: float) -> T.AssessReport:
    """The ``assess`` result for a call the robot's precondition checks refuse: infeasible, P(success) = 0, with
    the checks' reason and message; the thinking layer is not asked (it judges only calls that can be tried)."""
    return T.AssessReport(
        tool=call.name, arguments=call.args.model_dump(exclude={"wait"}), decision="refuse", source="checks",
        reason=refusal.reason.value, message=refusal.message, predicted=refusal.outcome_class, p_success=0.0,
        certainty=1.0, epsilon=0.0, gamma=gamma, slabs=0, ticks=0, branches=0, winner=None,
        probabilities={refusal.outcome_class: 1.0}, latency_ms=0.0, sense_ms=0.0)


def _rounded(probabilities: dict[str, float]) -> dict[str, float]:
    return {k: round(p, 4) for k, p in probabilities.items()}


__all__ = ["GateVerdict", "checks_assessment"]
