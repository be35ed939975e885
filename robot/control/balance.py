"""Whole-body inverse dynamics of the floating G1 standing on both feet: one QP per control step.

The fingers are not in the QP: their torques are the grip's force control, a PD on their targets plus their bias
forces, clipped at the grip limit (as on the planar body), so their accelerations follow from the other dofs',
q̈_f = M_ff⁻¹ (τ_f − h_f − M_fn q̈_n). The QP solves the dynamics reduced by them, M̃ = M_nn − M_nf M_ff⁻¹ M_fn and
h̃ = h_n + M_nf M_ff⁻¹ (τ_f − h_f) (exact; it knows nothing of what the fingers press against).

Decision vector x = [q̈_n (the pelvis and the body joints); λ (12)], λ the two soles' contact wrenches (force;
moment) in each sole's own frame:

    min   Σ_k w_k ‖J_k q̈ + J̇_k q̇ − ẍ*_k‖²                      CoM, pelvis and torso orientation, hand poses,
                                                                 joint posture (every body joint)
    s.t.  M̃_b q̈_n + h̃_b = J_c,bᵀ λ                              the six unactuated rows of M̃ q̈_n + h̃ = Sᵀτ + J_cᵀλ
          J_c q̈_n + J̇_c q̇ = −K_c J_c q̇                          the soles stay where they are
          f_z ≥ f_min,  |f_x|, |f_y| ≤ μ f_z                     unilateral contact, friction pyramid
          |m_x| ≤ Y f_z,  |m_y| ≤ X f_z,  |m_z| ≤ μ_z f_z        centre of pressure inside each sole
          −τ_max ≤ M̃_j q̈_n + h̃_j − J_c,jᵀ λ ≤ τ_max              the body joints' torque limits
          q̈_min ≤ q̈_j ≤ q̈_max                                   stop at the joint limits within 50 ms

The body joints' torques follow from their rows, τ = M̃_j q̈_n + h̃_j − J_c,jᵀ λ. Solved with DAQP (dense, 47
variables). Gains and weights are in :class:`BalanceGains`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import daqp
import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from ..model import (
    ARM_JOINTS,
    FINGER_JOINTS,
    FOOT_BODIES,
    HANDS,
    PALM_BODY,
    TIMESTEP_S,
    FloatingJointMap,
)
from .support_polygon import hull_margin

LOCAL = pin.ReferenceFrame.LOCAL
LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
#: The sole frame in the ankle roll link: the middle of the four contact spheres (x −0.05…0.12, y ±0.025…0.03,
#: 5 mm radius at z −0.03), on their underside.
SOLE_OFFSET_M = np.array([0.035, 0.0, -0.035])
SOLE_HALF_LENGTH_M, SOLE_HALF_WIDTH_M = 0.085, 0.025
SOLE_FRAMES = {side: f"{side}_sole" for side in HANDS}
TORSO_FRAME = "torso_link"
PELVIS_FRAME = "pelvis"
_INF = 1e30
LIMIT_HORIZON_S = 0.05


@dataclass
class BalanceGains:
    com_kp: float = 100.0            # ω = 10 rad/s on the CoM
    com_kd: float = 20.0
    orientation_kp: float = 225.0
    orientation_kd: float = 30.0
    hand_kp: float = 400.0
    hand_kd: float = 40.0
    hand_ki: float = 2000.0           # integral action on the palm position: an unmodelled load in the hand
    hand_integral_limit: float = 0.02  # m s
    posture_kp: float = 100.0
    posture_kd: float = 20.0
    contact_kd: float = 20.0          # drives any sole velocity to zero
    w_com: float = 100.0
    w_orientation: float = 10.0
    w_hand: float = 30.0
    w_posture_legs: float = 0.1
    w_posture_upper: float = 1.0
    w_wrench: float = 1e-6
    w_qdd: float = 1e-6
    friction: float = 0.6             # of the pyramid (the floor's is 1.0)
    yaw_friction_m: float = 0.02
    cop_margin: float = 0.8           # of the sole's half length and width
    min_normal_n: float = 5.0
    finger_kp: float = 3.0
    finger_kd: float = 0.05


@dataclass
class HandTask:
    """A world pose for a palm, held by the QP's hand task (position; rotation matrix)."""

    position: np.ndarray
    rotation: np.ndarray


