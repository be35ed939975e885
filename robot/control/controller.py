"""The whole-body controller: one torque command per control step, filtered and mapped to PWM.

Joint-space inverse dynamics holds every limb that is not doing a task (τ = M q̈* + h with q̈* from a PD on the
reference); an arm that tracks a hand pose gets its torques from the task-space QP instead (only the limbs that move
pay for a QP, which is what keeps the loop well above real time); the fingers close under force control, a PD whose
torque is clipped at the grip limit. All torques then pass the compliance filter and the torque mapper.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from ..model import ARM_JOINTS, BASE_JOINTS, FINGER_JOINTS, HANDS, PALM_BODY, JointMap
from .arm_qp import ArmInverseDynamicsQP
from .compliance import ComplianceFilter
from .dynamics import Dynamics
from .torque_map import TorqueMapper
from .trajectory import JointTrajectory, PlanarPath, PoseTrajectory

# PD gains on the reference acceleration (natural frequency ω, critically damped): ω = 20 rad/s for the body,
# 12 rad/s for the base, 30 rad/s for the hand pose task.
BODY_KP, BODY_KD = 400.0, 40.0
BASE_KP, BASE_KD = 144.0, 24.0
TASK_KP, TASK_KD = 900.0, 60.0
POSTURE_KP, POSTURE_KD = 100.0, 20.0
FINGER_KP_NM_PER_RAD, FINGER_KD = 3.0, 0.05
LIMIT_HORIZON_S = 0.05


@dataclass
class ControlTimings:
    """Wall time spent per part of the control step, accumulated (seconds), for the benchmark."""

    pinocchio_s: float = 0.0
    qp_s: float = 0.0
    other_s: float = 0.0
    mujoco_s: float = 0.0        # mj_step, accumulated by the simulation loop
    steps: int = 0
    qp_solves: int = 0
    contacts: int = 0            # MuJoCo's ncon after each mj_step, summed by the simulation loop


@dataclass
class ControllerState:
    """Everything the controller remembers between steps, for snapshots."""

    q_ref: np.ndarray
    base_path: PlanarPath | None
    arm_joint: dict[str, JointTrajectory | None]
    arm_task: dict[str, PoseTrajectory | None]
    arm_posture: dict[str, np.ndarray]
    arm_posture_path: dict[str, JointTrajectory | None]
    finger_ref: np.ndarray
    grip_limit_nm: np.ndarray
    filter_state: tuple[np.ndarray, int, bool]
    tau_cmd: np.ndarray
    tau_filtered: np.ndarray
    pwm: np.ndarray
    finger_inertia_inverse: tuple[np.ndarray | None, np.ndarray]


@dataclass
class ArmTaskStatus:
    """How well a hand pose task is tracked: position and rotation error to the reference."""

    position_error_m: float = 0.0
    rotation_error_rad: float = 0.0


class WholeBodyController:
    """Computes ``data.ctrl`` (PWM duties) from the current targets and the MuJoCo state."""

    def __init__(self, model: mujoco.MjModel, pmodel: pin.Model, jmap: JointMap) -> None:
        if pmodel.nq != pmodel.nv:
            raise NotImplementedError("the controller indexes q by velocity index; a quaternion base needs a map")
        self.jmap = jmap
        self.dyn = Dynamics(pmodel, jmap, {h: PALM_BODY[h] for h in HANDS})
        nv = pmodel.nv
        self.effort = model.actuator_gear[jmap.mj_actuator, 0].copy()
        self.base_idx = jmap.index(BASE_JOINTS)
        self.arm_idx = {h: jmap.index(ARM_JOINTS[h]) for h in HANDS}
        self.finger_idx = {h: jmap.index(FINGER_JOINTS[h]) for h in HANDS}
        self.all_finger_idx = np.concatenate([self.finger_idx[h] for h in HANDS])
        self.body_idx = np.setdiff1d(np.arange(nv), self.all_finger_idx)   # every dof but the fingers
        # Each arm's dofs are one contiguous run of the velocity vector (Pinocchio numbers a chain's joints in
        # order): a slice, so that its rows and blocks of M are views rather than copies.
        self._arm_slice = {}
        for h in HANDS:
            idx = self.arm_idx[h]
            if not np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
                raise NotImplementedError("the controller expects each arm's joints to be consecutive dofs")
            self._arm_slice[h] = slice(int(idx[0]), int(idx[0]) + len(idx))
        if not np.array_equal(self.base_idx, np.arange(len(BASE_JOINTS))):
            raise NotImplementedError("the controller expects the base joints to be the first dofs")
        self._base_slice = slice(0, len(BASE_JOINTS))
        self._damping = model.dof_damping[jmap.mj_v].copy()
        self._damped_h = np.zeros(nv)      # this step's h + d q̇
        self._M_T = self.dyn.M.T           # C-ordered view of Pinocchio's (symmetric) M, refreshed in place
        self._M_ff_inv: np.ndarray | None = None
        self._M_ff_q = np.zeros(len(self.all_finger_idx))
        self.kp = np.full(nv, BODY_KP)
        self.kd = np.full(nv, BODY_KD)
        self.kp[self.base_idx], self.kd[self.base_idx] = BASE_KP, BASE_KD
        # The gains of the one PD over every dof that a step runs: the body's, and the fingers' at their entries.
        self._kp_all, self._kd_all = self.kp.copy(), self.kd.copy()
        self._kp_all[self.all_finger_idx], self._kd_all[self.all_finger_idx] = FINGER_KP_NM_PER_RAD, FINGER_KD
        self.q_lower_arm = {h: pmodel.lowerPositionLimit[self.arm_idx[h]].copy() for h in HANDS}
        self.q_upper_arm = {h: pmodel.upperPositionLimit[self.arm_idx[h]].copy() for h in HANDS}
        self._limit_gain = 2.0 / LIMIT_HORIZON_S**2
        self._err6 = np.zeros(6)
        self.qp = {h: ArmInverseDynamicsQP(self.effort[self.arm_idx[h]]) for h in HANDS}
        self.filter = ComplianceFilter(nv)
        self.mapper = TorqueMapper(self.effort)
        self.timings = ControlTimings()

        self.q_ref = np.zeros(nv)
        self.base_path: PlanarPath | None = None
        self.arm_joint: dict[str, JointTrajectory | None] = {h: None for h in HANDS}
        self.arm_task: dict[str, PoseTrajectory | None] = {h: None for h in HANDS}
        self.arm_posture: dict[str, np.ndarray] = {h: np.zeros(len(self.arm_idx[h])) for h in HANDS}
        # While a hand task runs, the arm's redundancy follows a joint path to the task's IK solution.
        self.arm_posture_path: dict[str, JointTrajectory | None] = {h: None for h in HANDS}
        # Finger targets and grip torque limits, both hands in one array (left then right) with per-hand views.
        nf = len(self.all_finger_idx)
        self.finger_ref_all = np.zeros(nf)
        self.grip_limit_all = self.effort[self.all_finger_idx].copy()
        self._neg_grip_limit = np.zeros(nf)
        self._finger_slice = {h: slice(i * nf // 2, (i + 1) * nf // 2) for i, h in enumerate(HANDS)}
        self.task_status = {h: ArmTaskStatus() for h in HANDS}

        self.tau_cmd = np.zeros(nv)
        self.tau_filtered = np.zeros(nv)
        self.pwm = np.zeros(nv)
        self.qp_failed = {h: False for h in HANDS}
        self.arm_saturated = False
        self._arm_limit = {h: self.effort[self.arm_idx[h]] * 1.0001 for h in HANDS}
        self._qdd = np.zeros(nv)           # this step's accelerations, every dof
        self._qdd_other = np.zeros(nv)     # scratch: the same with one arm's entries zeroed

    # --- targets -------------------------------------------------------------------------------------------------

    def hold(self, qpos: np.ndarray) -> None:
        """Hold every joint where it is now (base included); drop all trajectories."""
        q = np.zeros(len(self.q_ref))
        self.jmap.mj_to_pin_q(qpos, q)
        self.q_ref[:] = q
        self.base_path = None
        for h in HANDS:
            self.arm_joint[h] = None
            self.arm_task[h] = None
            self.arm_posture_path[h] = None
            self.arm_posture[h] = q[self.arm_idx[h]].copy()
        self.finger_ref_all[:] = q[self.all_finger_idx]

    def set_fingers(self, hand: str, target_rad: np.ndarray, grip_limit_nm: float | None = None) -> None:
        """Drive a hand's fingers (``FINGER_JOINTS`` order) toward ``target_rad``, torque clipped at the grip limit.

        The clip is what makes the closing force-controlled: once the fingers touch, each presses with at most
        ``grip_limit_nm`` (never more than the joint's rated effort).
        """
        sl = self._finger_slice[hand]
        self.finger_ref_all[sl] = target_rad
        rated = self.effort[self.finger_idx[hand]]
        self.grip_limit_all[sl] = rated if grip_limit_nm is None else np.minimum(rated, grip_limit_nm)

    def finger_ref(self, hand: str) -> np.ndarray:
        return self.finger_ref_all[self._finger_slice[hand]].copy()

    def track_hand(self, hand: str, trajectory: PoseTrajectory, posture_path: JointTrajectory) -> None:
        """Track a hand pose trajectory with the task-space QP, the arm's redundancy following ``posture_path``."""
        self.arm_joint[hand] = None
        self.arm_task[hand] = trajectory
        self.arm_posture_path[hand] = posture_path
        self.arm_posture[hand] = posture_path.q1.copy()

    def move_arm(self, hand: str, trajectory: JointTrajectory) -> None:
        """Track a joint trajectory of one arm under joint-space inverse dynamics."""
        self.arm_task[hand] = None
        self.arm_posture_path[hand] = None
        self.arm_joint[hand] = trajectory

    def hold_arm_here(self, hand: str) -> None:
        """End an arm motion: the arm holds its current joint positions under joint-space inverse dynamics."""
        self.arm_task[hand] = None
        self.arm_joint[hand] = None
        self.arm_posture_path[hand] = None
        self.q_ref[self.arm_idx[hand]] = self.dyn.q[self.arm_idx[hand]]

    # --- control step --------------------------------------------------------------------------------------------

    def step(self, t_s: float, data: mujoco.MjData) -> None:
        t0 = time.perf_counter()
        dyn = self.dyn
        arm_task, arm_joint, base_path = self.arm_task, self.arm_joint, self.base_path
        tasks = arm_task["left"] is not None or arm_task["right"] is not None
        dyn.update(data.qpos, data.qvel, frames=tasks)
        t1 = time.perf_counter()
        q, v, M, hv = dyn.q, dyn.v, dyn.M, dyn.h
        f = self.all_finger_idx
        q_ref = self.q_ref

        # One PD over every dof: the body's reference accelerations, and at the finger entries (finger gains, the
        # finger targets copied into q_ref) the fingers' PD torques. A moving reference (the base path, an arm's
        # joint trajectory) is sampled into q_ref first and adds kd v_ref + a_ref at its own joints afterwards.
        q_ref[f] = self.finger_ref_all
        moving = []
        if base_path is not None:
            qb, vb, ab = base_path.sample(t_s)
            q_ref[self._base_slice] = qb
            moving.append((self._base_slice, vb, ab))
        for h in HANDS:
            traj = arm_joint[h]
            if traj is not None:
                qa, va, aa = traj.sample(t_s)
                q_ref[self._arm_slice[h]] = qa
                moving.append((self._arm_slice[h], va, aa))
        acc = self._qdd
        np.subtract(q_ref, q, out=acc)
        acc *= self._kp_all
        acc -= self._kd_all * v
        for sl, v_sl, a_sl in moving:
            acc[sl] += self._kd_all[sl] * v_sl + a_sl

        # Fingers: their torque is set by force control (the PD plus gravity and Coriolis), clipped at the grip
        # limit. np.minimum/np.maximum rather than np.clip: the same result without np.clip's Python-level dispatch.
        tau_f = acc[f]
        tau_f += hv[f]
        grip = self.grip_limit_all
        np.minimum(np.maximum(tau_f, np.negative(grip, out=self._neg_grip_limit), out=tau_f), grip, out=tau_f)
        # With the finger torques known, the rest of the body obeys the reduced dynamics
        #   M̃ q̈_n + h̃ = τ_n,  M̃ = M_nn − M_nf M_ff⁻¹ M_fn,  h̃ = h_n + M_nf M_ff⁻¹ (τ_f − d_f q̇_f − h_f) + d_n q̇_n,
        # which is exact: ignoring it (treating the light fingers as following a stiff PD) made the arm loop
        # mis-predict its own acceleration by tens of rad/s² and oscillate. M̃ is never formed: M̃ q̈_n + h̃ is the
        # full inverse dynamics M q̈ + h + d q̇ with the fingers' own accelerations q̈_f = M_ff⁻¹ (τ_f − d_f q̇_f − h_f
        # − M_fn q̈_n), so a step costs a few matrix-vector products, not the 32×14×32 products and the permuted
        # copies of M that forming M̃ took. Only an arm that tracks a hand pose needs its 7×7 block of M̃.
        damped_h = self._damped_h
        np.multiply(self._damping, v, out=damped_h)
        damped_h += hv                                           # h + d q̇, every row
        rhs_f = tau_f - damped_h[f]
        M_f = self._M_T.take(f, 0)          # the finger rows of M (M is symmetric; M.T is its C-ordered view)
        q_f = q[f]
        Minv_ff = self._finger_inertia_inverse(M_f, q_f)
        acc[f] = 0.0

        qp_time = 0.0
        task_torques = []
        if tasks:
            for h in HANDS:
                if arm_task[h] is None:
                    self.qp_failed[h] = False
                    continue
                tq = time.perf_counter()
                a = self._arm_slice[h]
                qdd_a, tau_a = self._arm_task(h, t_s, acc, M, M_f, Minv_ff, rhs_f, damped_h)
                acc[a] = qdd_a
                qp_time += time.perf_counter() - tq
                self.timings.qp_solves += 1
                task_torques.append((a, tau_a))
        else:
            self.qp_failed["left"] = self.qp_failed["right"] = False
        # The fingers' accelerations under their torques and the body's accelerations, then τ = M q̈ + h + d q̇.
        acc[f] = Minv_ff @ (rhs_f - M_f @ acc)
        tau = self.tau_cmd
        np.matmul(self._M_T, acc, out=tau)
        tau += damped_h
        tau[f] = tau_f
        for a, tau_a in task_torques:
            tau[a] = tau_a
        # Torque saturation of a moving arm, for the simulation's torque-limit monitor.
        saturated = False
        for h in HANDS:
            if arm_task[h] is not None or arm_joint[h] is not None:
                if self.qp_failed[h] or (np.abs(tau[self._arm_slice[h]]) > self._arm_limit[h]).any():
                    saturated = True
                    break
        self.arm_saturated = saturated

        self.filter(tau, out=self.tau_filtered)
        self.mapper(self.tau_filtered, out=self.pwm)
        data.ctrl[self.jmap.mj_actuator] = self.pwm
        t2 = time.perf_counter()
        timings = self.timings
        timings.pinocchio_s += t1 - t0
        timings.qp_s += qp_time
        timings.other_s += (t2 - t1) - qp_time
        timings.steps += 1

    def _finger_inertia_inverse(self, M_f: np.ndarray, q_f: np.ndarray) -> np.ndarray:
        """M_ff⁻¹ (``M_f``: the finger rows of M), recomputed only when a finger has moved 1 mrad since the last
        inversion.

        The finger block of M depends on the finger joints alone (each entry is a finger subtree's inertia at two of
        its own axes), so the cached inverse is exact until the fingers move; the inversion is a fifth of a step.
        """
        # max(map(abs, ...)) over the 14 Python floats: the same test as np.max(np.abs(...)) at a third of its cost.
        if self._M_ff_inv is None or max(map(abs, (q_f - self._M_ff_q).tolist())) > 1e-3:
            self._M_ff_inv = np.linalg.inv(M_f.take(self.all_finger_idx, 1))
            self._M_ff_q = q_f.copy()
        return self._M_ff_inv

    def _arm_task(self, hand: str, t_s: float, acc: np.ndarray, M: np.ndarray, M_f: np.ndarray,
                  Minv_ff: np.ndarray, rhs_f: np.ndarray, damped_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arm's accelerations and torques from the task-space QP, in the reduced dynamics of the body.

        ``acc`` holds the accelerations the rest of the body is commanded (an arm solved before this one included),
        zero at the fingers; the arm's own entries are ignored.
        """
        dyn = self.dyn
        a = self._arm_slice[hand]
        traj = self.arm_task[hand]
        assert traj is not None
        R_ref, p_ref, vel_ref, acc_ref = traj.sample(t_s)
        cur = dyn.placement(hand)
        R = cur.rotation
        err = self._err6
        err[:3] = p_ref - cur.translation
        err[3:] = R @ pin.log3(R.T @ R_ref)
        status = self.task_status[hand]
        e0, e1, e2, e3, e4, e5 = err.tolist()
        status.position_error_m = math.sqrt(e0 ** 2 + e1 ** 2 + e2 ** 2)
        status.rotation_error_rad = math.sqrt(e3 ** 2 + e4 ** 2 + e5 ** 2)
        xdd = acc_ref + TASK_KP * err + TASK_KD * (vel_ref - dyn.velocity(hand))
        q_a, v_a = dyn.q[a], dyn.v[a]
        path = self.arm_posture_path[hand]
        if path is None:
            qdd_post = POSTURE_KP * (self.arm_posture[hand] - q_a) - POSTURE_KD * v_a
        else:
            qp, vp, ap = path.sample(t_s)
            qdd_post = ap + POSTURE_KP * (qp - q_a) + POSTURE_KD * (vp - v_a)
        # The arm block of the reduced inertia, M̃_aa = M_aa − M_af M_ff⁻¹ M_fa, and the rest of the body's pull on
        # the arm rows, h_eff = h̃_a + M̃_ao q̈_o: the arm rows of the full inverse dynamics with the arm's own
        # accelerations zero (and the fingers' accelerations that follow from that).
        M_fa = M_f[:, a]
        M_aa = M[a, a] - M_fa.T @ (Minv_ff @ M_fa)
        z = self._qdd_other
        z[:] = acc                          # its finger entries are zero (step() cleared them)
        z[a] = 0.0
        z[self.all_finger_idx] = Minv_ff @ (rhs_f - M_f @ z)
        h_eff = self._M_T[a] @ z
        h_eff += damped_h[a]
        # Decelerate in time to stop at a joint limit within LIMIT_HORIZON_S.
        reach = q_a + v_a * LIMIT_HORIZON_S
        lb = (self.q_lower_arm[hand] - reach) * self._limit_gain
        ub = (self.q_upper_arm[hand] - reach) * self._limit_gain
        J = dyn.jacobian(hand)[:, a]
        result = self.qp[hand].solve(J, dyn.drift(hand), xdd, qdd_post, M_aa, h_eff, lb, ub)
        self.qp_failed[hand] = not result.success
        return result.qdd, result.tau

    # --- snapshots -----------------------------------------------------------------------------------------------

    def state(self) -> ControllerState:
        return ControllerState(
            q_ref=self.q_ref.copy(), base_path=self.base_path, arm_joint=dict(self.arm_joint),
            arm_task=dict(self.arm_task), arm_posture={h: p.copy() for h, p in self.arm_posture.items()},
            arm_posture_path=dict(self.arm_posture_path),
            finger_ref=self.finger_ref_all.copy(), grip_limit_nm=self.grip_limit_all.copy(),
            filter_state=self.filter.state(), tau_cmd=self.tau_cmd.copy(), tau_filtered=self.tau_filtered.copy(),
            pwm=self.pwm.copy(),
            finger_inertia_inverse=(None if self._M_ff_inv is None else self._M_ff_inv.copy(), self._M_ff_q.copy()),
        )

    def set_state(self, s: ControllerState) -> None:
        self.q_ref[:] = s.q_ref
        self.base_path = s.base_path
        self.arm_joint = dict(s.arm_joint)
        self.arm_task = dict(s.arm_task)
        self.arm_posture = {h: p.copy() for h, p in s.arm_posture.items()}
        self.arm_posture_path = dict(s.arm_posture_path)
        self.finger_ref_all[:] = s.finger_ref
        self.grip_limit_all[:] = s.grip_limit_nm
        self.filter.set_state(s.filter_state)
        self.tau_cmd[:], self.tau_filtered[:], self.pwm[:] = s.tau_cmd, s.tau_filtered, s.pwm
        # The cached inverse is part of the state: a restored run must repeat the original bit for bit.
        inv, q_f = s.finger_inertia_inverse
        self._M_ff_inv = None if inv is None else inv.copy()
        self._M_ff_q = q_f.copy()
