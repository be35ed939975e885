"""The simulation: MuJoCo model and data, the whole-body controller, and the control loop with its safety monitors.

One control step = controller → ``mj_step`` (2 ms) → monitors. The monitors turn what MuJoCo reports into named
exceptions that unwind the running skill: a stop request, an unsafe contact, sustained torque saturation, or a
diverging physics (NaN, MuJoCo's instability warnings), after which the last good snapshot is restored. The contact
rules are :mod:`~ctm_mcp.robot.contact_monitor`'s (a base of :class:`Simulation`).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import logging  # noqa: E402
import math  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from functools import cache  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

from .catalog import LOCATIONS  # noqa: E402
from .contact_monitor import (  # noqa: E402  (the monitor's names, as robot.sim has always given them)
    _FURNITURE,
    _OBJECT,
    _OTHER,
    _ROBOT,
    ContactMonitor,
    ContactPolicy,
    ObjectDropped,
    UnsafeContact,
    contact_partners,
)
from .control.controller import ControllerState, WholeBodyController  # noqa: E402
from .control.ik import ArmIK  # noqa: E402
from .exceptions import SimulationDivergedError  # noqa: E402
from .model import (  # noqa: E402
    ARM_JOINTS,
    BASE_JOINTS,
    FINGER_JOINTS,
    HANDS,
    PALM_BODY,
    REST_ARM_RAD,
    STANDING_POSTURE_RAD,
    TOUCH_LINKS,
    apply_armature,
    build_joint_map,
    build_pinocchio,
)
from .observers import Observers  # noqa: E402
from .physics_state import physics_state, restore_physics, sleep_state  # noqa: E402
from .planner import FloorMap  # noqa: E402
from .scene import Scene  # noqa: E402

CONTACT_CHECK_EVERY = 5          # control steps between contact scans (100 Hz)

_log = logging.getLogger("ctm_mcp.robot")
# MuJoCo's own warnings (instability, NaN) go to the logging system rather than to stderr and a MUJOCO_LOG.TXT
# in the working directory; the monitors below act on them.
mujoco.set_mju_user_warning(lambda message: _log.warning("MuJoCo: %s", message.strip()))
TORQUE_SATURATION_S = 0.06       # sustained arm torque saturation that counts as exceeding the limit


class MotionStopped(Exception):
    """A stop was requested while a motion ran."""


class TorqueLimitExceeded(Exception):
    """An arm needed more torque than its motors are rated for, for longer than a transient."""


@dataclass
class Snapshot:
    """Everything needed to put the simulation back exactly where it was."""

    physics: np.ndarray
    controller: ControllerState
    held: dict[str, str | None]
    time_s: float
    step_count: int
    sleep: tuple[tuple[np.ndarray, ...], tuple[int, ...]]    # physics_state.sleep_state's


@cache
def _floor_maps() -> tuple[FloorMap, FloorMap]:
    # The planning map keeps the whole robot clear; the close-work map only keeps the legs out of the furniture.
    return FloorMap(), FloorMap(robot_radius_m=0.12, resolution_m=0.02)


class Simulation(ContactMonitor):
    """A scene compiled with the G1, stepped under the whole-body controller."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.model = scene.build()
        self.data = mujoco.MjData(self.model)
        self.pmodel = build_pinocchio()
        self.jmap = build_joint_map(self.model, self.pmodel)
        apply_armature(self.pmodel, self.model, self.jmap)
        self.controller = WholeBodyController(self.model, self.pmodel, self.jmap)
        self.ik = {h: ArmIK(self.pmodel, PALM_BODY[h], self.controller.arm_idx[h], self.controller.arm_idx[h])
                   for h in HANDS}
        self.floor, self.close_floor = _floor_maps()
        self.held: dict[str, str | None] = {h: None for h in HANDS}
        self.contact_policy = ContactPolicy()
        self._stop = threading.Event()
        self._stop_at_s: float | None = None    # a stop due at this sim time (see request_stop_at)
        #: The sim time at which a monitor last halted a motion (a stop request, unsafe contact, a dropped object,
        #: the torque limit, divergence); ``run_skill`` clears it before each skill and reports it.
        self.halted_at_s: float | None = None
        self._observers = Observers()
        self._saturated_steps = 0
        self._step_count = 0
        self._last_good: Snapshot | None = None
        self._contact_baseline: dict[tuple[int, int], float] = {}
        self._timestep = float(self.model.opt.timestep)
        self._warning_count = self.data.warning.number        # a view into the data, for the divergence monitor
        self._unstable_warnings = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
                                                    mujoco.mjtWarning.mjWARN_BADQPOS)]
        self._zeros_nq, self._zeros_nv = np.zeros(self.model.nq), np.zeros(self.model.nv)
        self._verdict_key: tuple | None = None
        self._verdict: np.ndarray | None = None
        self._index_model()
        self._place_robot_at_start()

    # --- set-up --------------------------------------------------------------------------------------------------

    def _index_model(self) -> None:
        m = self.model
        self.object_names = list(self.scene.objects)
        self.object_body = {n: m.body(n).id for n in self.object_names}
        self.pelvis_body = int(m.body("pelvis").id)
        self.object_geom = {n: m.geom(n).id for n in self.object_names}
        self.object_qadr = {n: m.joint(n).qposadr[0] for n in self.object_names}
        self.object_dadr = {n: m.joint(n).dofadr[0] for n in self.object_names}
        geom_class = np.zeros(m.ngeom, dtype=int)
        geom_owner = np.full(m.ngeom, -1, dtype=int)      # object index, or hand index for hand geoms
        robot_bodies = {m.body(b).id for b in range(m.nbody) if m.body_rootid[b] == m.body("pelvis").rootid}
        hand_of_body = {}
        for i, h in enumerate(HANDS):
            for b in range(m.nbody):
                # The wrist's last link carries the palm: an object in the hand may rest against it too.
                if m.body(b).name.startswith(f"{h}_hand_") or m.body(b).name == f"{h}_wrist_yaw_link":
                    hand_of_body[b] = i
        for g in range(m.ngeom):
            body = m.geom_bodyid[g]
            if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
                continue
            if body in robot_bodies:
                geom_class[g] = _ROBOT
                geom_owner[g] = hand_of_body.get(body, -1)
            elif m.body_weldid[body] == 0:
                # Static: a world geom, or one in a body welded to the world (a static geom in a body of its own
                # is pruned by MuJoCo's broadphase instead of walked in the world body's tree for every link).
                name = m.geom(g).name
                geom_class[g] = _OTHER if name == "floor" else _FURNITURE
            else:
                geom_class[g] = _OBJECT
                geom_owner[g] = self.object_names.index(m.body(body).name)
        self._geom_class = geom_class
        self._geom_owner = geom_owner
        self.location_of_geom = {g: m.geom(g).name.split("/")[0].replace("_", " ")
                                 for g in range(m.ngeom) if geom_class[g] == _FURNITURE}
        self._is_furniture = geom_class == _FURNITURE
        # Each geom's location name, as an index into _location_names (-1: not furniture), for the contact verdicts.
        self._location_names = sorted(set(self.location_of_geom.values()))
        self._geom_location = np.full(m.ngeom, -1, dtype=int)
        for g, loc in self.location_of_geom.items():
            self._geom_location[g] = self._location_names.index(loc)
        self.touch_adr = {}
        for h in HANDS:
            for link in TOUCH_LINKS[h]:
                sensor = m.sensor(f"{link}_touch")
                self.touch_adr[link] = sensor.adr[0]

    def _place_robot_at_start(self) -> None:
        from .kitchen import (
            standoff_pose,  # local: kitchen imports model, which this module also imports
        )

        d, m = self.data, self.model
        pose = standoff_pose(LOCATIONS[self.scene.spec.robot_at])
        self.set_joint("base_x", pose.x_m)
        self.set_joint("base_y", pose.y_m)
        self.set_joint("base_yaw", pose.yaw_rad)
        for name, value in {**STANDING_POSTURE_RAD, **REST_ARM_RAD["left"], **REST_ARM_RAD["right"]}.items():
            self.set_joint(name, value)
        mujoco.mj_forward(m, d)
        self.controller.hold(d.qpos)
        self.controller.dyn.update(d.qpos, d.qvel)
        self._last_good = self.snapshot()

    def set_joint(self, name: str, value: float) -> None:
        self.data.qpos[self.model.joint(name).qposadr[0]] = value

    # --- state ---------------------------------------------------------------------------------------------------

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def base_pose(self) -> np.ndarray:
        q = self.data.qpos
        return np.array([q[self.jmap.mj_q[i]] for i in range(3)])

    def joint_positions(self, names: tuple[str, ...]) -> np.ndarray:
        return np.array([self.data.qpos[self.model.joint(n).qposadr[0]] for n in names])

    def object_position(self, name: str) -> np.ndarray:
        return self.data.xpos[self.object_body[name]].copy()

    def object_quat(self, name: str) -> np.ndarray:
        return self.data.xquat[self.object_body[name]].copy()

    def object_speed(self, name: str) -> float:
        a = self.object_dadr[name]
        return float(np.linalg.norm(self.data.qvel[a:a + 3]))

    def palm_pose(self, hand: str) -> pin.SE3:
        b = self.model.body(PALM_BODY[hand]).id
        return pin.SE3(self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy())

    def touch(self, link: str) -> float:
        return float(self.data.sensordata[self.touch_adr[link]])

    def _contacts_of(self, geom: int) -> np.ndarray:
        return contact_partners(self.data, geom)

    def hand_contacts(self, hand: str, obj: str) -> set[str]:
        """The hand links touching ``obj`` now."""
        m = self.model
        if self.data.ncon == 0:
            return set()
        others = self._contacts_of(self.object_geom[obj])
        mine = others[(self._geom_class[others] == _ROBOT) & (self._geom_owner[others] == HANDS.index(hand))]
        return {m.body(int(m.geom_bodyid[g])).name for g in mine}

    def object_touches_location(self, obj: str) -> str | None:
        """The location whose furniture ``obj`` rests against, if any."""
        if self.data.ncon == 0:
            return None
        others = self._contacts_of(self.object_geom[obj])
        furniture = others[self._is_furniture[others]]
        return self.location_of_geom[int(furniture[0])] if len(furniture) else None

    # --- stepping ------------------------------------------------------------------------------------------------

    def add_observer(self, period_s: float, fn: Callable[["Simulation"], None]) -> None:
        self._observers.add(period_s, fn, self.time_s)

    def request_stop(self) -> None:
        """Thread-safe: the running motion raises :class:`MotionStopped` at its next control step."""
        self._stop.set()

    def request_stop_at(self, sim_time_s: float | None) -> None:
        """Request a stop at a sim time: the first monitored control step that starts at or after ``sim_time_s``
        (within half a step) makes it a :meth:`request_stop`, noticed there as one from another thread would be.
        A re-run of a log uses it to halt a motion at the step the original noticed its stop (``halted_at_s``).
        The trigger fires once; :meth:`clear_stop` leaves it armed (a job clears the flag when it starts); None
        disarms it."""
        self._stop_at_s = None if sim_time_s is None else float(sim_time_s)

    @property
    def stop_at_s(self) -> float | None:
        """The sim time of a stop trigger that has not fired yet."""
        return self._stop_at_s

    def clear_stop(self) -> None:
        self._stop.clear()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def step(self, n: int = 1, monitor: bool = True) -> None:
        """Advance ``n`` control steps; with ``monitor`` the safety monitors may raise."""
        m, d, c = self.model, self.data, self.controller
        timings = c.timings
        stop, observers = self._stop, self._observers
        step_fn, clock = mujoco.mj_step, time.perf_counter
        for _ in range(n):
            if monitor:
                if self._stop_at_s is not None and d.time >= self._stop_at_s - 0.5 * self._timestep:
                    self._stop_at_s = None
                    stop.set()
                if stop.is_set():
                    self.halted_at_s = float(d.time)
                    raise MotionStopped()
            t = d.time
            c.step(t, d)
            w0 = clock()
            step_fn(m, d)
            timings.mujoco_s += clock() - w0
            timings.contacts += d.ncon
            self._step_count += 1
            periodic = self._step_count % CONTACT_CHECK_EVERY == 0
            # MuJoCo answers a bad qpos/qvel/qacc by resetting the data, which sends time back to zero.
            if d.time <= t or (periodic and self._unstable()):
                self.halted_at_s = float(max(d.time, t))
                self._diverged()
            # One comparison a step while no observer is due (they fire at tens of Hz, the loop runs at 500).
            if d.time >= observers.next_s:
                observers.run(self, d.time)
            if not monitor:
                continue
            try:
                if periodic and d.ncon:
                    self._check_contacts()
                # The torque monitor (_check_torque), inline: it runs every step.
                if c.arm_saturated:
                    self._saturated_steps += 1
                    if self._saturated_steps * self._timestep > TORQUE_SATURATION_S:
                        self._saturated_steps = 0
                        raise TorqueLimitExceeded()
                else:
                    self._saturated_steps = 0
            except (UnsafeContact, ObjectDropped, TorqueLimitExceeded):
                self.halted_at_s = float(d.time)
                raise

    def settle(self, duration_s: float, monitor: bool = True) -> None:
        self.step(max(1, int(round(duration_s / self.model.opt.timestep))), monitor=monitor)

    def _unstable(self) -> bool:
        """NaN in the state, or MuJoCo's own instability warning (it resets the data when qacc goes bad)."""
        d = self.data
        count = self._warning_count
        if any(count[k] > 0 for k in self._unstable_warnings):
            return True
        # A dot product with zeros is NaN exactly when an entry is NaN or infinite (0·inf = NaN, and no product
        # can overflow): the test of np.isfinite(x).all() in one BLAS call instead of two NumPy reductions.
        return not (math.isfinite(np.dot(d.qacc, self._zeros_nv)) and math.isfinite(np.dot(d.qpos, self._zeros_nq)))

    def _check_torque(self) -> None:
        self._saturated_steps = self._saturated_steps + 1 if self.controller.arm_saturated else 0
        if self._saturated_steps * self.model.opt.timestep > TORQUE_SATURATION_S:
            self._saturated_steps = 0
            raise TorqueLimitExceeded()

    def _diverged(self) -> None:
        good = self._last_good
        if good is not None:
            self.restore(good)
        raise SimulationDivergedError(
            "the physics diverged (NaN or MuJoCo instability warning); the simulation was restored to the state "
            f"at t = {good.time_s if good else 0.0:.3f} s"
        )

    # --- snapshots -----------------------------------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        return Snapshot(physics_state(self.model, self.data), self.controller.state(), dict(self.held), self.time_s,
                        self._step_count, sleep_state(self.data))

    def restore(self, snap: Snapshot) -> None:
        restore_physics(self.model, self.data, snap.physics, snap.sleep)
        self.controller.set_state(snap.controller)
        self.controller.dyn.update(self.data.qpos, self.data.qvel)
        self.held = dict(snap.held)
        self._step_count = snap.step_count
        self._saturated_steps = 0
        self._observers.rewind(self.time_s)

    def mark_good(self) -> None:
        """Remember the current state as the one to go back to if the physics diverges."""
        self._last_good = self.snapshot()

    # --- convenience for skills ----------------------------------------------------------------------------------

    def arm_q(self, hand: str) -> np.ndarray:
        return self.joint_positions(ARM_JOINTS[hand])

    def finger_q(self, hand: str) -> np.ndarray:
        return self.joint_positions(FINGER_JOINTS[hand])

    def pin_q(self) -> np.ndarray:
        q = np.zeros(self.pmodel.nq)
        return self.jmap.mj_to_pin_q(self.data.qpos, q)

    def rest_arm(self, hand: str) -> np.ndarray:
        rest = REST_ARM_RAD[hand]
        return np.array([rest.get(n, 0.0) for n in ARM_JOINTS[hand]])

    def base_joint_indices(self) -> np.ndarray:
        return self.jmap.index(BASE_JOINTS)
