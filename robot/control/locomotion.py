"""Walking: a pretrained G1 29-DoF velocity-tracking policy (Holosoma's FastSAC, ONNX), run with onnxruntime.

Every 20 ms the policy reads the pelvis IMU (angular velocity, projected gravity), the velocity command, the 29 body
joints' positions and velocities, its own last action and a gait phase, and returns joint targets; a PD with the
policy's own gains turns them into torques at every 2 ms physics step. Where the file comes from, and its licence,
is ``policies/NOTICE.md``.

The arms can be taken from the policy: :meth:`WalkingPolicy.hold_arms` gives an arm fixed joint targets (the carry
posture) that override the policy's, under stiffer gains and gravity compensation; the policy then reads its own
targets for that arm, as if it tracked them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources

import numpy as np
import onnxruntime as ort

from ..model import ARM_JOINTS, HANDS, FloatingJointMap

POLICY_FILE = "g1_29dof_loco_fastsac.onnx"
POLICY_SHA256 = "8346fd90778439395922a8c7256f24125ae84b8dea949128bac9e23c02bc7717"
POLICY_PERIOD_STEPS = 10           # 50 Hz at the 2 ms physics step
GAIT_PERIOD_S = 1.0
ACTION_SCALE = 0.25
# Holosoma's g1_29dof default joint angles, in the policy's joint order (legs, waist, left arm, right arm).
DEFAULT_ANGLES_RAD = np.array(
    [-0.312, 0.0, 0.0, 0.669, -0.363, 0.0] * 2 + [0.0, 0.0, 0.0]
    + [0.2, 0.2, 0.0, 0.6, 0.0, 0.0, 0.0] + [0.2, -0.2, 0.0, 0.6, 0.0, 0.0, 0.0])
ANG_VEL_SCALE, DOF_VEL_SCALE = 0.25, 0.05
#: Gains of an arm held at the carry posture, with gravity compensation (the policy's own arm gains, 14 N m/rad,
#: sag under a load).
CARRY_KP, CARRY_KD = 150.0, 6.0
MAX_SPEED_M_S, MAX_TURN_RAD_S = 0.6, 0.8


def _quat_rotate_inverse(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, x, y, z = q_wxyz
    u = np.array([x, y, z])
    return v * (2.0 * w * w - 1.0) - np.cross(u, v) * w * 2.0 + u * (2.0 * float(u @ v))


@dataclass
class WalkingState:
    """What the policy remembers between steps, for snapshots."""

    last_action: np.ndarray
    target: np.ndarray
    phase: np.ndarray
    standing: bool
    command: np.ndarray
    arm_hold: dict[str, np.ndarray | None]
    step_count: int


class WalkingPolicy:
    """Joint torques for the floating G1's 29 body joints from the walking policy."""

    def __init__(self, jmap: FloatingJointMap, effort: np.ndarray) -> None:
        path = resources.files("ctm_mcp.robot.control") / "policies" / POLICY_FILE
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1       # one thread: the same action for the same input, every run
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.session = ort.InferenceSession(path.read_bytes(), options, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.names = tuple(json.loads(meta["dof_names"]))
        self.kp = np.array(json.loads(meta["kp"]), dtype=float)
        self.kd = np.array(json.loads(meta["kd"]), dtype=float)
        self._input = self.session.get_inputs()[0].name
        lookup = {n: i for i, n in enumerate(jmap.names)}
        # Where each policy joint sits among the actuated joints (jmap order) and in MuJoCo's qpos/qvel.
        self.joint_idx = np.array([lookup[n] for n in self.names])
        self.mj_q = jmap.mj_q[self.joint_idx]
        self.mj_v = jmap.mj_v[self.joint_idx]
        self.base_qadr, self.base_dadr = jmap.base_qadr, jmap.base_dadr
        self.effort = np.asarray(effort, dtype=float)[self.joint_idx]
        self._neg_effort = -self.effort
        self.arm_slots = {h: np.array([self.names.index(n) for n in ARM_JOINTS[h]]) for h in HANDS}
        self._phase_dt = 2 * np.pi * POLICY_PERIOD_STEPS * 0.002 / GAIT_PERIOD_S
        self.reset()

    def reset(self) -> None:
        self.last_action = np.zeros(len(self.names))
        self.target = DEFAULT_ANGLES_RAD.copy()
        self.phase = np.array([np.pi, np.pi])
        self.standing = True
        self.command = np.zeros(3)
        self.arm_hold: dict[str, np.ndarray | None] = {h: None for h in HANDS}
        self.step_count = 0

    def set_command(self, vx_m_s: float, vy_m_s: float, yaw_rate_rad_s: float) -> None:
        """Velocity command in the pelvis frame, clipped to what the policy was trained on (and slower)."""
        self.command[:] = (np.clip(vx_m_s, -MAX_SPEED_M_S, MAX_SPEED_M_S),
                           np.clip(vy_m_s, -MAX_SPEED_M_S / 2, MAX_SPEED_M_S / 2),
                           np.clip(yaw_rate_rad_s, -MAX_TURN_RAD_S, MAX_TURN_RAD_S))

    def hold_arms(self, hand: str, q_arm: np.ndarray | None) -> None:
        """Hold ``hand``'s arm at these joint angles (``ARM_JOINTS`` order) while walking; None: the policy's."""
        self.arm_hold[hand] = None if q_arm is None else np.array(q_arm, dtype=float)

    def observation(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        a, d = self.base_qadr, self.base_dadr
        gravity = _quat_rotate_inverse(qpos[a + 3:a + 7], np.array([0.0, 0.0, -1.0]))
        dof_pos = qpos[self.mj_q] - DEFAULT_ANGLES_RAD
        dof_vel = qvel[self.mj_v] * DOF_VEL_SCALE
        # A held arm is hidden from the policy: it reads its own last targets for that arm, as if the arm tracked
        # them. Shown the arm held still, it steered against it (0.04–0.07 rad of heading lost in 2 s; hidden,
        # 0.01).
        for h in HANDS:
            if self.arm_hold[h] is not None:
                s = self.arm_slots[h]
                dof_pos[s] = self.target[s] - DEFAULT_ANGLES_RAD[s]
                dof_vel[s] = 0.0
        terms = {                                 # the policy reads its terms in sorted name order
            "actions": self.last_action,
            "base_ang_vel": qvel[d + 3:d + 6] * ANG_VEL_SCALE,   # MuJoCo's free-joint angular velocity: pelvis frame
            "command_ang_vel": self.command[2:3],
            "command_lin_vel": self.command[:2],
            "cos_phase": np.cos(self.phase),
            "dof_pos": dof_pos,
            "dof_vel": dof_vel,
            "projected_gravity": gravity,
            "sin_phase": np.sin(self.phase),
        }
        return np.concatenate([np.asarray(terms[k], dtype=np.float32).ravel() for k in sorted(terms)])[None]

    def step(self, qpos: np.ndarray, qvel: np.ndarray, arm_gravity: dict[str, np.ndarray] | None = None
             ) -> np.ndarray:
        """This physics step's torques for the policy's joints (``self.names`` order). ``arm_gravity``: each held
        arm's gravity torques (``ARM_JOINTS`` order), added to its hold so that a loaded arm does not sag."""
        if self.step_count % POLICY_PERIOD_STEPS == 0:
            self._advance_phase()
            action = self.session.run(None, {self._input: self.observation(qpos, qvel)})[0][0].astype(float)
            self.last_action = np.clip(action, -100.0, 100.0)
            self.target = DEFAULT_ANGLES_RAD + ACTION_SCALE * self.last_action
        self.step_count += 1
        q, v = qpos[self.mj_q], qvel[self.mj_v]
        tau = self.kp * (self.target - q) - self.kd * v
        for h in HANDS:
            hold = self.arm_hold[h]
            if hold is not None:
                s = self.arm_slots[h]
                tau[s] = CARRY_KP * (hold - q[s]) - CARRY_KD * v[s]
                if arm_gravity is not None:
                    tau[s] += arm_gravity[h]
        return np.minimum(np.maximum(tau, self._neg_effort, out=tau), self.effort, out=tau)   # np.clip's result

    def _advance_phase(self) -> None:
        if not self.command.any():
            self.phase[:] = np.pi            # both feet in the same phase: stand
            self.standing = True
        elif self.standing:
            self.phase = np.array([0.0, np.pi])
            self.standing = False
        else:
            self.phase = np.fmod(self.phase + self._phase_dt + np.pi, 2 * np.pi) - np.pi

    def state(self) -> WalkingState:
        return WalkingState(self.last_action.copy(), self.target.copy(), self.phase.copy(), self.standing,
                            self.command.copy(), {h: None if a is None else a.copy() for h, a in self.arm_hold.items()},
                            self.step_count)

    def set_state(self, s: WalkingState) -> None:
        self.last_action, self.target, self.phase = s.last_action.copy(), s.target.copy(), s.phase.copy()
        self.standing, self.command = s.standing, s.command.copy()
        self.arm_hold = {h: None if a is None else a.copy() for h, a in s.arm_hold.items()}
        self.step_count = s.step_count
