"""Rigid-body dynamics of the robot from Pinocchio, refreshed once per control step."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..model import JointMap

LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
WORLD = pin.Convention.WORLD


class Dynamics:
    """M(q), h(q, q̇) = C(q, q̇)q̇ + g(q), and hand frame kinematics, all in Pinocchio's velocity order.

    ``update`` is called once per control step with MuJoCo's state; every other method reads what it computed.
    Hot path: nothing is allocated per step. ``M`` and ``h`` are views of Pinocchio's own ``data.M`` and
    ``data.nle``, which ``crba`` and ``nonLinearEffects`` fill in place: they stay the same arrays from step to step
    (read them before the next ``update``; copy what must outlive it).
    """

    def __init__(self, model: pin.Model, jmap: JointMap, frames: dict[str, str]) -> None:
        self.model = model
        self.data = model.createData()
        self.jmap = jmap
        self.frame_ids = {key: model.getFrameId(name) for key, name in frames.items()}
        self.q = pin.neutral(model)
        self.v = np.zeros(model.nv)
        self.M = self.data.M        # a view: crba writes both triangles into it
        self.h = self.data.nle      # a view: nonLinearEffects writes into it
        self._zero = np.zeros(model.nv)
        # Pinocchio's coordinates in MuJoCo's order, gathered by one fancy index into q and v when the map's
        # Pinocchio side is the identity order (it is for this robot; a general map falls back to the scatter).
        identity = np.arange(model.nv)
        self._q_gather = jmap.mj_q if np.array_equal(jmap.pin_q, identity[:model.nq]) else None
        self._v_gather = jmap.mj_v if np.array_equal(jmap.pin_v, identity) else None

    def update(self, qpos: np.ndarray, qvel: np.ndarray, frames: bool = True) -> None:
        """Refresh q, v, M, h from MuJoCo's qpos and qvel; with ``frames``, also the frame kinematics a hand task
        needs (placements, Jacobians, velocities, drift)."""
        if self._q_gather is not None:
            self.q[:] = qpos[self._q_gather]
        else:
            self.jmap.mj_to_pin_q(qpos, self.q)
        if self._v_gather is not None:
            self.v[:] = qvel[self._v_gather]
        else:
            self.jmap.mj_to_pin_v(qvel, self.v)
        m, d = self.model, self.data
        if frames:
            # Kinematics with zero acceleration gives the drift term J̇q̇ as the frames' classical acceleration.
            pin.forwardKinematics(m, d, self.q, self.v, self._zero)
            pin.updateFramePlacements(m, d)
        # Both fill Pinocchio's data in place (self.M, self.h are views of it); their return values are copies,
        # dropped. Pinocchio 4 fills both triangles of M (earlier releases filled only the upper one). The world
        # convention is the faster CRBA, and it leaves the joint Jacobians in data.J as a by-product (the same
        # numbers computeJointJacobians gives, which the frame Jacobians then read), at the same joint placements.
        pin.crba(m, d, self.q, WORLD)
        pin.nonLinearEffects(m, d, self.q, self.v)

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
