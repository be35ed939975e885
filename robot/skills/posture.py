"""hold and stop: keep the posture; bring the robot to rest. And the postures the other skills travel in."""

from __future__ import annotations

import numpy as np

from ..model import HANDS
from ..motion import base_frame_pose, hold_still, move_arm, solve_hand_ik
from ..outcome import Reason, SkillOutcome
from ..sim import Simulation

# Where a hand carries an object: in front of the chest, high enough that what it holds clears every surface.
CARRY_IN_BASE_M = {"right": np.array([0.22, -0.17]), "left": np.array([0.22, 0.17])}
CARRY_HEIGHT_M = 0.95


def carry_arm(sim: Simulation, hand: str) -> np.ndarray:
    target = base_frame_pose(sim.base_pose(), CARRY_IN_BASE_M[hand], CARRY_HEIGHT_M)
    return solve_hand_ik(sim, hand, target)


def travel_posture(sim: Simulation) -> None:
    """Arms to rest, or to the carry pose for a hand that holds something, before the base moves."""
    for hand in HANDS:
        goal = carry_arm(sim, hand) if sim.held[hand] is not None else sim.rest_arm(hand)
        if np.max(np.abs(sim.arm_q(hand) - goal)) > 0.05:
            move_arm(sim, hand, goal)


def hold(sim: Simulation) -> SkillOutcome:
    """Hold the current posture (every joint, the fingers keep their grip)."""
    hold_still(sim)
    return SkillOutcome("hold", True, Reason.OK, "holding the current posture")


def stop(sim: Simulation, settle_s: float = 0.3) -> SkillOutcome:
    """Emergency stop: drop every trajectory and damp the robot to rest where it is."""
    hold_still(sim)
    sim.settle(settle_s, monitor=False)
    speed = float(np.abs(sim.data.qvel[sim.jmap.mj_v]).max())
    return SkillOutcome("stop", True, Reason.OK, f"stopped; largest joint speed now {speed:.3f}",
                        final_error=speed)
