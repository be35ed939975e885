"""The floating G1: a free joint at the pelvis, standing and walking on its own feet in the kitchen.

Two controllers share the body, and one of them is in charge at each 2 ms step:

* **standing** (:class:`~.control.balance.StandingBalance`): the whole-body QP with both soles in contact, which
  keeps the CoM over the soles while the hand tasks reach;
* **walking** (:class:`~.control.locomotion.WalkingPolicy`): the pretrained velocity-tracking policy, fed velocity
  commands by a path follower along the same A* path the planar body drives; an arm that holds something is held at
  its carry posture, a free arm swings as the policy's.

A walk ends by commanding zero velocity until both feet are flat and still, then standing hands over to the QP. An
e-stop does the same at once: the command is zero from the next control step. A fall (the pelvis below
``FALL_PELVIS_HEIGHT_M``, or a robot link other than a sole on the floor) ends any motion as ``fell``; the robot
is then restored to the last standing snapshot.

Grasp, carry and place are :mod:`.humanoid_manipulation`; the motion tools reach this body through their
``run_floating``. The server's tools still run on the planar body (see the README's floating-base section).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
import pinocchio as pin

from .catalog import LOCATIONS
from .control.balance import HandTask, StandingBalance
from .control.ik import ArmIK
from .control.locomotion import WalkingPolicy, WalkingState
from .kitchen import Pose2D, standoff_pose
from .motion import wrap_angle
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
from .planner import FloorMap
from .scene import Scene
from .sim import MotionStopped

FALL_PELVIS_HEIGHT_M = 0.55
GOAL_TOLERANCE_M = 0.06          # the walk stops here ...
GOAL_YAW_TOLERANCE_RAD = 0.08
FINAL_TOLERANCE_M = 0.15         # ... and counts as arrived once standing within this (the gait's last steps
FINAL_YAW_TOLERANCE_RAD = 0.2    # after the stop carry the pelvis 5-10 cm on)
APPROACH_SPEED_M_S = 0.3         # within 0.5 m of the goal
BACKWARD_SPEED_M_S = 0.12        # stepping back (faster, with a load held forward, it sat down)
SETTLE_SPEED_M_S = 0.02          # a walk hands over to standing once the pelvis moves slower than this
WALK_TIMEOUT_S = 60.0
_LEGS_AND_WAIST = 15             # the first actuated joints in Pinocchio's order: both legs, then the waist


class Fell(Exception):
    """The robot fell: the pelvis dropped below the fall height or a link other than a sole touched the floor."""


_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass
class FloatingSnapshot:
    time_s: float
    state: np.ndarray            # MuJoCo's integration state (qpos, qvel, act, warm start, ctrl, applied forces)
    mode: str
    walking: WalkingState
    reference: object
    finger_ref: np.ndarray


@dataclass
class WalkResult:
    reached: bool
    stopped: bool
    fell: bool
    distance_m: float
    duration_s: float
    final_error_m: float
    final_yaw_error_rad: float
    min_com_margin_m: float
    fall: str | None = None        # why it fell, if it did


class FloatingRobot:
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
        self._observers: list[list] = []     # [period_s, next_time_s, fn], as Simulation's
        self._next_observer_s = float("inf")
        self.halted_at_s: float | None = None       # when a stop halted the last standing motion
        self._halt_on_stop = True                   # False while a stopped walk comes to stand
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
        self._robot_geom = np.array([m.body_rootid[m.geom_bodyid[g]] == root for g in range(m.ngeom)])
        feet = {m.body(name).id for name in FOOT_BODIES}
        self._sole_geom = np.array([m.geom_bodyid[g] in feet for g in range(m.ngeom)])
        self._floor_geom = int(m.geom("floor").id)
        self._foot_body = [m.body(name).id for name in FOOT_BODIES]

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
        w, x, y, z = self.data.qpos[a + 3:a + 7]
        return np.array([self.data.qpos[a], self.data.qpos[a + 1], math.atan2(2 * (w * z + x * y),
                                                                               1 - 2 * (y * y + z * z))])

    def object_position(self, name: str) -> np.ndarray:
        return self.data.xpos[self.object_body[name]].copy()

    def object_quat(self, name: str) -> np.ndarray:
        return self.data.xquat[self.object_body[name]].copy()

    def touch(self, link: str) -> float:
        return float(self.data.sensordata[self.touch_adr[link]])

    def hand_contacts(self, hand: str, obj: str) -> set[str]:
        """The hand links touching ``obj`` now."""
        m, d = self.model, self.data
        body = m.body(obj).id
        links = set()
        for i in range(d.ncon):
            b1, b2 = (int(m.geom_bodyid[g]) for g in d.contact.geom[i])
            other = b2 if b1 == body else b1 if b2 == body else None
            if other is not None:
                name = m.body(other).name
                if name.startswith(f"{hand}_hand_") or name == f"{hand}_wrist_yaw_link":
                    links.add(name)
        return links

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
        if d.ncon == 0:
            return None
        pairs = d.contact.geom[:d.ncon]          # one array read for every contact, not a loop over them
        first = pairs[:, 0] == self._floor_geom
        on_floor = first | (pairs[:, 1] == self._floor_geom)
        if not on_floor.any():
            return None
        other = np.where(first, pairs[:, 1], pairs[:, 0])[on_floor]
        bad = other[self._robot_geom[other] & ~self._sole_geom[other]]
        if len(bad):
            return f"{self.model.body(self.model.geom_bodyid[int(bad[0])]).name} touches the floor"
        return None

    def snapshot(self) -> FloatingSnapshot:
        d = self.data
        ref = self.balance.reference
        state = np.zeros(mujoco.mj_stateSize(self.model, _STATE))
        mujoco.mj_getState(self.model, d, state, _STATE)
        return FloatingSnapshot(float(d.time), state, self.mode,
                                self.walker.state(), _copy_reference(ref), self.balance.finger_ref.copy())

    def restore(self, snap: FloatingSnapshot) -> None:
        d = self.data
        mujoco.mj_setState(self.model, d, snap.state, _STATE)
        mujoco.mj_forward(self.model, d)
        self.mode = snap.mode
        self.walker.set_state(snap.walking)
        self.balance.reference = _copy_reference(snap.reference)
        self.balance.finger_ref = snap.finger_ref.copy()

    # --- stepping ------------------------------------------------------------------------------------------------

    def add_observer(self, period_s: float, fn) -> None:
        """Call ``fn(self)`` every ``period_s`` of simulated time while the body steps (as Simulation's)."""
        self._observers.append([period_s, self.time_s, fn])
        self._next_observer_s = min(self._next_observer_s, self.time_s)

    def _run_observers(self) -> None:
        t = self.data.time
        for obs in self._observers:
            if t >= obs[1]:
                obs[1] += obs[0]
                if obs[1] < t:
                    obs[1] = t + obs[0]
                obs[2](self)
        self._next_observer_s = min((obs[1] for obs in self._observers), default=float("inf"))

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
                tau = self.balance.step(d.qpos, d.qvel)
                d.ctrl[act] = np.clip(tau / self.effort, -1.0, 1.0)
            else:
                tau = self.walker.step(d.qpos, d.qvel, self._arm_gravity())
                d.ctrl[act[self.walker.joint_idx]] = tau / self.effort[self.walker.joint_idx]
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
            if d.time >= self._next_observer_s:
                self._run_observers()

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
        bal, d = self.balance, self.data
        fi = bal.finger_idx - 6
        tau = bal.finger_torques(d.qpos[self.jmap.mj_q[fi]], d.qvel[self.jmap.mj_v[fi]])
        d.ctrl[self.jmap.mj_actuator[fi]] = tau / self.effort[fi]

    def settle(self, duration_s: float, monitor: bool = True) -> None:
        """Step ``duration_s``; ``monitor=False`` (a scene being arranged) steps through a pending e-stop."""
        if monitor:
            self.step(int(round(duration_s / self.model.opt.timestep)))
            return
        self._halt_on_stop = False
        try:
            self.step(int(round(duration_s / self.model.opt.timestep)))
        finally:
            self._halt_on_stop = True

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
        self._halt_on_stop = False
        try:
            self.stand()
            if settle_s > 0.0:
                self.settle(settle_s)
        finally:
            self._halt_on_stop = True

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
              duration_s: float = 1.5) -> float:
        """Move a palm to a world pose while standing, along a straight line and turning at an even rate (smooth in
        time); returns the final position error."""
        bal = self.balance
        start = bal.data.oMf[bal.palm_ids[hand]]
        p0, R0 = start.translation.copy(), start.rotation.copy()
        turn = pin.log3(R0.T @ (R0 if rotation is None else rotation))     # the rotation to make, in the palm frame
        for s in self._ramp(duration_s):
            bal.set_hand(hand, HandTask(p0 + s * (np.asarray(position) - p0), R0 @ pin.exp3(s * turn)))
            self.step()
        self.settle(0.3)
        return float(np.linalg.norm(bal.data.oMf[bal.palm_ids[hand]].translation - position))

    def walk_to(self, goal: Pose2D, max_s: float = WALK_TIMEOUT_S, direct: bool = False,
                tolerance_m: float = FINAL_TOLERANCE_M, attempts: int = 2) -> WalkResult:
        """Walk along an A* path to ``goal`` (pelvis x, y, yaw), then stand; arrived within ``tolerance_m`` after at
        most ``attempts`` walks (the first, then corrections). The e-stop ends it early. ``direct`` walks straight
        there (a step toward or back from a surface, closer than the planner's clearance)."""
        self.stopped_at_s = None
        start = self.base_pose()
        goal_xy = np.array([goal.x_m, goal.y_m])
        if direct:
            waypoints = [goal_xy]
        else:
            # Standing closer to furniture than the planner's clearance (after working at a surface): first step
            # straight out to the nearest free floor, as the planar body's navigate does.
            here = start[:2]
            escape = [] if self.floor.is_free(here) else [self.floor.nearest_free(here)]
            if escape and escape[0] is None:
                raise ValueError("the robot is boxed in and cannot step away")
            path = self.floor.plan(escape[0] if escape else here, goal_xy)
            if path is None:
                raise ValueError(f"no collision-free path to ({goal.x_m:.2f}, {goal.y_m:.2f})")
            waypoints = [np.asarray(p) for p in escape + list(path[1:])] or [goal_xy]
        self.mark_standing()
        self.mode = "walking"
        w = self.walker
        w.reset()
        # An arm that holds something keeps its carry posture; the policy swings a free arm, as it was trained to
        # (held still, both arms cost the gait its heading: 0.2 rad of yaw drift in 2 s against 0.04).
        for h in HANDS:
            idx = self.balance.arm_idx[h]
            w.hold_arms(h, self.data.qpos[self.jmap.mj_q[idx - 6]] if self.held[h] else None)
        t0 = self.time_s
        self._walked_m, self._last_xy = 0.0, start[:2].copy()
        self._min_margin = float("inf")
        reached = fell = stopped = False
        why = None
        try:
            # The stop after a walk drifts 5-10 cm; short corrections may follow it.
            for _ in range(attempts):
                self.mode = "walking"
                stopped = self._follow(waypoints, goal, t0 + max_s)
                self._stand_still(stopped)
                pose = self.base_pose()
                reached = (float(np.linalg.norm(pose[:2] - goal_xy)) < tolerance_m
                           and abs(wrap_angle(goal.yaw_rad - pose[2])) < FINAL_YAW_TOLERANCE_RAD)
                if reached or stopped or self.time_s - t0 >= max_s:
                    break
                waypoints = [goal_xy]
        except Fell as exc:
            fell, stopped, why = True, self._stop, str(exc)
        pose = self.base_pose()
        return WalkResult(reached, stopped, fell, self._walked_m, self.time_s - t0,
                          float(np.linalg.norm(pose[:2] - goal_xy)), abs(wrap_angle(goal.yaw_rad - pose[2])),
                          self._min_margin, why)

    def _follow(self, waypoints: list[np.ndarray], goal: Pose2D, deadline_s: float) -> bool:
        """Velocity commands along the waypoints until the goal pose is within tolerance (False) or the e-stop
        (True), one command per policy step."""
        w = self.walker
        goal_xy = np.array([goal.x_m, goal.y_m])
        d0 = max(float(np.linalg.norm(goal_xy - self.base_pose()[:2])), 1e-6)
        i = 0
        while self.time_s < deadline_s:
            if self._stop_at_s is not None and self.time_s >= self._stop_at_s - 1e-9:
                self._stop, self._stop_at_s = True, None
            if self._stop:
                return True
            pose = self.base_pose()
            self._walked_m += float(np.linalg.norm(pose[:2] - self._last_xy))
            self._last_xy = pose[:2].copy()
            while i < len(waypoints) - 1 and np.linalg.norm(waypoints[i] - pose[:2]) < 0.25:
                i += 1
            to = waypoints[i] - pose[:2]
            d_goal = float(np.linalg.norm(goal_xy - pose[:2]))
            if self.walk_progress is not None:
                self.walk_progress(min(max(1.0 - d_goal / d0, 0.0), 1.0))
            yaw_err = wrap_angle(goal.yaw_rad - pose[2])
            if i == len(waypoints) - 1 and d_goal < GOAL_TOLERANCE_M:
                if abs(yaw_err) < GOAL_YAW_TOLERANCE_RAD:
                    return False
                w.set_command(0.0, 0.0, float(np.clip(1.5 * yaw_err, -0.6, 0.6)))
            else:
                c, s = math.cos(pose[2]), math.sin(pose[2])
                local = np.array([c * to[0] + s * to[1], -s * to[0] + c * to[1]])
                heading = math.atan2(local[1], local[0])
                if i == len(waypoints) - 1 and d_goal < 0.5:
                    # Close to the goal: step forward and sideways in the pelvis frame, turn toward its yaw.
                    speed = np.clip(1.2 * local, -APPROACH_SPEED_M_S, APPROACH_SPEED_M_S)
                    speed[0] = max(speed[0], -BACKWARD_SPEED_M_S)
                    speed = np.where(np.abs(speed) < 0.08, np.sign(speed) * 0.08 * (np.abs(local) > 0.02), speed)
                    w.set_command(speed[0], speed[1], 1.0 * yaw_err)
                else:
                    forward = 0.5 * max(0.0, math.cos(heading)) ** 2
                    w.set_command(max(forward, 0.1 if abs(heading) < 0.6 else 0.0), 0.0,
                                  float(np.clip(1.5 * heading, -0.8, 0.8)))
            self.step(10)
            self._min_margin = min(self._min_margin, self.com_margin_walking())
        return False

    def _stand_still(self, stopped: bool) -> None:
        """Zero command until the pelvis is still on both feet, then stand on the QP."""
        self.walker.set_command(0.0, 0.0, 0.0)
        if stopped:
            self.stopped_at_s = self.time_s
        self._halt_on_stop = False          # a stopped walk still comes to stand before anything halts
        try:
            for _ in range(300):
                self.step(10)
                if np.linalg.norm(self.data.qvel[self.jmap.base_dadr:self.jmap.base_dadr + 3]) < SETTLE_SPEED_M_S \
                        and (self.foot_forces() > 50.0).all():
                    break
            self.stand(rise_s=1.0)
            self.settle(0.2)
        finally:
            self._halt_on_stop = True
        self.mark_standing()

    def com_margin_walking(self) -> float:
        """How far the CoM's ground projection lies inside the support polygon of the feet in contact now (m)."""
        self.balance.update(self.data.qpos, self.data.qvel)
        return self.balance.support_polygon_margin(self.foot_forces() > 20.0)


def _copy_reference(ref):
    if ref is None:
        return None
    from dataclasses import replace

    return replace(ref, com=ref.com.copy(), q_joints=ref.q_joints.copy(), hands=dict(ref.hands),
                   hand_integral={h: i.copy() for h, i in ref.hand_integral.items()})

