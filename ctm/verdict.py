"""What one gate decision returns: the predicted outcome of the tool call, how sure the CTM is, and how it got there.

The per-slab trace is the session log's :class:`~ctm_mcp.schemas.log_messages.SlabTrace` (the one definition: the
``/ctm/gate`` message carries the same records)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from ctm_mcp.schemas.log_messages import SlabTrace
from ctm_mcp.schemas.vocabulary import OutcomeClass as Outcome

__all__ = ["Outcome", "SlabTrace", "Verdict"]


class Verdict(BaseModel):
    """The CTM's verdict on one tool call."""

    predicted: Outcome
    probabilities: dict[str, float] = Field(
        description="calibrated probability of each outcome: softmax of the merged logits over the fitted "
                    "temperature, P(success) then through the monotone map fitted on the validation scenes "
                    "(ctm/calibration.py); 'predicted' is the raw logits' argmax, which the policy reads, and can "
                    "differ from these probabilities' argmax")
    certainty: float = Field(description="1 − normalised entropy of the merged logits, in [0, 1]")
    epsilon: float = Field(description="halting threshold at the last completed slab")
    slabs: int = Field(description="slabs completed")
    ticks: int = Field(description="ticks this decision ran (up to the deadline when it timed out)")
    branches: int
    winner: int | None = Field(description="first branch over ε (the most certain if several crossed at once); "
                                           "the most certain branch when none crossed; None when no slab completed")
    halted: bool = Field(description="a branch crossed ε (else the slab limit or the deadline ended the thinking)")
    halt_slab: int | None = Field(None, description="1-based slab at which the winner crossed ε")
    latency_ms: float
    timed_out: bool = Field(description="the wall-clock deadline expired before the decision finished")
    safe_pass: bool = Field(description="the deadline expired after a slab of this call completed, and the verdict "
                                        "was read from that slab (the timeout safe-pass)")
    source: Literal["consensus", "slab_cache", "none"] = Field(
        description="where the synchrony vector read out came from: the consensus of the finished thinking, the "
                    "last completed slab of this call, or none (the deadline expired before the first slab: no "
                    "evidence, uniform probabilities, and the policy refuses with reason 'timeout')")
    committed: bool = Field(description="the persistent thought state advanced with this decision")
    affect: list[float] = Field(description="the affect vector e at the last completed slab")
    trace: list[SlabTrace]
