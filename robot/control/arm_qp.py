"""Task-space inverse dynamics of one arm, as a QP over joint accelerations and torques."""

from __future__ import annotations

from ctypes import c_int
from dataclasses import dataclass
from types import ModuleType

import daqp
import numpy as np

# Solvers are named as qpsolvers names them ("daqp", "proxqp", ...) and solved through qpsolvers, or "daqp-direct":
# DAQP's own binding, called with the problem written in place into arrays prepared once. That is the default: the
# solve itself is ~6 µs on this 14-variable problem, and qpsolvers' per-call checks and packing cost more than the
# solve (bench/bench_robot.py prints what each path costs). Both paths hand DAQP the same problem. qpsolvers (and
# the SciPy it pulls in, half a second of every server start) is imported only when a solver through it is asked for.
DIRECT_DAQP = "daqp-direct"
DEFAULT_SOLVER = DIRECT_DAQP


def _qpsolvers() -> ModuleType:
    import qpsolvers

    return qpsolvers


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
        if solver != DIRECT_DAQP and solver not in _qpsolvers().available_solvers:
            raise ValueError(f"QP solver {solver!r} is not installed; available: {DIRECT_DAQP}, "
                             f"{', '.join(_qpsolvers().available_solvers)}")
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
        # DAQP's layout: 2n simple bounds on x, then the n equality rows (sense 5 = equality). The torque bounds
        # never change; the acceleration bounds and the equality's right-hand side are written into views.
        self._upper = np.zeros(3 * n)
        self._lower = np.zeros(3 * n)
        self._upper[n:2 * n], self._lower[n:2 * n] = self.tau_max, -self.tau_max
        self._upper_qdd, self._lower_qdd = self._upper[:n], self._lower[:n]
        self._upper_eq, self._lower_eq = self._upper[2 * n:], self._lower[2 * n:]
        self._sense = np.zeros(3 * n, dtype=c_int)
        self._sense[2 * n:] = 5
        self._P_qq = self._P[:n, :n]
        self._P_qq_diag = self._P.reshape(-1)[: n * (2 * n + 1): 2 * n + 1]     # the diagonal of the q̈ block
        self._q_qq = self._q[:n]
        self._A_qq = self._A[:, :n]

    def solve(self, J: np.ndarray, drift: np.ndarray, xdd_ref: np.ndarray, qdd_posture: np.ndarray,
              M_aa: np.ndarray, h_eff: np.ndarray, qdd_lb: np.ndarray, qdd_ub: np.ndarray) -> ArmQPResult:
        """Solve for one control step. ``h_eff`` = h_a + M_ao q̈_o (+ any passive torque to cancel)."""
        n = self.n
        if self.solver != DIRECT_DAQP:
            return self._solve_qpsolvers(J, drift, xdd_ref, qdd_posture, M_aa, h_eff, qdd_lb, qdd_ub)
        # The same problem as below, written in place into DAQP's arrays (no per-call allocation but the products).
        JW = J.T @ self.W
        np.matmul(JW, J, out=self._P_qq)
        self._P_qq_diag += self.w_post                 # + w_p I
        q_qq = self._q_qq
        np.matmul(JW, xdd_ref - drift, out=q_qq)
        np.negative(q_qq, out=q_qq)
        q_qq -= self.w_post * qdd_posture
        self._A_qq[:] = M_aa
        lower, upper = self._lower_qdd, self._upper_qdd
        np.maximum(qdd_lb, -self.qdd_limit, out=lower)
        np.minimum(qdd_ub, self.qdd_limit, out=upper)
        # Bounds that cross (a joint already past its limit) would make the QP infeasible: let the joint recover.
        crossed = lower > upper
        if crossed.any():
            lower[crossed] = -self.qdd_limit
            upper[crossed] = self.qdd_limit
        np.negative(h_eff, out=self._upper_eq)
        self._lower_eq[:] = self._upper_eq
        x, _, exitflag, _ = daqp.solve(self._P, self._q, self._A, self._upper, self._lower, self._sense)
        if exitflag <= 0:
            return self._infeasible(h_eff)
        return ArmQPResult(x[:n], x[n:], True)

    def _solve_qpsolvers(self, J: np.ndarray, drift: np.ndarray, xdd_ref: np.ndarray, qdd_posture: np.ndarray,
                         M_aa: np.ndarray, h_eff: np.ndarray, qdd_lb: np.ndarray, qdd_ub: np.ndarray) -> ArmQPResult:
        n = self.n
        JW = J.T @ self.W
        self._P[:n, :n] = JW @ J + self._post_diag
        self._q[:n] = -JW @ (xdd_ref - drift) - self.w_post * qdd_posture
        self._A[:, :n] = M_aa
        self._lb[:n] = np.maximum(qdd_lb, -self.qdd_limit)
        self._ub[:n] = np.minimum(qdd_ub, self.qdd_limit)
        crossed = self._lb[:n] > self._ub[:n]
        self._lb[:n][crossed] = -self.qdd_limit
        self._ub[:n][crossed] = self.qdd_limit
        qpsolvers = _qpsolvers()
        problem = qpsolvers.Problem(self._P, self._q, A=self._A, b=-h_eff, lb=self._lb, ub=self._ub)
        solution = qpsolvers.solve_problem(problem, solver=self.solver)
        if not (solution.found and solution.x is not None):
            return self._infeasible(h_eff)
        return ArmQPResult(solution.x[:n], solution.x[n:], True)

    def _infeasible(self, h_eff: np.ndarray) -> ArmQPResult:
        # Infeasible: the torque the arm needs exceeds its limits. Fall back to gravity-only torque, saturated.
        tau = np.clip(h_eff, -self.tau_max, self.tau_max)
        return ArmQPResult(np.zeros(self.n), tau, False)