@dataclass
class BalanceTimings:
    pinocchio_s: float = 0.0
    qp_s: float = 0.0
    steps: int = 0
    failures: int = 0


@dataclass
class BalanceReference:
    com: np.ndarray
    pelvis_rotation: np.ndarray
    torso_rotation: np.ndarray
    q_joints: np.ndarray
    hands: dict[str, HandTask | None] = field(default_factory=lambda: {h: None for h in HANDS})
    #: The palm position error integrated over time, per hand (m s), for the hand task's integral action.
    hand_integral: dict[str, np.ndarray] = field(default_factory=lambda: {h: np.zeros(3) for h in HANDS})


def add_sole_frames(pmodel: pin.Model) -> None:
    """Give Pinocchio a frame at each sole's centre (see ``SOLE_OFFSET_M``), once."""
    for side, foot in zip(HANDS, FOOT_BODIES):
        if pmodel.existFrame(SOLE_FRAMES[side]):
            continue
        body = pmodel.frames[pmodel.getFrameId(foot)]
        placement = body.placement * pin.SE3(np.eye(3), SOLE_OFFSET_M)
        pmodel.addFrame(pin.Frame(SOLE_FRAMES[side], body.parentJoint, pmodel.getFrameId(foot), placement,
                                  pin.FrameType.OP_FRAME))


