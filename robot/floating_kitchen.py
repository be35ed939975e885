"""The floating G1 behind the kitchen robot's interface: the server's tools on a body that stands and walks.

:class:`FloatingKitchenRobot` is a :class:`~.kitchen_robot.KitchenRobot` whose body is a
:class:`~.humanoid.FloatingRobot` instead of the planar :class:`~.sim.Simulation`. Everything that only reads the
body (the scene and robot state, the head camera, the gate's sensors, the joint-state telemetry) reads it through
the attributes the two share. What moves differs:

* each motion tool's ``check_floating`` checks its preconditions exactly, as the planar checks do (a free or holding
  hand, the robot at the location, the object on a surface and within the arm's reach from the edge;
  :mod:`.floating_checks`);
* its ``run_floating`` walks, grasps and places with the contact QP and the walking policy
  (:mod:`.humanoid_manipulation`; :func:`~.humanoid_skills.run_floating_skill` turns how a motion ended
  into the tools' outcome: a fall is ``fell``, unsafe, the body back at its last standing snapshot; an e-stop is
  ``stopped``).

The joint state's positions start with the pelvis's six coordinates (``FLOATING_BASE_JOINTS``: x, y, z in the world,
then roll, pitch, yaw), its velocities with the pelvis's world-frame linear and angular velocity, so the MCAP log
carries the floating base's full pose in the same message as the planar base's three joints.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from .humanoid import FloatingRobot, FloatingSnapshot
from .humanoid_skills import run_floating_skill
from .kitchen_robot import KitchenRobot, _reach_target
from .outcome import Reason, SkillOutcome
from .scene import Scene

if TYPE_CHECKING:
    from .tools import MotionCall

#: The pelvis's coordinates at the head of a floating joint state (positions: m and rad; velocities: world frame).
FLOATING_BASE_JOINTS = ("pelvis_x", "pelvis_y", "pelvis_z", "pelvis_roll", "pelvis_pitch", "pelvis_yaw")
REACH_TOLERANCE_M = 0.02


class FloatingKitchenRobot(KitchenRobot):
    """The floating G1 in the SayCan kitchen, built from a scene spec and a seed; the tools' interface of
    :class:`KitchenRobot`."""

    base = "floating"
    sim: FloatingRobot          # type: ignore[assignment]

    def _new_body(self, built: Scene) -> FloatingRobot:           # type: ignore[override]
        return FloatingRobot(built, built.seed)

    def _settle_new(self, sim: FloatingRobot) -> None:            # type: ignore[override]
        """Nothing to do: the body settled standing when it was built."""

    def _pick_up(self, sim: FloatingRobot, obj: str, hand: str) -> SkillOutcome:   # type: ignore[override]
        from .humanoid_skills import grasp_object

        return grasp_object(sim, obj, hand)

    # --- motions -------------------------------------------------------------------------------------------------

    def precheck(self, call: MotionCall) -> SkillOutcome | None:
        return call.tool.check_floating(self, call)

    def run(self, call: MotionCall, *, progress: Any = None) -> SkillOutcome:
        refusal = self.precheck(call)
        if refusal is not None:
            return refusal
        return call.tool.run_floating(self, call, progress)

    def navigate(self, target: str | None = None, x: Any = None, y: Any = None, yaw: Any = None, *,
                 progress: Any = None) -> SkillOutcome:
        return self.run(self.bind("move_to", {"target": target, "x": x, "y": y, "yaw": yaw}))

    def grasp(self, object: str, hand: str = "auto", *, progress: Any = None) -> SkillOutcome:  # noqa: A002
        return self.run(self.bind("grasp", {"object": object, "hand": hand}))

    def place(self, location: str, hand: str = "auto", *, progress: Any = None) -> SkillOutcome:
        return self.run(self.bind("place", {"location": location, "hand": hand}))

    def reach(self, hand: str, position: Any, rpy: Any = (0.0, 0.0, 0.0), *, progress: Any = None) -> SkillOutcome:
        p, r = _reach_target(hand, position, rpy)
        body = self.sim

        def motion() -> SkillOutcome:
            error = body.reach(hand, p, pin.rpy.rpyToMatrix(r))
            ok = error < REACH_TOLERANCE_M
            return SkillOutcome("reach", ok, Reason.REACHED if ok else Reason.MISSED,
                                f"the {hand} palm is {100 * error:.1f} cm from the target", final_error=error)

        return run_floating_skill(body, "reach", motion)

    def hold(self) -> SkillOutcome:
        self.sim.hold_still()
        return SkillOutcome("hold", True, Reason.OK, "standing, holding the current posture")

    def stop(self) -> SkillOutcome:
        """Emergency stop of a robot at rest or just halted: stand still where it is, on both feet."""
        body = self.sim
        body.hold_still(0.3)
        speed = float(np.abs(body.data.qvel[body.jmap.mj_v]).max())
        return SkillOutcome("stop", True, Reason.OK, f"stopped, standing; largest joint speed now {speed:.3f}",
                            final_error=speed)

    # --- queries -------------------------------------------------------------------------------------------------

    def joint_state_rows(self) -> tuple[float, list[str], np.ndarray, tuple[float, float, float]]:
        """As the planar body's, the floating base's six coordinates first: the pelvis's x, y, z and roll, pitch,
        yaw; its world linear and angular velocity; no torque or PWM."""
        body = self.sim
        d, jm = body.data, body.jmap
        a, dadr = jm.base_qadr, jm.base_dadr
        roll, pitch, yaw = body.pelvis_rpy()
        tau = body.torque_command()
        values = np.zeros((5, len(self._joint_names)))
        values[0, 0:3] = d.qpos[a:a + 3]
        values[0, 3:6] = roll, pitch, yaw
        values[0, 6:] = d.qpos[jm.mj_q]
        values[1, 0:3] = d.qvel[dadr:dadr + 3]
        values[1, 3:6] = body.pelvis_angular_velocity_world()
        values[1, 6:] = d.qvel[jm.mj_v]
        values[2, 6:] = values[3, 6:] = tau
        values[4, 6:] = d.ctrl[jm.mj_actuator]
        return body.time_s, self._joint_names, values, (float(d.qpos[a]), float(d.qpos[a + 1]), yaw)

    @staticmethod
    def _joint_names_of(jm: Any) -> list[str]:
        return [*FLOATING_BASE_JOINTS, *jm.names]

    def balance_state(self) -> dict[str, list[float]]:
        """The IMU and the foot forces, as the robot state reports them."""
        gyro, gravity = self.sim.imu()
        return {"imu_angular_velocity": [round(float(v), 5) for v in gyro],
                "imu_gravity": [round(float(v), 5) for v in gravity],
                "foot_forces_n": [round(float(v), 2) for v in self.sim.foot_forces()]}

    # --- snapshots -----------------------------------------------------------------------------------------------

    def snapshot(self) -> FloatingSnapshot:      # type: ignore[override]
        return self.sim.snapshot()                # the body's state, what the hands hold included

    def restore(self, snapshot: Any) -> None:
        self.sim.restore(snapshot)


__all__ = ["FLOATING_BASE_JOINTS", "FloatingKitchenRobot"]
