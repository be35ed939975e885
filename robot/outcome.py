"""What a skill returns: success, a reason from a fixed set (the vocabulary's :class:`Reason`), how long it took in
simulated time, and its final error."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ctm_mcp.schemas.vocabulary import OUTCOME_CLASSES, OutcomeClass, Reason

__all__ = ["OUTCOME_CLASSES", "OutcomeClass", "Reason", "SkillOutcome"]


@dataclass
class SkillOutcome:
    """The typed result of one skill call."""

    skill: str
    success: bool
    reason: Reason
    message: str
    duration_s: float = 0.0          # simulated time the skill ran
    final_error: float = 0.0         # metres (base or hand position error, or object displacement)
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def outcome_class(self) -> OutcomeClass:
        return self.reason.outcome_class

    def as_dict(self) -> dict[str, Any]:
        return {
            "skill": self.skill, "success": self.success, "reason": self.reason.value,
            "outcome": self.outcome_class, "message": self.message, "duration_s": round(self.duration_s, 4),
            "final_error": round(self.final_error, 5), "details": self.details,
        }
