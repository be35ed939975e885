"""reach: put a hand at a pose in the world, through the task-space inverse-dynamics controller."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..motion import IKFailed, Progress, move_hand, solve_hand_ik
from ..outcome import Reason, SkillOutcome
from ..sim import Simulation
from .common import SkillFailed, run_skill
from .grasp import ARM_REACH_M, shoulder_position


def reach(sim: Simulation, hand: str, pose: pin.SE3, progress: Progress | None = None) -> SkillOutcome:
    """Move ``hand``'s palm to ``pose`` (world frame) along a straight line; the base stays where it is."""

    def body() -> SkillOutcome:
        distance = float(np.linalg.norm(pose.translation - shoulder_position(sim, hand, sim.base_pose())))
        if distance > ARM_REACH_M:
            raise SkillFailed(Reason.UNREACHABLE, f"the target is {distance:.2f} m from the {hand} shoulder, beyond "
                              f"the arm's {ARM_REACH_M:.2f} m reach", distance - ARM_REACH_M)
        try:
            solve_hand_ik(sim, hand, pose)
        except IKFailed as exc:
            raise SkillFailed(Reason.NO_IK, str(exc), exc.position_error_m) from exc
        if progress:
            progress(0.1, "moving the hand")
        error = move_hand(sim, hand, pose)
        return SkillOutcome("reach", True, Reason.REACHED, f"the {hand} hand is at the target", final_error=error)

    return run_skill(sim, "reach", body)
