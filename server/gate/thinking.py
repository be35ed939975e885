"""The thinking layer at the server's door: a trained CTM decides on every motion call before the robot moves.

Data flows one way: the robot's sensors and the bound call (``robot.sense(call)``) → the CTM (``ctm_mcp.ctm``) →
its verdict → the policy gate (execute when it predicts ``success`` with certainty ≥ γ) → a
:class:`~.verdict.GateVerdict` → the dispatcher runs the skill or returns the refusal → the log. ``--gate shadow``
decides and logs but always executes, so the log holds each verdict beside the real outcome.
"""

from __future__ import annotations

import time
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ctm_mcp.ctm import CTMConfig, CTMGate, GateInputs, Verdict, load_weights, policy_gate
from ctm_mcp.ctm.exceptions import WeightsError
from ctm_mcp.ctm.sensors import pack_rgbd
from ctm_mcp.robot.sensors import GATE_INPUT_SIZES
from ctm_mcp.schemas.vocabulary import GateDecisionKind, GateMode

from .protocol import GateUnavailableError
from .verdict import GateVerdict

if TYPE_CHECKING:
    from ctm_mcp.robot import KitchenRobot, SkillOutcome
    from ctm_mcp.robot.tools import MotionCall
    from ctm_mcp.schemas.log_messages import GateMsg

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
    """``--gate on`` / ``--gate shadow``: the CTM's verdict on each motion call (a :class:`MotionGate`)."""

    def __init__(self, mode: GateMode, weights: Path | None = None, gamma: float | None = None,
                 deadline_s: float | None = None, config_overrides: dict[str, Any] | None = None) -> None:
        path = weights or default_weights_path()
        # One decision is a few thousand small tensor ops: one thread beats two (bench/bench_gate.py).
        torch.set_num_threads(1)
        # The paper's constants with the robot's sensor sizes: weights trained for other inputs are refused.
        config = CTMConfig.preset("paper", **{**GATE_INPUT_SIZES, **(config_overrides or {})})
        try:
            model = load_weights(path, config)
        except WeightsError as exc:
            raise GateUnavailableError(f"--gate {mode}: {exc} (run ctm-mcp-train, pass --gate-weights, or start "
                                       "with --gate off)") from exc
        # ε0 too: ctm-mcp-train chooses the halting threshold on the same validation split.
        if "epsilon0" not in (config_overrides or {}):
            config = config.with_overrides({"epsilon0": model.trained_config.epsilon0})
        self.gate = CTMGate(model, config)
        self.mode = mode
        self.weights_path = path
        # γ: the weights' own (ctm-mcp-train chooses it on the file's validation split) unless one is asked for.
        self.gamma = self.gate.model.trained_config.gamma if gamma is None else float(gamma)
        self.deadline_s = self.gate.config.timeout_s if deadline_s is None else float(deadline_s)
        self._last_trace: dict[str, Any] | None = None

    # --- the dispatcher's hooks ----------------------------------------------------------------------------------

    def decide(self, call_id: int, call: MotionCall, robot: KitchenRobot) -> GateVerdict:
        thought, sense_ms = self._think(call, robot, commit=True)
        policy = policy_gate(thought, self.gamma)
        decision: GateDecisionKind = "execute" if policy.decision == "execute" else "refuse"
        if decision == "execute" and thought.safe_pass:
            decision = "safe_pass"
        message = ""
        if decision == "refuse" and policy.reason == "timeout":
            message = (f"refused by the thinking layer: its {self.deadline_s * 1e3:.0f} ms deadline expired before "
                       "it completed one slab of thought on this call, so it has no evidence either way; the robot "
                       "held still. Call again (the deadline is --gate-deadline-ms).")
        elif decision == "refuse":
            reason = policy.reason or thought.predicted
            message = (f"refused by the thinking layer: it predicts '{thought.predicted}' with certainty "
                       f"{thought.certainty:.2f} (γ = {self.gamma:.2f}); {REFUSAL_HINTS.get(reason, '')}").rstrip("; ")
        return GateVerdict(mode=self.mode, decision=decision, thought=thought, call=call, gamma=self.gamma,
                           sense_ms=sense_ms, reason=policy.reason, message=message, call_id=call_id,
                           sim_time_s=robot.sim_time_s)

    def after_motion(self, verdict: GateVerdict | None, outcome: SkillOutcome | None,
                     is_error: bool) -> GateMsg | None:
        if verdict is None:
            return None
        self._last_trace = verdict.trace_record(outcome)
        return verdict.log_message(outcome, is_error)

    # --- read-only use: how sure would the gate be? (the SayCan planner's affordance) -----------------------------

    def assess(self, call: MotionCall, robot: KitchenRobot) -> GateVerdict:
        """The verdict on a call without running it and without advancing the thinking state."""
        thought, sense_ms = self._think(call, robot, commit=False)
        policy = policy_gate(thought, self.gamma)
        return GateVerdict(mode=self.mode, decision="execute" if policy.decision == "execute" else "refuse",
                           thought=thought, call=call, gamma=self.gamma, sense_ms=sense_ms, reason=policy.reason,
                           sim_time_s=robot.sim_time_s)

    def reset(self) -> None:
        """A new scene: the thinking starts over from the learned start state."""
        self.gate.reset()

    def last_trace(self) -> dict[str, Any] | None:
        return self._last_trace

    # --- internals -----------------------------------------------------------------------------------------------

    def _think(self, call: MotionCall, robot: KitchenRobot, commit: bool) -> tuple[Verdict, float]:
        t0 = time.perf_counter()
        frame = robot.sense(call)
        inputs = GateInputs.from_arrays(pack_rgbd(frame.rgb, frame.depth), frame.proprio, frame.tactile,
                                        frame.call, None if not np.any(frame.audio) else frame.audio)
        sense_ms = (time.perf_counter() - t0) * 1e3
        return self.gate.decide(inputs, deadline_s=self.deadline_s, commit=commit), sense_ms


__all__ = ["REFUSAL_HINTS", "ThinkingGate", "default_weights_path"]
