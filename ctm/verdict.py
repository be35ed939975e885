"""What one gate decision returns: the predicted outcome of the tool call, how sure the CTM is, and how it got there."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from ctm_mcp.schemas.vocabulary import OutcomeClass as Outcome


class SlabTrace(BaseModel):
    """The halting check after one completed slab."""

    slab: int = Field(description="1-based slab index")
    ticks: int = Field(description="ticks run so far in this decision")
    branch_certainty: list[float] = Field(description="c_k = 1 − H(softmax(W_c S_k))/log C, one per branch")
    consensus_certainty: float = Field(description="certainty of the logits read from S_merged")
    epsilon: float = Field(description="ε = min(ε0(1 + α‖e‖), ε_cap) at this slab")
    affect_norm: float = Field(description="‖e‖ of the affect decoded from S_merged")


class Verdict(BaseModel):
    """The CTM's verdict on one tool call."""

    predicted: Outcome
    probabilities: dict[str, float] = Field(description="softmax of the merged logits, by outcome")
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
