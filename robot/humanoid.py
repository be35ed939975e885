"""The floating G1: a free joint at the pelvis, standing and walking on its own feet in the kitchen.

Two controllers share the body, and one of them is in charge at each 2 ms step:

* **standing** (:class:`~.control.balance.StandingBalance`): the whole-body QP with both soles in contact, which
  keeps the CoM over the soles while the hand tasks reach;
* **walking** (:class:`~.control.locomotion.WalkingPolicy`): the pretrained velocity-tracking policy, fed velocity
  commands by a path follower along the same A* path the planar body drives (:mod:`.walking`); an arm that holds
  something is held at its carry posture, a free arm swings as the policy's.

A walk ends by commanding zero velocity until both feet are flat and still, then standing hands over to the QP. An
e-stop does the same at once: the command is zero from the next control step. A fall (the pelvis below
``FALL_PELVIS_HEIGHT_M``, or a robot link other than a sole on the floor) ends any motion as ``fell``; the robot
is then restored to the last standing snapshot.

Grasp, carry and place are :mod:`.humanoid_manipulation`; the motion tools reach this body through their
``run_floating``, and the server through :class:`~.floating_kitchen.FloatingKitchenRobot` (``--base floating``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from .catalog import LOCATIONS
from .control.balance import HandTask, StandingBalance
from .control.ik import ArmIK
from .control.locomotion import WalkingPolicy, WalkingState
from .kitchen import Pose2D, standoff_pose
from .model import (
    FOOT_BODIES,
    HANDS,
    PALM_BODY,
    REST_ARM_RAD,
    STANDING_POSTURE_RAD,
    TOUCH_LINKS,
    build_floating_joint_map,
    build_pinocchio,
    standing_pelvis_height_m,
)
from .observers import Observers
from .physics_state import physics_state, restore_physics, sleep_state
from .planner import FloorMap
from .scene import Scene
from .sim import MotionStopped, contact_partners
from .walking import Fell, WalkingMixin, WalkResult  # noqa: F401  (Fell and WalkResult: part of this module's API)

FALL_PELVIS_HEIGHT_M = 0.55
#: A guarded reach (``reach(until=...)``) asks its guard every this many physics steps (10 ms).
GUARD_STEPS = 5
_LEGS_AND_WAIST = 15             # the first actuated joints in Pinocchio's order: both legs, then the waist


@dataclass
class FloatingSnapshot:
    time_s: float
    state: np.ndarray            # MuJoCo's integration state (qpos, qvel, act, warm start, ctrl, applied forces)
    mode: str
    walking: WalkingState
    reference: object
    finger_ref: np.ndarray
    grip_limit: np.ndarray       # the fingers' torque limits (a grasp lowers them to its grip)
    sleep: tuple                 # MuJoCo's sleep state (physics_state.sleep_state)
    held: dict[str, str | None]  # what each hand holds


class FloatingRobot(WalkingMixin):
    """The floating G1 in a kitchen scene (``Scene.from_text``), stepped under its standing or walking controller.

    It reads like :class:`~.sim.Simulation` where the kitchen's queries, sensors and cameras read a body (the
    objects, the base pose, the touch sensors, the observers, the stop requests), so
    :class:`~.floating_kitchen.FloatingKitchenRobot` serves it through the same tools."""

    floating = True

    def __init__(self, scene: str | Scene | None = None, seed: int = 0, at: str | None = None) -> None:
        self.scene = scene if isinstance(scene, Scene) else Scene.from_text(scene, seed)
        self.model = self.scene.build(base="floating")
        self.data = mujoco.MjData(self.model)
        self.pmodel = build_pinocchio(base="floating")
        self.jmap = build_floating_joint_map(self.model, self.pmodel)
        self.pmodel.armature[self.jmap.pin_v] = self.model.dof_armature[self.jmap.mj_v]
        self.effort = self.model.actuator_gear[self.jmap.mj_actuator, 0].copy()
        self.weight_n = float(pin.computeTotalMass(self.pmodel)) * 9.81
        self.balance = StandingBalance(self.pmodel, self.jmap, self.effort)
        self.walker = WalkingPolicy(self.jmap, self.effort)
        self._walker_act = self.jmap.mj_actuator[self.walker.joint_idx]
        self._walker_effort = self.effort[self.walker.joint_idx]
        fi = self.balance.finger_idx - 6      # the fingers' MuJoCo addresses, actuators and ratings, once
        self._finger_adr = (self.jmap.mj_q[fi], self.jmap.mj_v[fi], self.jmap.mj_actuator[fi], self.effort[fi])
        self._gravity_data = self.pmodel.createData()
        self._q_pin = pin.neutral(self.pmodel)
        self.floor = FloorMap()
        self.mode = "standing"
        #: What each hand holds (set by the grasp and place of :mod:`.humanoid_manipulation`).
        self.held: dict[str, str | None] = {h: None for h in HANDS}
        self._stop = False
        self._stop_at_s: float | None = None
        self.stopped_at_s: float | None = None      # when the last walk's command went to zero on an e-stop
        #: Called with the fraction of the way walked (by straight-line distance to the goal) at each policy step.
        self.walk_progress: Callable[[float], None] | None = None
        self.pelvis = int(self.model.body("pelvis").id)
        self.pelvis_body = self.pelvis
        self.object_names = list(self.scene.objects)
        self.object_body = {n: int(self.model.body(n).id) for n in self.object_names}
        self.object_geom = {n: int(self.model.geom(n).id) for n in self.object_names}
        self.object_qadr = {n: int(self.model.joint(n).qposadr[0]) for n in self.object_names}
        self.object_dadr = {n: int(self.model.joint(n).dofadr[0]) for n in self.object_names}
        self.touch_adr = {link: int(self.model.sensor(f"{link}_touch").adr[0])
                          for h in HANDS for link in TOUCH_LINKS[h]}
        self._observers = Observers()
        self.halted_at_s: float | None = None       # when a stop halted the last standing motion
        self._halt_on_stop = True                   # False inside through_stop()
        self._index_contacts()
        self.ik = {h: ArmIK(self.pmodel, PALM_BODY[h], self.jmap.pin_q[self.balance.arm_idx[h] - 6],
                            self.balance.arm_idx[h]) for h in HANDS}
        self._place(standoff_pose(LOCATIONS[at or self.scene.spec.robot_at]))
        # The stance the QP returns to after a walk (the policy walks lower, knees more bent).
        self._stance_legs = self.balance.reference.q_joints[:_LEGS_AND_WAIST].copy()
        self._stance_com_z = float(self.balance.reference.com[2])
        self._last_standing = self.snapshot()

    # --- set-up --------------------------------------------------------------------------------------------------

    def _index_contacts(self) -> None:
        m = self.model
        root = m.body_rootid[self.pelvis]
        feet = {m.body(name).id for name in FOOT_BODIES}
        self._floor_geom = int(m.geom("floor").id)
        self._foot_body = [m.body(name).id for name in FOOT_BODIES]
        #: Per geom: the robot's own (a link of its body tree), and each hand's (its ``<hand>_hand_*`` links).
        self.robot_geom = m.body_rootid[m.geom_bodyid] == root
        self.hand_geom = {h: np.array([m.body(int(b)).name.startswith(f"{h}_hand_") for b in m.geom_bodyid])
                          for h in HANDS}
        # Per geom: would its touching the floor be a fall (a robot link that is not a sole)? As Python bools: the
        # fall test runs every step over a handful of contacts, where a loop beats NumPy's per-call cost.
        self._falls_on_floor = [bool(self.robot_geom[g]) and int(m.geom_bodyid[g]) not in feet
                                for g in range(m.ngeom)]

    def _place(self, pose: Pose2D) -> None:
        m, d = self.model, self.data
        a = self.jmap.base_qadr
        d.qpos[a:a + 3] = [pose.x_m, pose.y_m, standing_pelvis_height_m() - 0.001]
        d.qpos[a + 3:a + 7] = [math.cos(pose.yaw_rad / 2), 0.0, 0.0, math.sin(pose.yaw_rad / 2)]
        for name, value in {**STANDING_POSTURE_RAD, **REST_ARM_RAD["left"], **REST_ARM_RAD["right"]}.items():
            d.qpos[m.joint(name).qposadr[0]] = value
        mujoco.mj_forward(m, d)
        self.balance.hold_here(d.qpos, d.qvel)
        self.settle(0.3)

    # --- state ---------------------------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def base_pose(self) -> np.ndarray:
        """Pelvis (x, y, yaw) in the world."""
        a = self.jmap.base_qadr
        return np.array([self.data.qpos[a], self.data.qpos[a + 1], self.pelvis_rpy()[2]])

    def pelvis_rpy(self) -> tuple[float, float, float]:
        """The pelvis's roll, pitch and yaw in the world (rad)."""
        a = self.jmap.base_qadr
        w, x, y, z = self.data.qpos[a + 3:a + 7]
        return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
                math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))

    def pelvis_angular_velocity_world(self) -> np.ndarray:
        """The pelvis's angular velocity in the world frame (rad/s; MuJoCo's free joint gives it in the pelvis's)."""
        a, dadr = self.jmap.base_qadr, self.jmap.base_dadr
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, self.data.qpos[a + 3:a + 7])
        return R.reshape(3, 3) @ self.data.qvel[dadr + 3:dadr + 6]

    def object_position(self, name: str) -> np.ndarray:
        return self.data.xpos[self.object_body[name]].copy()

    def object_quat(self, name: str) -> np.ndarray:
        return self.data.xquat[self.object_body[name]].copy()

    def touch(self, link: str) -> float:
        return float(self.data.sensordata[self.touch_adr[link]])

    def hand_contacts(self, hand: str, obj: str) -> set[str]:
        """The hand links touching ``obj`` now (the wrist's last link carries the palm)."""
        m = self.model
        links = {m.body(int(m.geom_bodyid[g])).name for g in contact_partners(self.data, self.object_geom[obj])}
        return {n for n in links if n.startswith(f"{hand}_hand_") or n == f"{hand}_wrist_yaw_link"}

    def torque_command(self) -> np.ndarray:
        """The torque each actuated joint is commanded now (N m, Pinocchio's joint order)."""
        return self.data.ctrl[self.jmap.mj_actuator] * self.effort

    def pelvis_height_m(self) -> float:
        return float(self.data.qpos[self.jmap.base_qadr + 2])

    def imu(self) -> tuple[np.ndarray, np.ndarray]:
        """The pelvis IMU: angular velocity (pelvis frame, rad/s) and gravity's direction in the pelvis frame."""
        a, dadr = self.jmap.base_qadr, self.jmap.base_dadr
        gravity = np.zeros(3)
        q = self.data.qpos[a + 3:a + 7]
        mujoco.mju_rotVecQuat(gravity, np.array([0.0, 0.0, -1.0]), np.array([q[0], -q[1], -q[2], -q[3]]))
        return self.data.qvel[dadr + 3:dadr + 6].copy(), gravity

    def foot_forces(self) -> np.ndarray:
        """The floor's normal force on each foot (left, right), N, summed over its contacts."""
        m, d = self.model, self.data
        out = np.zeros(2)
        force = np.zeros(6)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom[0], c.geom[1]
            if self._floor_geom not in (g1, g2):
                continue
            body = m.geom_bodyid[g2 if g1 == self._floor_geom else g1]
            if body in self._foot_body:
                mujoco.mj_contactForce(m, d, i, force)
                out[self._foot_body.index(body)] += force[0]
        return out

    def fallen(self) -> str | None:
        """Why the robot counts as fallen, or None."""
        if self.pelvis_height_m() < FALL_PELVIS_HEIGHT_M:
            return f"the pelvis is {self.pelvis_height_m():.2f} m above the floor"
        d = self.data
        if d.ncon:
            floor, falls = self._floor_geom, self._falls_on_floor
            for g1, g2 in d.contact.geom[:d.ncon].tolist():
                other = g2 if g1 == floor else g1 if g2 == floor else None
                if other is not None and falls[other]:
                    return f"{self.model.body(self.model.geom_bodyid[other]).name} touches the floor"
        return None

    def snapshot(self) -> FloatingSnapshot:
        d = self.data
        ref = self.balance.reference
        return FloatingSnapshot(float(d.time), physics_state(self.model, d), self.mode, self.walker.state(),
                                _copy_reference(ref), self.balance.finger_ref.copy(), self.balance.grip_limit.copy(),
                                sleep_state(d), dict(self.held))

    def restore(self, snap: FloatingSnapshot) -> None:
        restore_physics(self.model, self.data, snap.state, snap.sleep)
        self.mode = snap.mode
        self.walker.set_state(snap.walking)
        self.balance.reference = _copy_reference(snap.reference)
        self.balance.finger_ref = snap.finger_ref.copy()
        self.balance.grip_limit[:] = snap.grip_limit
        self.held.clear()
        self.held.update(snap.held)
        self._observers.rewind(self.time_s)     # time went back: the telemetry fires again from here

    # --- stepping ------------------------------------------------------------------------------------------------

    def add_observer(self, period_s: float, fn) -> None:
        """Call ``fn(self)`` every ``period_s`` of simulated time while the body steps (as Simulation's)."""
        self._observers.add(period_s, fn, self.time_s)

    def request_stop(self) -> None:
        """The e-stop (thread-safe): a walk commands zero velocity from the next control step and ends standing;
        a standing motion raises :class:`~.sim.MotionStopped` at its next step, the QP holding the robot where it
        is. It stays requested until :meth:`clear_stop`."""
        self._stop = True

    def request_stop_at(self, sim_time_s: float | None) -> None:
        """An e-stop due at this simulation time (exact, for tests and replays); None disarms it."""
        self._stop_at_s = None if sim_time_s is None else float(sim_time_s)

    @property
    def stop_at_s(self) -> float | None:
        return self._stop_at_s

    @property
    def stop_requested(self) -> bool:
        return self._stop

    def clear_stop(self) -> None:
        self._stop = False

    def step(self, n: int = 1, push_n: np.ndarray | None = None) -> None:
        """``n`` physics steps under the controller in charge; raises :class:`Fell` (after restoring the last
        standing snapshot) if the robot falls."""
        m, d = self.model, self.data
        act = self.jmap.mj_actuator
        for _ in range(n):
            if self._stop_at_s is not None and d.time >= self._stop_at_s - 1e-9:
                self._stop, self._stop_at_s = True, None
            if self._stop and self.mode == "standing" and self._halt_on_stop:
                self.halted_at_s = float(d.time)
                raise MotionStopped()
            if self.mode == "standing":
                duty = self.balance.step(d.qpos, d.qvel) / self.effort
                d.ctrl[act] = np.minimum(np.maximum(duty, -1.0, out=duty), 1.0, out=duty)   # np.clip's result
            else:
                tau = self.walker.step(d.qpos, d.qvel, self._arm_gravity())
                d.ctrl[self._walker_act] = tau / self._walker_effort
                self._finger_torques()
            if push_n is not None:
                d.xfrc_applied[self.pelvis, :3] = push_n
            mujoco.mj_step(m, d)
            if push_n is not None:
                d.xfrc_applied[self.pelvis, :3] = 0.0
            why = self.fallen()
            if why is not None:
                self.restore(self._last_standing)
                raise Fell(why)
            if d.time >= self._observers.next_s:
                self._observers.run(self, d.time)

    def _arm_gravity(self) -> dict[str, np.ndarray] | None:
        """Gravity's torques at each arm's joints now, from Pinocchio's model of the robot (what the hand holds is
        not in it: the hold's stiffness takes that); None while no hand holds anything."""
        if not any(self.held.values()):
            return None
        q = self.jmap.mj_to_pin_q(self.data.qpos, self._q_pin)
        g = pin.computeGeneralizedGravity(self.pmodel, self._gravity_data, q)
        return {h: g[self.balance.arm_idx[h]] for h in HANDS}

    def _finger_torques(self) -> None:
        """While walking the fingers keep the grip's force control: the standing QP's law, without the bias forces
        (no dynamics are computed while walking)."""
        d = self.data
        q_adr, v_adr, act, effort = self._finger_adr
        d.ctrl[act] = self.balance.finger_torques(d.qpos[q_adr], d.qvel[v_adr]) / effort

    @contextmanager
    def through_stop(self) -> Iterator[None]:
        """Standing steps inside run through a pending e-stop instead of raising :class:`~.sim.MotionStopped` (a
        stopped walk comes to stand, the robot holds still, a scene is arranged)."""
        before, self._halt_on_stop = self._halt_on_stop, False
        try:
            yield
        finally:
            self._halt_on_stop = before

    def settle(self, duration_s: float, monitor: bool = True) -> None:
        """Step ``duration_s``; ``monitor=False`` (a scene being arranged) steps through a pending e-stop."""
        with self.through_stop() if not monitor else nullcontext():
            self.step(int(round(duration_s / self.model.opt.timestep)))

    def mark_standing(self) -> None:
        """Keep the current state as the one a fall restores."""
        self._last_standing = self.snapshot()

    mark_good = mark_standing     # the name the kitchen's scene arranging uses (``Simulation.mark_good``)

    # --- motions -------------------------------------------------------------------------------------------------

    def _ramp(self, duration_s: float):
        """A smooth 0 → 1 (smoothstep) over ``duration_s``, one value per physics step: the caller sets its
        reference from the value, then steps."""
        n = int(duration_s / self.model.opt.timestep)
        for k in range(1, n + 1):
            s = k / n
            yield s * s * (3 - 2 * s)

    def stand(self, rise_s: float = 0.0) -> None:
        """Hand over to the standing QP where the robot is now; with ``rise_s``, rise from there to the standing
        stance (legs and waist, CoM height) over that time."""
        self.mode = "standing"
        bal = self.balance
        bal.hold_here(self.data.qpos, self.data.qvel)
        if rise_s <= 0.0:
            return
        ref = bal.reference
        legs0, z0 = ref.q_joints[:_LEGS_AND_WAIST].copy(), float(ref.com[2])
        for s in self._ramp(rise_s):
            ref.q_joints[:_LEGS_AND_WAIST] = legs0 + s * (self._stance_legs - legs0)
            ref.com[2] = z0 + s * (self._stance_com_z - z0)
            self.step()

    def hold_still(self, settle_s: float = 0.0) -> None:
        """Stand where the robot is now (the fingers keep their targets), through a pending e-stop."""
        with self.through_stop():
            self.stand()
            if settle_s > 0.0:
                self.settle(settle_s)

    def move_arm(self, hand: str, q_arm: np.ndarray, duration_s: float = 1.5) -> None:
        """Move one arm to joint angles (``ARM_JOINTS`` order) along a smooth joint path while standing, by the
        QP's posture task (no hand task)."""
        bal = self.balance
        bal.set_hand(hand, None)
        idx = bal.arm_idx[hand] - 6
        q0 = bal.reference.q_joints[idx].copy()
        for s in self._ramp(duration_s):
            bal.reference.q_joints[idx] = q0 + s * (q_arm - q0)
            self.step()
        self.settle(0.3)

    def solve_arm(self, hand: str, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """The arm's joint angles that put the palm at a world pose, the rest of the body where it is now; raises
        ValueError when no solution is within the IK's tolerance."""
        q = self.balance.q.copy()
        result = self.ik[hand].solve(q, pin.SE3(rotation, np.asarray(position, dtype=float)))
        if not result.converged:
            raise ValueError(f"no {hand} arm configuration reaches {np.round(position, 3).tolist()} "
                             f"({100 * result.position_error_m:.1f} cm off)")
        return result.q[self.ik[hand].q_idx].copy()

    def reach(self, hand: str, position: np.ndarray, rotation: np.ndarray | None = None,
              duration_s: float = 1.5, until: Callable[[], bool] | None = None) -> float:
        """Move a palm to a world pose while standing, along a straight line and turning at an even rate (smooth in
        time); returns the final position error. ``until`` guards the move: asked every GUARD_STEPS steps, once it
        is true the palm stops where it is (a set-down that has touched the surface)."""
        bal = self.balance
        start = bal.data.oMf[bal.palm_ids[hand]]
        p0, R0 = start.translation.copy(), start.rotation.copy()
        turn = pin.log3(R0.T @ (R0 if rotation is None else rotation))     # the rotation to make, in the palm frame
        for k, s in enumerate(self._ramp(duration_s)):
            bal.set_hand(hand, HandTask(p0 + s * (np.asarray(position) - p0), R0 @ pin.exp3(s * turn)))
            self.step()
            if until is not None and k % GUARD_STEPS == 0 and until():
                here = bal.data.oMf[bal.palm_ids[hand]]
                # set_hand keeps the hand task's integral: it carries the load the model does not know
                bal.set_hand(hand, HandTask(here.translation.copy(), here.rotation.copy()))
                break
        self.settle(0.3)
        return float(np.linalg.norm(bal.data.oMf[bal.palm_ids[hand]].translation - position))


def _copy_reference(ref):
    if ref is None:
        return None
    from dataclasses import replace

    return replace(ref, com=ref.com.copy(), q_joints=ref.q_joints.copy(), hands=dict(ref.hands),
                   hand_integral={h: i.copy() for h, i in ref.hand_integral.items()})

