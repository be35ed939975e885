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
    filter_state: tuple[np.ndarray, np.ndarray, int, bool]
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
        self.damping = model.dof_damping[jmap.mj_v].copy()
        self.base_idx = jmap.index(BASE_JOINTS)
        self.arm_idx = {h: jmap.index(ARM_JOINTS[h]) for h in HANDS}
        self.finger_idx = {h: jmap.index(FINGER_JOINTS[h]) for h in HANDS}
        self.all_finger_idx = np.concatenate([self.finger_idx[h] for h in HANDS])
        self.body_idx = np.setdiff1d(np.arange(nv), self.all_finger_idx)   # every dof but the fingers
        # The arm's positions inside body_idx, and the rest of the body's.
        self.arm_rows = {h: np.searchsorted(self.body_idx, self.arm_idx[h]) for h in HANDS}
        self.perm = np.concatenate([self.body_idx, self.all_finger_idx])
        self._rhs = np.zeros((len(self.all_finger_idx), len(self.body_idx) + 1))
        self._M_ff_inv: np.ndarray | None = None
        self._M_ff_q = np.zeros(len(self.all_finger_idx))
        self.kp = np.full(nv, BODY_KP)
        self.kd = np.full(nv, BODY_KD)
        self.kp[self.base_idx], self.kd[self.base_idx] = BASE_KP, BASE_KD
        self.q_lower_arm = {h: pmodel.lowerPositionLimit[self.arm_idx[h]].copy() for h in HANDS}
        self.q_upper_arm = {h: pmodel.upperPositionLimit[self.arm_idx[h]].copy() for h in HANDS}
        self._limit_gain = 2.0 / LIMIT_HORIZON_S**2
        self._err6 = np.zeros(6)
        self.qp = {h: ArmInverseDynamicsQP(self.effort[self.arm_idx[h]]) for h in HANDS}
        self.filter = ComplianceFilter(nv)
        self.mapper = TorqueMapper(self.effort)
        self.timings = ControlTimings()

        self.q_ref = np.zeros(nv)
        self.v_ref = np.zeros(nv)
        self.a_ref = np.zeros(nv)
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
        self._finger_slice = {h: slice(i * nf // 2, (i + 1) * nf // 2) for i, h in enumerate(HANDS)}
        self.task_status = {h: ArmTaskStatus() for h in HANDS}

        self.tau_cmd = np.zeros(nv)
        self.tau_filtered = np.zeros(nv)
        self.pwm = np.zeros(nv)
        self.qp_failed = {h: False for h in HANDS}
        self.arm_saturated = False
        self._arm_limit = {h: self.effort[self.arm_idx[h]] * 1.0001 for h in HANDS}
        self._qdd = np.zeros(nv)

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
        tasks = self.arm_task["left"] is not None or self.arm_task["right"] is not None
        dyn.update(data.qpos, data.qvel, frames=tasks)
        t1 = time.perf_counter()
        q, v = dyn.q, dyn.v
        n, f = self.body_idx, self.all_finger_idx
        tau = self.tau_cmd

        # Fingers first: their torque is set by force control, not by inverse dynamics.
        tau_f = FINGER_KP_NM_PER_RAD * (self.finger_ref_all - q[f]) - FINGER_KD * v[f] + dyn.h[f]
        # np.minimum/np.maximum rather than np.clip: the same result without np.clip's Python-level dispatch.
        np.minimum(np.maximum(tau_f, -self.grip_limit_all, out=tau_f), self.grip_limit_all, out=tau_f)
        tau[f] = tau_f
        # With the finger torques known, the rest of the body obeys the reduced dynamics
        #   M̃ q̈_n + h̃ = τ_n,  M̃ = M_nn − M_nf M_ff⁻¹ M_fn,  h̃ = h_n + M_nf M_ff⁻¹ (τ_f − d_f q̇_f − h_f),
        # which is exact: ignoring it (treating the light fingers as following a stiff PD) made the arm loop
        # mis-predict its own acceleration by tens of rad/s² and oscillate.
        nb = len(n)
        Mp = dyn.M.take(self.perm, 0).take(self.perm, 1)      # rows/cols reordered [body; fingers]
        rhs = self._rhs
        rhs[:, :nb] = Mp[nb:, :nb]
        rhs[:, nb] = tau_f - self.damping[f] * v[f] - dyn.h[f]
        X = self._finger_inertia_inverse(Mp[nb:, nb:], q[f]) @ rhs
        M_nf = Mp[:nb, nb:]
        M_red = Mp[:nb, :nb] - M_nf @ X[:, :nb]
        h_red = dyn.h[n] + M_nf @ X[:, nb] + self.damping[n] * v[n]

        v_ref, a_ref = self.v_ref, self.a_ref
        v_ref[:] = 0.0
        a_ref[:] = 0.0
        if self.base_path is not None:
            qb, vb, ab = self.base_path.sample(t_s)
            self.q_ref[self.base_idx], v_ref[self.base_idx], a_ref[self.base_idx] = qb, vb, ab
        for h in HANDS:
            traj = self.arm_joint[h]
            if traj is not None:
                qa, va, aa = traj.sample(t_s)
                idx = self.arm_idx[h]
                self.q_ref[idx], v_ref[idx], a_ref[idx] = qa, va, aa
        qdd = self._qdd
        np.multiply(self.kp, self.q_ref - q, out=qdd)
        qdd += self.kd * (v_ref - v) + a_ref
        qdd_n = qdd[n]

        qp_time = 0.0
        task_rows = []
        for h in HANDS:
            if self.arm_task[h] is None:
                self.qp_failed[h] = False
                continue
            tq = time.perf_counter()
            rows = self.arm_rows[h]
            qdd_n[rows], tau_a = self._arm_task(h, t_s, qdd_n, M_red, h_red)
            qp_time += time.perf_counter() - tq
            self.timings.qp_solves += 1
            task_rows.append((rows, tau_a))
        tau[n] = M_red @ qdd_n + h_red
        for rows, tau_a in task_rows:
            tau[n[rows]] = tau_a
        # Torque saturation of a moving arm, for the simulation's torque-limit monitor.
        self.arm_saturated = any(
            self.qp_failed[h] or (np.abs(tau[self.arm_idx[h]]) > self._arm_limit[h]).any()
            for h in HANDS if self.arm_task[h] is not None or self.arm_joint[h] is not None
        )

        self.tau_filtered[:] = self.filter(tau)
        self.pwm[:] = self.mapper(self.tau_filtered)
        data.ctrl[self.jmap.mj_actuator] = self.pwm
        t2 = time.perf_counter()
        self.timings.pinocchio_s += t1 - t0
        self.timings.qp_s += qp_time
        self.timings.other_s += (t2 - t1) - qp_time
        self.timings.steps += 1

    def _finger_inertia_inverse(self, M_ff: np.ndarray, q_f: np.ndarray) -> np.ndarray:
        """M_ff⁻¹, recomputed only when a finger has moved 1 mrad since the last inversion.

        The finger block of M depends on the finger joints alone (each entry is a finger subtree's inertia at two of
        its own axes), so the cached inverse is exact until the fingers move; the inversion is a fifth of a step.
        """
        if self._M_ff_inv is None or np.max(np.abs(q_f - self._M_ff_q)) > 1e-3:
            self._M_ff_inv = np.linalg.inv(M_ff)
            self._M_ff_q = q_f.copy()
        return self._M_ff_inv

    def _arm_task(self, hand: str, t_s: float, qdd_n: np.ndarray, M_red: np.ndarray, h_red: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The arm's accelerations and torques from the task-space QP, in the reduced dynamics of the body."""
        dyn = self.dyn
        a = self.arm_idx[hand]
        rows = self.arm_rows[hand]
        traj = self.arm_task[hand]
        assert traj is not None
        R_ref, p_ref, vel_ref, acc_ref = traj.sample(t_s)
        cur = dyn.placement(hand)
        R = cur.rotation
        err = self._err6
        err[:3] = p_ref - cur.translation
        err[3:] = R @ pin.log3(R.T @ R_ref)
        status = self.task_status[hand]
        status.position_error_m = math.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2)
        status.rotation_error_rad = math.sqrt(err[3] ** 2 + err[4] ** 2 + err[5] ** 2)
        xdd = acc_ref + TASK_KP * err + TASK_KD * (vel_ref - dyn.velocity(hand))
        q_a, v_a = dyn.q[a], dyn.v[a]
        path = self.arm_posture_path[hand]
        if path is None:
            qdd_post = POSTURE_KP * (self.arm_posture[hand] - q_a) - POSTURE_KD * v_a
        else:
            qp, vp, ap = path.sample(t_s)
            qdd_post = ap + POSTURE_KP * (qp - q_a) + POSTURE_KD * (vp - v_a)
        M_rows = M_red.take(rows, 0)
        M_aa = M_rows.take(rows, 1)
        # The rest of the body's pull on the arm rows: the whole row product minus the arm's own block.
        h_eff = h_red[rows] + M_rows @ qdd_n - M_aa @ qdd_n[rows]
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
