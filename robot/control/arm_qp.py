"""Task-space inverse dynamics of one arm, as a QP over joint accelerations and torques."""

from __future__ import annotations

from ctypes import c_int
from dataclasses import dataclass

import daqp
import numpy as np
from qpsolvers import Problem, available_solvers, solve_problem

# Solvers are named as qpsolvers names them ("daqp", "proxqp", ...) and solved through qpsolvers. "daqp-direct"
# calls DAQP's own binding with the constraint arrays prepared once, skipping qpsolvers' per-call checks and
# packing; bench/bench_robot.py prints what each costs (on this 14-variable problem the wrapper adds about 10 µs to
# an 18 µs solve, which is why qpsolvers is the default).
DIRECT_DAQP = "daqp-direct"
DEFAULT_SOLVER = "daqp"


@dataclass
class ArmQPResult:
    qdd: np.ndarray
    tau: np.ndarray
    success: bool


class ArmInverseDynamicsQP:
    """min ‖J q̈ + J̇q̇ − ẍ*‖²_W + w_p ‖q̈ − q̈_post‖² + w_τ ‖τ‖²
    s.t.  M_aa q̈ − τ = −(h_a + M_ao q̈_o)     (the arm rows of M(q)q̈ + h(q, q̇) = τ)
          τ_min ≤ τ ≤ τ_max                   (URDF effort limits)
          q̈_min ≤ q̈ ≤ q̈_max                  (keeps the joints inside their limits one step ahead)

    The decision vector is x = [q̈; τ] for the n arm joints. The other joints' accelerations q̈_o are what their own
    controllers command; their coupling into the arm rows enters the equality's right-hand side. This is the
    paper's box-constrained torque solve in its proper form: the torques are bounded variables of the dynamics, not
    a least-squares fit clipped afterwards.
    """

    def __init__(self, effort_limits: np.ndarray, solver: str = DEFAULT_SOLVER, task_weight: np.ndarray | None = None,
                 posture_weight: float = 1e-3, torque_weight: float = 1e-5, qdd_limit: float = 400.0) -> None:
        self.n = len(effort_limits)
        self.tau_max = np.asarray(effort_limits, dtype=float)
        if solver != DIRECT_DAQP and solver not in available_solvers:
            raise ValueError(f"QP solver {solver!r} is not installed; available: {DIRECT_DAQP}, "
                             f"{', '.join(available_solvers)}")
        self.solver = solver
        self.W = np.diag(task_weight if task_weight is not None else [1.0, 1.0, 1.0, 0.3, 0.3, 0.3])
        self.w_post = posture_weight
        self.w_tau = torque_weight
        self.qdd_limit = qdd_limit
        n = self.n
        self._P = np.zeros((2 * n, 2 * n))
        self._q = np.zeros(2 * n)
        self._A = np.zeros((n, 2 * n))
        self._A[:, n:] = -np.eye(n)
        self._lb = np.zeros(2 * n)
        self._ub = np.zeros(2 * n)
        self._lb[n:], self._ub[n:] = -self.tau_max, self.tau_max
        self._P[n:, n:] = self.w_tau * np.eye(n)
        self._post_diag = self.w_post * np.eye(n)
        # DAQP's layout: 2n simple bounds on x, then the n equality rows (sense 5 = equality).
        self._upper = np.zeros(3 * n)
        self._lower = np.zeros(3 * n)
        self._sense = np.zeros(3 * n, dtype=c_int)
        self._sense[2 * n:] = 5

    def solve(self, J: np.ndarray, drift: np.ndarray, xdd_ref: np.ndarray, qdd_posture: np.ndarray,
              M_aa: np.ndarray, h_eff: np.ndarray, qdd_lb: np.ndarray, qdd_ub: np.ndarray) -> ArmQPResult:
        """Solve for one control step. ``h_eff`` = h_a + M_ao q̈_o (+ any passive torque to cancel)."""
        n = self.n
        JW = J.T @ self.W
        self._P[:n, :n] = JW @ J + self._post_diag
        self._q[:n] = -JW @ (xdd_ref - drift) - self.w_post * qdd_posture
        self._A[:, :n] = M_aa
        self._lb[:n] = np.maximum(qdd_lb, -self.qdd_limit)
        self._ub[:n] = np.minimum(qdd_ub, self.qdd_limit)
        # Bounds that cross (a joint already past its limit) would make the QP infeasible: let the joint recover.
        crossed = self._lb[:n] > self._ub[:n]
        self._lb[:n][crossed] = -self.qdd_limit
        self._ub[:n][crossed] = self.qdd_limit
        if self.solver == DIRECT_DAQP:
            self._upper[:2 * n], self._lower[:2 * n] = self._ub, self._lb
            self._upper[2 * n:] = self._lower[2 * n:] = -h_eff
            x, _, exitflag, _ = daqp.solve(self._P, self._q, self._A, self._upper, self._lower, self._sense)
            found = exitflag > 0
        else:
            problem = Problem(self._P, self._q, A=self._A, b=-h_eff, lb=self._lb, ub=self._ub)
            solution = solve_problem(problem, solver=self.solver)
            x, found = solution.x, solution.found and solution.x is not None
        if not found:
            # Infeasible: the torque the arm needs exceeds its limits. Fall back to gravity-only torque, saturated.
            tau = np.clip(h_eff, -self.tau_max, self.tau_max)
            return ArmQPResult(np.zeros(n), tau, False)
        return ArmQPResult(x[:n], x[n:], True)
