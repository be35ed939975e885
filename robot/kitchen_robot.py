"""KitchenRobot: the one object the server talks to. Scene, simulation, skills, queries, snapshots.

Every method that takes a name or a number validates it first and raises a named exception before anything in the
simulation changes; motions return a :class:`SkillOutcome`. A motion tool's call is bound once (:meth:`bind`:
validated against the world), then sensed for the gate (:meth:`sense`) and run (:meth:`run`) as it is; queries
answer typed snapshots (:class:`~ctm_mcp.robot.state.SceneState`, :class:`~ctm_mcp.robot.state.RobotState`).
Calls are not thread-safe (MuJoCo's EGL rendering is bound to the thread that made it) except :meth:`request_stop`,
which a second thread may call while a motion runs.
"""

from __future__ import annotations

import difflib
import math
import threading
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from ctm_mcp.schemas.vocabulary import HAND_CHOICES

from .assets import find_g1_files
from .catalog import LOCATIONS
from .exceptions import InvalidArgumentError, RenderError, ResetCancelledError, RobotError, UnknownTargetError
from .kitchen import STANDOFF_M, Pose2D, standoff_pose
from .model import HANDS, TOUCH_LINKS
from .motion import Progress, location_of_base, surface_coords
from .outcome import Reason, SkillOutcome
from .scene import DEFAULT_SCENE, Scene
from .scene_spec import RESET_BUDGET_S
from .sim import Simulation, Snapshot
from .state import LocationState, ObjectState, RobotState, SceneState
from .skills import grasp as grasp_skill
from .skills import hold as hold_skill
from .skills import navigate as navigate_skill
from .skills import place as place_skill
from .skills import reach as reach_skill
from .skills import stop as stop_skill
from .skills.common import free_hand, object_location
from .skills.grasp import grasp_base_lateral
from .skills.look import CameraRig, LookResult

if TYPE_CHECKING:
    from pydantic import BaseModel

    from .sensors import SensorFrame
    from .tools import MotionCall, MotionTool



#: The named locations as a scene state gives them (they never move).
_LOCATION_STATES = tuple(LocationState(loc.name, (loc.center_xy_m[0], loc.center_xy_m[1], loc.height_m))
                         for loc in LOCATIONS.values())


def _finite(name: str, value: Any) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidArgumentError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(x):
        raise InvalidArgumentError(f"{name} must be a finite number, got {value!r}")
    return x


def _reach_target(hand: Any, position: Any, rpy: Any) -> tuple[np.ndarray, np.ndarray]:
    """A reach's hand, position and roll-pitch-yaw validated (:class:`InvalidArgumentError`)."""
    if hand not in HANDS:
        raise InvalidArgumentError(f"hand must be left or right, got {hand!r}")
    p = np.array([_finite(f"position[{i}]", v) for i, v in enumerate(position)])
    r = np.array([_finite(f"rpy[{i}]", v) for i, v in enumerate(rpy)])
    if p.shape != (3,) or r.shape != (3,):
        raise InvalidArgumentError("position and rpy need three numbers each")
    return p, r


