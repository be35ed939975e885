"""Inverse kinematics of one arm: damped least squares on the hand frame, inside the joint limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

LOCAL = pin.ReferenceFrame.LOCAL


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray                # full Pinocchio configuration with the arm solved
    position_error_m: float
    rotation_error_rad: float
    converged: bool


class ArmIK:
    """Solve x_hand(q) = T* for one arm's joints, all other joints held.

    Iterates Δq = Jᵀ(JJᵀ + λ²I)⁻¹ e with e = log6(x(q)⁻¹ T*) in the hand frame, clamps to the joint limits, and
    restarts from a few seeds when it stalls. Has its own Pinocchio data, so it never disturbs the controller's.
    """

    def __init__(self, model: pin.Model, frame: str, arm_q_idx: np.ndarray, arm_v_idx: np.ndarray,
                 position_tol_m: float = 0.004, rotation_tol_rad: float = 0.05,
                 rotation_weight: float = 0.5) -> None:
        self.model = model
        self.data = model.createData()
        self.frame_id = model.getFrameId(frame)
        self.q_idx = arm_q_idx
        self.v_idx = arm_v_idx
        self.lower = model.lowerPositionLimit[arm_q_idx]
        self.upper = model.upperPositionLimit[arm_q_idx]
        self.pos_tol = position_tol_m
        self.rot_tol = rotation_tol_rad
        self.weights = np.array([1.0, 1.0, 1.0] + [rotation_weight] * 3)

    def error(self, q: np.ndarray, target: pin.SE3) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, q)
        return pin.log6(self.data.oMf[self.frame_id].actInv(target)).vector

    def solve(self, q_init: np.ndarray, target: pin.SE3, seeds: list[np.ndarray] | None = None,
              max_iters: int = 150, damping: float = 0.05) -> IKResult:
        best: IKResult | None = None
        starts = [q_init[self.q_idx]] + list(seeds or [])
        for start in starts:
            q = q_init.copy()
            q[self.q_idx] = np.clip(start, self.lower, self.upper)
            for _ in range(max_iters):
                err = self.error(q, target)
                # The error is in the hand frame; so is the LOCAL Jacobian.
                rot = self.data.oMf[self.frame_id].rotation
                pos_err = float(np.linalg.norm(rot @ err[:3]))
                rot_err = float(np.linalg.norm(err[3:]))
                if pos_err < self.pos_tol and rot_err < self.rot_tol:
                    break
                J = pin.computeFrameJacobian(self.model, self.data, q, self.frame_id, LOCAL)[:, self.v_idx]
                Jw = J * self.weights[:, None]
                ew = err * self.weights
                dq = Jw.T @ np.linalg.solve(Jw @ Jw.T + damping**2 * np.eye(6), ew)
                q[self.q_idx] = np.clip(q[self.q_idx] + np.clip(dq, -0.3, 0.3), self.lower, self.upper)
            err = self.error(q, target)
            rot = self.data.oMf[self.frame_id].rotation
            result = IKResult(q, float(np.linalg.norm(rot @ err[:3])), float(np.linalg.norm(err[3:])), False)
            converged = result.position_error_m < self.pos_tol and result.rotation_error_rad < self.rot_tol
            result = IKResult(q, result.position_error_m, result.rotation_error_rad, converged)
            if converged:
                return result
            if best is None or result.position_error_m < best.position_error_m:
                best = result
        assert best is not None
        return best
