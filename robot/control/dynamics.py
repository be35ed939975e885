"""Rigid-body dynamics of the robot from Pinocchio, refreshed once per control step."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..model import JointMap

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


class Dynamics:
    """M(q), h(q, q̇) = C(q, q̇)q̇ + g(q), and hand frame kinematics, all in Pinocchio's velocity order.

    ``update`` is called once per control step with MuJoCo's state; every other method reads what it computed.
    Hot path: the arrays are allocated once.
    """

    def __init__(self, model: pin.Model, jmap: JointMap, frames: dict[str, str]) -> None:
        self.model = model
        self.data = model.createData()
        self.jmap = jmap
        self.frame_ids = {key: model.getFrameId(name) for key, name in frames.items()}
        self.q = pin.neutral(model)
        self.v = np.zeros(model.nv)
        self.M = np.zeros((model.nv, model.nv))
        self.h = np.zeros(model.nv)
        self._zero = np.zeros(model.nv)

    def update(self, qpos: np.ndarray, qvel: np.ndarray, frames: bool = True) -> None:
        """Refresh q, v, M, h from MuJoCo's qpos and qvel; with ``frames``, also the frame kinematics a hand task
        needs (placements, Jacobians, velocities, drift)."""
        self.jmap.mj_to_pin_q(qpos, self.q)
        self.jmap.mj_to_pin_v(qvel, self.v)
        m, d = self.model, self.data
        if frames:
            # Kinematics with zero acceleration gives the drift term J̇q̇ as the frames' classical acceleration.
            pin.forwardKinematics(m, d, self.q, self.v, self._zero)
            pin.computeJointJacobians(m, d, self.q)
            pin.updateFramePlacements(m, d)
        # Pinocchio 4 fills both triangles of M (earlier releases filled only the upper one).
        self.M = pin.crba(m, d, self.q)
        self.h = pin.nonLinearEffects(m, d, self.q, self.v)

    def placement(self, key: str) -> pin.SE3:
        return self.data.oMf[self.frame_ids[key]]

    def jacobian(self, key: str) -> np.ndarray:
        """The frame's 6×nv Jacobian (linear; angular) in the world-aligned frame at the frame's origin."""
        return pin.getFrameJacobian(self.model, self.data, self.frame_ids[key], LWA)

    def drift(self, key: str) -> np.ndarray:
        """J̇q̇: the frame's classical acceleration at zero joint acceleration (linear; angular), world-aligned."""
        return pin.getFrameClassicalAcceleration(self.model, self.data, self.frame_ids[key], LWA).vector

    def velocity(self, key: str) -> np.ndarray:
        return pin.getFrameVelocity(self.model, self.data, self.frame_ids[key], LWA).vector