def _orientation_error(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """The rotation that takes R to R_ref, as a world-frame rotation vector."""
    return R @ pin.log3(R.T @ R_ref)


class StandingBalance:
    """Torques for the floating G1 standing on both soles, from MuJoCo's state, one QP per step."""

    def __init__(self, pmodel: pin.Model, jmap: FloatingJointMap, effort: np.ndarray,
                 gains: BalanceGains | None = None) -> None:
        add_sole_frames(pmodel)
        self.model = pmodel
        self.data = pmodel.createData()
        self.jmap = jmap
        self.gains = gains or BalanceGains()
        self.timestep_s = TIMESTEP_S
        nv = pmodel.nv
        self.nv, self.nj = nv, nv - 6
        self.effort = np.asarray(effort, dtype=float)            # per actuated joint, Pinocchio order
        self.sole_ids = [pmodel.getFrameId(SOLE_FRAMES[h]) for h in HANDS]
        self.torso_id = pmodel.getFrameId(TORSO_FRAME)
        self.pelvis_id = pmodel.getFrameId(PELVIS_FRAME)
        self.palm_ids = {h: pmodel.getFrameId(PALM_BODY[h]) for h in HANDS}
        self.finger_idx = np.concatenate([jmap.index(FINGER_JOINTS[h]) for h in HANDS])
        self.arm_idx = {h: jmap.index(ARM_JOINTS[h]) for h in HANDS}
        self.body_joint_idx = np.setdiff1d(np.arange(6, nv), self.finger_idx)   # actuated, not fingers
        self.q = pin.neutral(pmodel)
        self.v = np.zeros(nv)
        self._zero = np.zeros(nv)
        self.tau = np.zeros(self.nj)            # last torques, actuated joints in Pinocchio order
        self.wrench = np.zeros(12)
        self.success = True
        self.timings = BalanceTimings()
        self.reference: BalanceReference | None = None
        self.finger_ref = np.zeros(len(self.finger_idx))
        self.grip_limit = self.effort[self.finger_idx - 6].copy()
        self.q_lower = pmodel.lowerPositionLimit[7:].copy()
        self.q_upper = pmodel.upperPositionLimit[7:].copy()
        self._limit_gain = 2.0 / LIMIT_HORIZON_S ** 2
        self._build_wrench_constraints()
        self._build_qp_buffers()

    # --- references ----------------------------------------------------------------------------------------------

    def update(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Pinocchio's kinematics and dynamics at MuJoCo's state."""
        m, d = self.model, self.data
        self.jmap.mj_to_pin_q(qpos, self.q)
        self.jmap.mj_to_pin_v(qpos, qvel, self.v)
        pin.computeAllTerms(m, d, self.q, self.v)
        # Second-order kinematics at zero acceleration: the drifts J̇q̇ of every frame and of the CoM.
        pin.centerOfMass(m, d, self.q, self.v, self._zero)
        pin.updateFramePlacements(m, d)

    def hold_here(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Stand as the robot is now: the CoM over the middle of the soles, at today's height; the pelvis and torso
        level at today's heading; every joint where it is; no hand task. The fingers keep their targets and grip."""
        self.update(qpos, qvel)
        d = self.data
        soles = [d.oMf[i].translation for i in self.sole_ids]
        com = d.com[0].copy()
        com[:2] = 0.5 * (soles[0][:2] + soles[1][:2])
        self.reference = BalanceReference(
            com=com, pelvis_rotation=_level(d.oMf[self.pelvis_id].rotation),
            torso_rotation=_level(d.oMf[self.torso_id].rotation), q_joints=self.q[7:].copy())

    def set_hand(self, hand: str, task: HandTask | None) -> None:
        assert self.reference is not None
        self.reference.hands[hand] = task
        if task is None:
            self.reference.hand_integral[hand] = np.zeros(3)
            self.reference.q_joints[self.arm_idx[hand] - 6] = self.q[7:][self.arm_idx[hand] - 6]

    def support_polygon_margin(self, in_contact: np.ndarray | None = None) -> float:
        """How far the CoM's ground projection lies inside the support polygon (m; negative: outside): the convex
        hull of the soles in contact (both unless ``in_contact`` says otherwise), at the last :meth:`update`."""
        d = self.data
        c = d.com[0][:2]
        corners = []
        feet = [i for i, on in zip(self.sole_ids, [True, True] if in_contact is None else in_contact) if on]
        if not feet:
            return float("-inf")
        for i in feet:
            M = d.oMf[i]
            for sx in (-1, 1):
                for sy in (-1, 1):
                    corners.append((M.act(np.array([sx * SOLE_HALF_LENGTH_M, sy * SOLE_HALF_WIDTH_M, 0.0])))[:2])
        return hull_margin(np.array(corners), c)

    # --- the QP --------------------------------------------------------------------------------------------------

    def _build_wrench_constraints(self) -> None:
        g = self.gains
        mu, X, Y = g.friction, g.cop_margin * SOLE_HALF_LENGTH_M, g.cop_margin * SOLE_HALF_WIDTH_M
        rows = []    # one sole's wrench (fx fy fz mx my mz): row · w ≤ 0
        for sign in (1, -1):
            rows.append([sign, 0, -mu, 0, 0, 0])
            rows.append([0, sign, -mu, 0, 0, 0])
            rows.append([0, 0, -Y, sign, 0, 0])
            rows.append([0, 0, -X, 0, sign, 0])
            rows.append([0, 0, -g.yaw_friction_m, 0, 0, sign])
        one = np.array(rows, dtype=float)
        self._wrench_rows = np.zeros((2 * len(one) + 2, 12))
        self._wrench_upper = np.zeros(2 * len(one) + 2)
        for k in range(2):
            self._wrench_rows[k * len(one):(k + 1) * len(one), 6 * k:6 * k + 6] = one
            self._wrench_rows[2 * len(one) + k, 6 * k + 2] = -1.0          # −f_z ≤ −f_min
            self._wrench_upper[2 * len(one) + k] = -g.min_normal_n

    def _build_qp_buffers(self) -> None:
        """What every step's QP shares, allocated once: the cost matrix (its wrench diagonal constant, its q̈ block
        rewritten each step), the cost vector, the task rows' stack, the constraint matrix with its constant rows
        (the sole wrenches'), the bound vectors (their constant entries set), the constraint senses, and the
        posture weights for each combination of hand tasks. Everything is in the reduced coordinates: the dofs
        but the fingers' (``self._n``), then the two wrenches."""
        g, nv = self.gains, self.nv
        n = self._n = np.setdiff1d(np.arange(nv), self.finger_idx)       # pelvis, then the body joints
        nn = self.nn = len(n)
        nx = nn + 12
        n_w = len(self._wrench_rows)
        n_c = 18 + n_w + (nn - 6)
        self._H = np.zeros((nx, nx))
        self._H[np.arange(nn, nx), np.arange(nn, nx)] = 0.0 + g.w_wrench
        self._H_qdd = self._H[:nn, :nn]
        self._f_cost = np.zeros(nx)
        n_rows = 3 + 3 + 3 + 6 * len(HANDS)                 # CoM, pelvis, torso, the hands
        self._J_rows = np.zeros((n_rows, nv))
        self._b_rows = np.zeros(n_rows)
        self._w_rows = np.zeros(n_rows)
        self._w_rows[:3], self._w_rows[3:9] = g.w_com, g.w_orientation
        self._C = np.zeros((n_c, nx))
        self._C[18:18 + n_w, nn:] = self._wrench_rows
        self._up = np.zeros(nn + n_c)
        self._lo = np.zeros(nn + n_c)
        self._up[nn + 18:nn + 18 + n_w] = self._wrench_upper
        self._lo[nn + 18:nn + 18 + n_w] = -_INF
        self._sense = np.zeros(nn + n_c, dtype=np.intc)
        self._sense[nn:nn + 18] = 5                       # the dynamics' and the soles' rows are equalities
        self._diag_joints = (np.arange(6, nn), np.arange(6, nn))
        self._diag_qdd = np.diag_indices(nn)
        # The body joints' posture weights (Pinocchio's actuated order without the fingers; the legs first), per
        # set of hands with a task: their arms' weight drops to 1e-3 (the hand task moves them).
        bj = self.body_joint_idx
        w_posture = np.full(len(bj), g.w_posture_upper)
        w_posture[:12] = g.w_posture_legs
        self._w_posture = {}
        for tasks in ((), ("left",), ("right",), tuple(HANDS)):
            w = w_posture.copy()
            for hh in tasks:
                w[np.isin(bj, self.arm_idx[hh])] = 1e-3
            self._w_posture[tasks] = w
        self._bj_limit = self.effort[bj - 6]
        self._bj_lower, self._bj_upper = self.q_lower[bj - 6], self.q_upper[bj - 6]
        self._r_tau = 18 + n_w                            # the torque-limit rows start here
        self._up[:6], self._lo[:6] = _INF, -_INF         # the pelvis is free
        self._drift_c = np.zeros(12)
        self._fi = self.finger_idx - 6
        self._bi = bj - 6
        # M with the reduced dofs first, then the fingers: one gather per step, its blocks are views.
        perm = np.concatenate([n, self.finger_idx])
        self._ix_perm = np.ix_(perm, perm)
        self._fq, self._bq = self.finger_idx + 1, bj + 1     # the fingers and body joints in q (a quaternion)
        self._finger_rhs = np.zeros((len(self.finger_idx), 1 + len(n)))
        self._Jc = np.zeros((12, nv))

    def step(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """This step's torques (actuated joints, Pinocchio order); also kept in ``self.tau``."""
        t0 = time.perf_counter()
        self.update(qpos, qvel)
        t1 = time.perf_counter()
        ref = self.reference
        assert ref is not None, "hold_here() first"
        m, d, g = self.model, self.data, self.gains
        nn, q, v = self.nn, self.q, self.v
        M, h = d.M, d.nle
        n, fidx, fi, bi = self._n, self.finger_idx, self._fi, self._bi

        # The fingers first: their torques are the grip's force control (a PD on their targets plus their bias
        # forces, clipped at the grip limit), so their accelerations follow from the rest of the body's,
        #   q̈_f = a_f + B q̈_n,  a_f = M_ff⁻¹ (τ_f − h_f),  B = −M_ff⁻¹ M_fn,
        # and the QP solves the reduced dynamics of the other dofs: M̃ q̈_n + h̃ = Sᵀτ + J_cᵀλ with
        # M̃ = M_nn + M_nf B (the Schur complement) and h̃ = h_n + M_nf a_f. The soles', the pelvis's, the torso's
        # and the palms' Jacobians have no finger columns; the CoM's has (the fingers' mass), and its rows are
        # reduced the same way.
        h_f = h[fidx]
        tau_f = self.finger_torques(q[self._fq], v[fidx], h_f)
        Mp = M[self._ix_perm]
        M_ff, M_nf = Mp[nn:, nn:], Mp[:nn, nn:]
        rhs = self._finger_rhs
        np.subtract(tau_f, h_f, out=rhs[:, 0])
        rhs[:, 1:] = Mp[nn:, :nn]
        _, sol, info = dposv(M_ff, rhs)    # M_ff is positive definite (LAPACK: a tenth of np.linalg's cost)
        if info != 0:
            sol = np.linalg.solve(M_ff, rhs)
        a_f, B = sol[:, 0], -sol[:, 1:]
        M_red = Mp[:nn, :nn] + M_nf @ B
        h_red = h[n] + M_nf @ a_f

        # Cost: the tasks' rows J q̈ ≈ target, weighted (stacked in one buffer: CoM, pelvis, torso, then each hand
        # with a task); the posture task's rows are the identity on the body joints, so they add their weights
        # to H's diagonal (and to f) directly.
        J_rows, b_rows, w_rows = self._J_rows, self._b_rows, self._w_rows
        J_rows[:3] = d.Jcom
        b_rows[:3] = g.com_kp * (ref.com - d.com[0]) - g.com_kd * d.vcom[0] - d.acom[0]
        r = 3
        for fid, R_ref in ((self.pelvis_id, ref.pelvis_rotation), (self.torso_id, ref.torso_rotation)):
            J_rows[r:r + 3] = pin.getFrameJacobian(m, d, fid, LWA)[3:]
            R = d.oMf[fid].rotation
            w = pin.getFrameVelocity(m, d, fid, LWA).angular
            drift = pin.getFrameClassicalAcceleration(m, d, fid, LWA).angular
            b_rows[r:r + 3] = g.orientation_kp * _orientation_error(R, R_ref) - g.orientation_kd * w - drift
            r += 3
        tasks = []
        for hh in HANDS:
            ht = ref.hands[hh]
            if ht is None:
                continue
            tasks.append(hh)
            fid = self.palm_ids[hh]
            J_rows[r:r + 6] = pin.getFrameJacobian(m, d, fid, LWA)
            M_f = d.oMf[fid]
            vel = pin.getFrameVelocity(m, d, fid, LWA).vector
            drift = pin.getFrameClassicalAcceleration(m, d, fid, LWA).vector
            err = np.concatenate([ht.position - M_f.translation, _orientation_error(M_f.rotation, ht.rotation)])
            integral = ref.hand_integral[hh]
            integral += err[:3] * self.timestep_s
            np.clip(integral, -g.hand_integral_limit, g.hand_integral_limit, out=integral)
            target = g.hand_kp * err - g.hand_kd * vel - drift
            target[:3] += g.hand_ki * integral
            b_rows[r:r + 6] = target
            w_rows[r:r + 6] = g.w_hand
            r += 6
        w_post = self._w_posture[tuple(tasks)]
        # The CoM rows in the reduced coordinates (the other tasks' finger columns are zero).
        Jcom_f = d.Jcom[:, fidx]
        J = J_rows[:r][:, n]
        J[:3] += Jcom_f @ B
        b = b_rows[:r].copy()
        b[:3] -= Jcom_f @ a_f
        # Posture: every body joint toward its reference.
        q_b, v_b = q[self._bq], v[self.body_joint_idx]
        qdd_post = g.posture_kp * (ref.q_joints[bi] - q_b) - g.posture_kd * v_b
        Jw = J.T * w_rows[:r]
        H, f = self._H, self._f_cost
        np.matmul(Jw, J, out=self._H_qdd)
        H[self._diag_joints] += w_post
        H[self._diag_qdd] += g.w_qdd
        f[:nn] = -(Jw @ b)
        f[6:nn] -= w_post * qdd_post

        # Constraints (the wrench rows are constant; every other block is written each step).
        Jc_full = self._Jc
        Jc_full[:6] = pin.getFrameJacobian(m, d, self.sole_ids[0], LOCAL)
        Jc_full[6:] = pin.getFrameJacobian(m, d, self.sole_ids[1], LOCAL)
        vc = Jc_full @ v
        Jc = Jc_full[:, n]
        drift_c = self._drift_c
        drift_c[:6] = pin.getFrameAcceleration(m, d, self.sole_ids[0], LOCAL).vector
        drift_c[6:] = pin.getFrameAcceleration(m, d, self.sole_ids[1], LOCAL).vector
        C, up, lo = self._C, self._up, self._lo
        r_tau = self._r_tau
        Jc_T = Jc.T
        C[:6, :nn] = M_red[:6]
        C[:6, nn:] = -Jc_T[:6]
        C[6:18, :nn] = Jc
        C[r_tau:, :nn] = M_red[6:]
        C[r_tau:, nn:] = -Jc_T[6:]
        # The bounds: DAQP takes the simple bounds on q̈ as their leading entries. Each body joint decelerates in
        # time to stop at its limit within LIMIT_HORIZON_S; the pelvis is free.
        # (A joint already past a limit gets a bound that brings it back: upper > lower keeps the two apart.)
        reach = q_b + v_b * LIMIT_HORIZON_S
        up[6:nn] = (self._bj_upper - reach) * self._limit_gain
        lo[6:nn] = (self._bj_lower - reach) * self._limit_gain
        c0 = nn                    # the general constraints' bounds follow
        up[c0:c0 + 6] = lo[c0:c0 + 6] = -h_red[:6]
        up[c0 + 6:c0 + 18] = lo[c0 + 6:c0 + 18] = -drift_c - g.contact_kd * vc
        h_b = h_red[6:]
        lim = self._bj_limit
        np.subtract(lim, h_b, out=up[c0 + r_tau:])
        np.subtract(-lim, h_b, out=lo[c0 + r_tau:])
        x, _, exitflag, _ = daqp.solve(H, f, C, up, lo, self._sense)
        t2 = time.perf_counter()
        self.timings.pinocchio_s += t1 - t0
        self.timings.qp_s += t2 - t1
        self.timings.steps += 1
        self.success = exitflag > 0
        if not self.success:
            # No admissible wrench: the CoM has left the soles or a torque limit binds. Keep the posture PD on the
            # joints (what a real robot's safety controller does) and report it: the caller decides it is a fall.
            self.timings.failures += 1
            self.tau[bi] = np.clip(M[6:, 6:][bi][:, bi] @ qdd_post + h[6:][bi], -self._bj_limit, self._bj_limit)
        else:
            qdd, lam = x[:nn], x[nn:]
            self.wrench[:] = lam
            self.tau[bi] = M_red[6:] @ qdd + h_b - Jc_T[6:] @ lam
        self.tau[fi] = tau_f
        return self.tau

    def finger_torques(self, q_f: np.ndarray, v_f: np.ndarray, bias: np.ndarray | None = None) -> np.ndarray:
        """The grip's force control: a PD on the finger targets (plus ``bias``, the fingers' bias forces, when
        given), clipped at the grip limit."""
        g = self.gains
        tau = g.finger_kp * (self.finger_ref - q_f) - g.finger_kd * v_f
        if bias is not None:
            tau += bias
        # np.minimum/np.maximum: np.clip's result without its Python-level dispatch (a fifth of a step's cost)
        return np.minimum(np.maximum(tau, -self.grip_limit, out=tau), self.grip_limit, out=tau)


def _level(R: np.ndarray) -> np.ndarray:
    """R's heading alone: the rotation about the world z that points x where R points its x."""
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
