"""The thinking layer at the server's door: a trained CTM decides on every motion call before the robot moves.

Data flows one way: the robot's sensors and the call (``robot.sense``) → the CTM (``ctm_mcp.ctm``) → a verdict →
the policy gate (execute when it predicts ``success`` with certainty ≥ γ) → the dispatcher runs the skill or
returns the refusal → the log. ``--gate shadow`` decides and logs but always executes, so the log holds each
verdict beside the real outcome.
"""

from __future__ import annotations

import time
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ctm_mcp.ctm import CTMGate, GateInputs, Verdict, policy_gate
from ctm_mcp.ctm.exceptions import WeightsError
from ctm_mcp.ctm.robot_inputs import robot_gate_config
from ctm_mcp.ctm.sensors import pack_rgbd
from ctm_mcp.schemas.log import GateMsg

from .gate import GateMode, GateUnavailableError, GateVerdict

if TYPE_CHECKING:
    from pydantic import BaseModel

    from ctm_mcp.robot import KitchenRobot, SkillOutcome

REFUSAL_HINTS = {
    "infeasible": "the robot cannot do this from where it is (out of reach, wrong place, or the hand is full or "
                  "empty); query_scene, then move_to the object's location or pick a reachable target",
    "unsafe": "doing it would likely end in a collision or exceed a torque limit; choose another target or pose",
    "fail": "it would likely run but not succeed (e.g. the object would slip); try another object or hand",
    "uncertain": "the gate predicts success but is not certain enough; look, or move closer, then try again",
}


def default_weights_path() -> Path:
    """The weights that ship inside the package."""
    return Path(str(resources.files("ctm_mcp.ctm").joinpath("weights/gate.pt")))


class ThinkingGate:
    """``--gate on`` / ``--gate shadow``: the CTM verdict on each motion call (both methods run on the robot
    thread, which owns the simulation and its renderer)."""

    def __init__(self, mode: GateMode, weights: Path | None = None, gamma: float | None = None,
                 deadline_s: float | None = None, config_overrides: dict[str, Any] | None = None) -> None:
        path = weights or default_weights_path()
        # One decision is a few thousand small tensor ops: one thread beats two (bench/bench_gate.py).
        torch.set_num_threads(1)
        try:
            self.gate = CTMGate.from_weights(path, robot_gate_config(**(config_overrides or {})))
        except WeightsError as exc:
            raise GateUnavailableError(f"--gate {mode}: {exc} (run ctm-mcp-train, pass --gate-weights, or start "
                                       "with --gate off)") from exc
        self.mode = mode
        self.weights_path = path
        self.gamma = self.gate.config.gamma if gamma is None else float(gamma)
        self.deadline_s = self.gate.config.timeout_s if deadline_s is None else float(deadline_s)
        self.last_trace: dict[str, Any] | None = None
        self._pending: dict[int, tuple[Verdict, dict[str, Any], float, float]] = {}

    # --- the dispatcher's hooks ----------------------------------------------------------------------------------

    def before_motion(self, call_id: int, tool: str, arguments: BaseModel, robot: KitchenRobot) -> GateVerdict:
        args = arguments.model_dump()
        verdict, sense_ms = self._think(tool, args, robot, commit=True)
        decision = policy_gate(verdict, self.gamma)
        gate_decision = "execute" if decision.decision == "execute" else "refuse"
        if gate_decision == "execute" and verdict.safe_pass:
            gate_decision = "safe_pass"
        fields = self._fields(verdict, gate_decision, sense_ms, decision.reason)
        self._pending[call_id] = (verdict, fields, robot.sim_time_s, sense_ms)
        message = ""
        if gate_decision == "refuse" and decision.reason == "timeout":
            message = (f"refused by the thinking layer: its {self.deadline_s * 1e3:.0f} ms deadline expired before "
                       "it completed one slab of thought on this call, so it has no evidence either way; the robot "
                       "held still. Call again (the deadline is --gate-deadline-ms).")
        elif gate_decision == "refuse":
            reason = decision.reason or verdict.predicted
            message = (f"refused by the thinking layer: it predicts '{verdict.predicted}' with certainty "
                       f"{verdict.certainty:.2f} (γ = {self.gamma:.2f}); {REFUSAL_HINTS.get(reason, '')}").rstrip("; ")
        return GateVerdict(decision=gate_decision, message=message, predicted=verdict.predicted,
                           certainty=verdict.certainty, probabilities=dict(verdict.probabilities),
                           latency_ms=verdict.latency_ms, details={"gate": fields})

    def after_motion(self, call_id: int, tool: str, arguments: BaseModel, verdict: GateVerdict | None,
                     outcome: SkillOutcome | None, is_error: bool) -> GateMsg | None:
        pending = self._pending.pop(call_id, None)
        if pending is None:
            return None
        raw, fields, sim_time_s, _ = pending
        msg = GateMsg.from_verdict(
            raw, tool=tool, decision=fields["decision"], arguments=arguments.model_dump(), call_id=call_id,
            sim_time_s=sim_time_s, mode=self.mode, gamma=self.gamma,
            outcome=None if outcome is None else outcome.outcome_class,
            outcome_is_error=is_error if outcome is not None else None,
        )
        self.last_trace = {**fields, "call_id": call_id, "tool": tool, "arguments": arguments.model_dump(),
                           "outcome": None if outcome is None else outcome.outcome_class,
                           "outcome_reason": None if outcome is None else outcome.reason.value}
        return msg

    # --- read-only use: how sure would the gate be? (the SayCan planner's affordance) -----------------------------

    def assess(self, tool: str, arguments: dict[str, Any], robot: KitchenRobot) -> dict[str, Any]:
        """The verdict on a call without running it and without advancing the thinking state."""
        verdict, sense_ms = self._think(tool, arguments, robot, commit=False)
        decision = policy_gate(verdict, self.gamma)
        return self._fields(verdict, "execute" if decision.decision == "execute" else "refuse", sense_ms,
                            decision.reason)

    def reset(self) -> None:
        """A new scene: the thinking starts over from the learned start state."""
        self.gate.reset()
        self._pending.clear()

    # --- internals -----------------------------------------------------------------------------------------------

    def _think(self, tool: str, args: dict[str, Any], robot: KitchenRobot, commit: bool) -> tuple[Verdict, float]:
        t0 = time.perf_counter()
        frame = robot.sense(tool, args)
        inputs = GateInputs.from_arrays(pack_rgbd(frame.rgb, frame.depth), frame.proprio, frame.tactile,
                                        frame.call, None if not np.any(frame.audio) else frame.audio)
        sense_ms = (time.perf_counter() - t0) * 1e3
        verdict = self.gate.decide(inputs, deadline_s=self.deadline_s, commit=commit)
        return verdict, sense_ms

    def _fields(self, verdict: Verdict, decision: str, sense_ms: float, reason: str | None = None) -> dict[str, Any]:
        """The verdict as it appears in a tool result's ``gate`` field."""
        return {
            "decision": decision, "predicted": verdict.predicted, "certainty": round(verdict.certainty, 4),
            "epsilon": round(verdict.epsilon, 4), "gamma": self.gamma, "slabs": verdict.slabs,
            "ticks": verdict.ticks, "branches": verdict.branches, "winner": verdict.winner,
            "latency_ms": round(verdict.latency_ms, 3), "sense_ms": round(sense_ms, 3),
            "probabilities": {k: round(v, 4) for k, v in verdict.probabilities.items()},
            "timed_out": verdict.timed_out, "halted": verdict.halted, "mode": self.mode, "reason": reason,
            "trace": [t.model_dump() for t in verdict.trace],
        }