class KitchenRobot:
    """The G1 in the SayCan kitchen, built from a scene spec and a seed, on the planar base (the floating body is
    :class:`~.floating_kitchen.FloatingKitchenRobot`; :func:`~.bodies.make_robot` builds either)."""

    base = "planar"

    def __init__(self, scene: str | None = None, seed: int = 0) -> None:
        self._observers: list[tuple[float, Callable[[KitchenRobot], None]]] = []
        self.sim: Simulation
        self._building: Simulation | None = None     # the world a reset is building, until it replaces self.sim
        self._halt_build = threading.Event()          # request_stop() during a rebuild halts the rebuild
        self._build(scene, seed, None)

    # --- scene ---------------------------------------------------------------------------------------------------

    def _build(self, scene: str | None, seed: int, budget_s: float | None) -> None:
        seed = int(_finite("seed", seed)) if not isinstance(seed, int) else seed
        built = Scene.from_text(scene, seed)          # raises SceneSpecError before anything changes
        sim = self._new_body(built)
        self._building = sim
        # A rebuild over its wall-clock budget is halted like a cancelled one: the watchdog asks the new world's
        # simulation to stop, and the held-at-start pick-up ends at its next control step.
        watchdog = threading.Timer(budget_s, sim.request_stop) if budget_s is not None else None
        try:
            if self._halt_build.is_set():
                sim.request_stop()
            if watchdog is not None:
                watchdog.daemon = True
                watchdog.start()
            self._settle_new(sim)
            for held in built.spec.holding:
                # Held-at-start objects are picked up for real, from the surface the robot stands at.
                outcome = self._pick_up(sim, held.name, held.hand)
                self._check_halted(sim, budget_s, f" (picking up {held.name})")
                if not outcome.success:
                    raise RobotError(f"the scene starts with {held.name} in the {held.hand} hand, but picking it "
                                     f"up failed: {outcome.message}")
            self._check_halted(sim, budget_s, "")
        finally:
            if watchdog is not None:
                watchdog.cancel()
            self._building = None
        sim.mark_good()
        self.sim = sim
        self.cameras = CameraRig(sim)
        for period, fn in self._observers:
            sim.add_observer(period, lambda _s, fn=fn: fn(self))

    # The body's part of a build (the floating robot overrides them).

    def _new_body(self, built: Scene) -> Simulation:
        return Simulation(built)

    def _settle_new(self, sim: Simulation) -> None:
        sim.settle(0.4, monitor=False)                # objects come to rest on their surfaces

    def _pick_up(self, sim: Simulation, obj: str, hand: str) -> SkillOutcome:
        return grasp_skill(sim, obj, hand)

    def _check_halted(self, sim: Simulation, budget_s: float | None, doing: str) -> None:
        if not sim.stop_requested:
            return
        if self._halt_build.is_set() or budget_s is None:
            raise ResetCancelledError("the scene rebuild was cancelled; the world was left as it was")
        raise ResetCancelledError(f"rebuilding the scene took longer than its {budget_s:g} s budget{doing}; the "
                                  "world was left as it was")

    def reset(self, scene: str | None = None, seed: int = 0, budget_s: float | None = RESET_BUDGET_S) -> None:
        """Rebuild the world from ``scene`` (default kitchen when None) and ``seed``; on error the old one stays.

        The rebuild is halted by :meth:`request_stop` (raising :class:`ResetCancelledError`), and by itself once it
        has taken ``budget_s`` seconds of wall time (None: no budget)."""
        previous = self.cameras
        self._build(scene, seed, budget_s)
        previous.close()

    @property
    def scene_text(self) -> str:
        return self.sim.scene.spec.canonical()

    @property
    def scene_source(self) -> str:
        return self.sim.scene.text

    @property
    def seed(self) -> int:
        return self.sim.scene.seed

    @property
    def sim_time_s(self) -> float:
        return self.sim.time_s

    @staticmethod
    def default_scene() -> str:
        return DEFAULT_SCENE

    # --- validation ----------------------------------------------------------------------------------------------

    def _known(self) -> str:
        objs = ", ".join(self.sim.object_names) or "(none)"
        return f"objects: {objs}; locations: {', '.join(LOCATIONS)}"

    def check_object(self, name: Any) -> str:
        """``name`` if it names an object of the scene; else :class:`UnknownTargetError` (with the closest name)."""
        if not isinstance(name, str) or name not in self.sim.object_names:
            close = difflib.get_close_matches(str(name), self.sim.object_names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownTargetError(f"unknown object {name!r}{hint}; {self._known()}")
        return name

    def check_location(self, name: Any) -> str:
        """``name`` if it names a location; else :class:`UnknownTargetError` (with the closest name)."""
        if not isinstance(name, str) or name not in LOCATIONS:
            close = difflib.get_close_matches(str(name), list(LOCATIONS), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownTargetError(f"unknown location {name!r}{hint}; {self._known()}")
        return name

    @staticmethod
    def check_hand(hand: Any) -> str:
        """``hand`` if it is left, right or auto; else :class:`InvalidArgumentError`."""
        if hand not in HAND_CHOICES:
            raise InvalidArgumentError(f"hand must be one of {', '.join(HAND_CHOICES)}, got {hand!r}")
        return str(hand)

    # --- motions -------------------------------------------------------------------------------------------------

    def resolve_navigation_goal(self, target: str | None = None, x: Any = None, y: Any = None, yaw: Any = None
                                ) -> Pose2D | SkillOutcome:
        """The base pose a move_to means, or the outcome that refuses it (validates first, moves nothing)."""
        if target is not None and (x is not None or y is not None):
            raise InvalidArgumentError("give either a target or x and y, not both")
        if target is None:
            if x is None or y is None:
                raise InvalidArgumentError("move_to needs a target name, or x and y (and optionally yaw)")
            gx, gy = _finite("x", x), _finite("y", y)
            gyaw = float(self.sim.base_pose()[2]) if yaw is None else _finite("yaw", yaw)
            return Pose2D(gx, gy, math.atan2(math.sin(gyaw), math.cos(gyaw)))
        if yaw is not None:
            _finite("yaw", yaw)
        if target in LOCATIONS:
            pose = standoff_pose(LOCATIONS[target])
        elif target in self.sim.object_names:
            obj = target
            if obj in self.sim.held.values():
                hand = next(h for h, o in self.sim.held.items() if o == obj)
                return SkillOutcome("navigate", False, Reason.ALREADY_HELD, f"{obj} is in the {hand} hand already")
            where = object_location(self.sim, obj)
            if where is None or LOCATIONS[where].is_bin:
                return SkillOutcome("navigate", False, Reason.UNREACHABLE,
                                    f"{obj} is not on a surface the robot can stand at")
            loc = LOCATIONS[where]
            hand = free_hand(self.sim, "auto") or "right"
            lateral = grasp_base_lateral(hand, surface_coords(loc, self.sim.object_position(obj)).lateral_m)
            pose = standoff_pose(loc, lateral, STANDOFF_M)
        else:
            names = [*self.sim.object_names, *LOCATIONS]
            close = difflib.get_close_matches(str(target), names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownTargetError(f"unknown target {target!r}{hint}; {self._known()}")
        if yaw is not None:
            pose = Pose2D(pose.x_m, pose.y_m, _finite("yaw", yaw))
        return pose

    def navigate(self, target: str | None = None, x: Any = None, y: Any = None, yaw: Any = None, *,
                 progress: Progress | None = None) -> SkillOutcome:
        goal = self.resolve_navigation_goal(target, x, y, yaw)
        if isinstance(goal, SkillOutcome):
            return goal
        return navigate_skill(self.sim, goal, progress)

    def grasp(self, object: str, hand: str = "auto", *, progress: Progress | None = None) -> SkillOutcome:  # noqa: A002
        return grasp_skill(self.sim, self.check_object(object), self.check_hand(hand), progress)

    def place(self, location: str, hand: str = "auto", *, progress: Progress | None = None) -> SkillOutcome:
        return place_skill(self.sim, self.check_location(location), self.check_hand(hand), progress)

    def reach(self, hand: str, position: Any, rpy: Any = (0.0, 0.0, 0.0), *,
              progress: Progress | None = None) -> SkillOutcome:
        p, r = _reach_target(hand, position, rpy)
        return reach_skill(self.sim, hand, pin.SE3(pin.rpy.rpyToMatrix(r), p), progress)

    def look(self, camera: str = "head", width: int = 320, height: int = 240) -> LookResult:
        """One head-camera frame of ``width`` x ``height`` (at most MAX_WIDTH x MAX_HEIGHT); raises
        :class:`InvalidArgumentError` for a bad camera or size (checked by the rig) and :class:`RenderError` when
        rendering fails."""
        try:
            return self.cameras.render(camera, width, height)
        except RobotError:
            raise
        except Exception as exc:  # a GL or MuJoCo rendering fault: nothing in the world changed
            raise RenderError(f"rendering the {camera} camera failed: {type(exc).__name__}: {exc}") from exc

    def hold(self) -> SkillOutcome:
        return hold_skill(self.sim)

    def stop(self) -> SkillOutcome:
        """Emergency stop of a robot at rest or just halted: damp it to rest where it is."""
        return stop_skill(self.sim)

    def request_stop(self) -> None:
        """Thread-safe: halt the running motion, or the running scene rebuild, within one control step."""
        self._halt_build.set()
        self.sim.request_stop()
        building = self._building
        if building is not None:
            building.request_stop()

    def request_stop_at(self, sim_time_s: float | None) -> None:
        """Halt the next motion at the control step that starts at ``sim_time_s`` of sim time, as if a stop request
        had been noticed there (the re-run of a log halts a stopped motion at its logged ``halted_at_s``); fires
        once, survives :meth:`clear_stop`; None disarms it."""
        self.sim.request_stop_at(sim_time_s)

    def clear_stop(self) -> None:
        self._halt_build.clear()
        self.sim.clear_stop()

    # --- queries -------------------------------------------------------------------------------------------------

    def scene_state(self) -> SceneState:
        """The base (to 0.1 mm), where it stands, what each hand holds, the locations and every object."""
        sim = self.sim
        x, y, yaw = (float(v) for v in sim.base_pose())
        held = {o: h for h, o in sim.held.items() if o is not None}
        objects = []
        for name in sim.object_names:
            px, py, pz = (round(float(v), 4) for v in sim.object_position(name))
            objects.append(ObjectState(name, sim.scene.objects[name].kind.name, (px, py, pz),
                                       object_location(sim, name), held.get(name)))
        return SceneState(round(x, 4), round(y, 4), round(yaw, 4), location_of_base(sim),
                          {h: sim.held[h] for h in HANDS}, _LOCATION_STATES, tuple(objects), sim.time_s)

    def object_poses(self) -> dict[str, list[float]]:
        """Each object's [x, y, z, qw, qx, qy, qz] in the world (read at the scene rate inside the control loop)."""
        sim = self.sim
        ids = [sim.object_body[n] for n in sim.object_names]
        rows = np.hstack((sim.data.xpos[ids], sim.data.xquat[ids])).tolist()
        return dict(zip(sim.object_names, rows, strict=True))

    def pelvis_pose(self) -> list[float]:
        """The pelvis in the world frame: x, y, z (m) and the quaternion w, x, y, z."""
        data, body = self.sim.data, self.sim.pelvis_body    # by id: a look-up by name costs 20 us at the scene rate
        return [*data.xpos[body].tolist(), *data.xquat[body].tolist()]

    def object_info(self) -> dict[str, dict[str, Any]]:
        held = {o: h for h, o in self.sim.held.items() if o is not None}
        return {n: {"kind": self.sim.scene.objects[n].kind.name, "location": object_location(self.sim, n),
                    "held_by": held.get(n)} for n in self.sim.object_names}

    def joint_state_sample(self) -> dict[str, Any]:
        """The joint-state message's fields now, as float lists (from :meth:`joint_state_rows`, the session log's
        way)."""
        t, names, values, (bx, by, byaw) = self.joint_state_rows()
        rows = values.tolist()
        return {
            "sim_time_s": t, "names": list(names), "position": rows[0], "velocity": rows[1],
            "torque_command": rows[2], "torque_filtered": rows[3], "pwm": rows[4],
            "base_x": bx, "base_y": by, "base_yaw": byaw,
        }

    def joint_state_rows(self) -> tuple[float, list[str], np.ndarray, tuple[float, float, float]]:
        """The joint-state message's numbers in one go (the session log's way, from inside the control loop): sim
        time, the joint names (the same list object on every call: do not change it), a fresh ``(5, n)`` float64
        array of position, velocity, commanded torque, filtered torque and PWM (Pinocchio's order), and the base's
        (x, y, yaw)."""
        sim, c = self.sim, self.sim.controller
        jm = sim.jmap
        names = self._joint_names
        values = np.empty((5, len(names)))
        jm.mj_to_pin_q(sim.data.qpos, values[0])
        jm.mj_to_pin_v(sim.data.qvel, values[1])
        values[2], values[3], values[4] = c.tau_cmd, c.tau_filtered, c.pwm
        x, y, yaw = sim.data.qpos[jm.mj_q[:3]].tolist()  # sim.base_pose(), without its array
        return sim.time_s, names, values, (x, y, yaw)

    @property
    def _joint_names(self) -> list[str]:
        """The joint-state message's names, one list per joint map (a reset's new simulation brings its own)."""
        jm = self.sim.jmap
        cached = self.__dict__.get("_names_of")
        if cached is None or cached[0] is not jm:
            cached = self.__dict__["_names_of"] = (jm, self._joint_names_of(jm))
        return cached[1]

    @staticmethod
    def _joint_names_of(jm: Any) -> list[str]:
        return list(jm.names)

    def robot_state(self) -> RobotState:
        """The joints, the base and the normal force on each hand link in contact."""
        return RobotState.from_sample(self.joint_state_sample(),
                                      {link: self.sim.touch(link) for h in HANDS for link in TOUCH_LINKS[h]},
                                      dict(self.sim.held), self.balance_state())

    def balance_state(self) -> dict[str, list[float]] | None:
        """The IMU and foot forces (None: the planar body has neither)."""
        return None

    def add_observer(self, period_s: float, fn: Callable[["KitchenRobot"], None]) -> None:
        """Call ``fn(robot)`` every ``period_s`` of simulated time while the simulation steps."""
        self._observers.append((period_s, fn))
        self.sim.add_observer(period_s, lambda _s: fn(self))

    # --- tool calls ----------------------------------------------------------------------------------------------

    def bind(self, tool: str | MotionTool, arguments: Mapping[str, Any] | BaseModel) -> MotionCall:
        """A motion tool's call, its arguments validated once: against the tool's argument model (pydantic's
        ``ValidationError``, when given a mapping), then against the world (:class:`UnknownTargetError`,
        :class:`InvalidArgumentError`); nothing moves."""
        from .tools import motion_tool

        t = motion_tool(tool) if isinstance(tool, str) else tool
        return t.bind(self, t.parse(arguments))

    def precheck(self, call: MotionCall) -> SkillOutcome | None:
        """The call's preconditions, checked exactly before anything asks the gate: None when the call can be tried,
        else the ``infeasible`` outcome that refuses it (hand full or empty, not at the location, outside the room
        or the arm's reach, no path, no IK, already held). Reads the world and changes nothing."""
        return call.tool.check(self, call)

    def run(self, call: MotionCall, *, progress: Progress | None = None) -> SkillOutcome:
        """Run a bound call's skill (which checks the preconditions again: a refused call moves nothing)."""
        return call.tool.run(self, call, progress)

    def sense(self, call: MotionCall, audio: np.ndarray | None = None) -> SensorFrame:
        """Every sensor read plus the encoded call, for the thinking layer."""
        from .sensors import read_sensors

        return read_sensors(self.sim, self.cameras, call, audio)

    # --- snapshots -----------------------------------------------------------------------------------------------

    def snapshot(self) -> Snapshot:
        return self.sim.snapshot()

    def restore(self, snapshot: Snapshot) -> None:
        self.sim.restore(snapshot)

    @staticmethod
    def model_hashes() -> dict[str, str]:
        return find_g1_files().hashes()
