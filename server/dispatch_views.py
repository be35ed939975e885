"""What the dispatcher sees of the robot and shows of it: the telemetry observers that run inside the control loop
(joint states, object snapshots, the 3D scene, on the session log) and the snapshots and reports the queries answer
from. A mixin of :class:`~ctm_mcp.server.dispatch.Dispatcher`, whose state it reads."""

from __future__ import annotations

import logging
from typing import Any

from ctm_mcp.robot.state import RobotState, SceneState
from ctm_mcp.schemas import tools as T
from ctm_mcp.server.jobs import _float, _joint_state

_log = logging.getLogger("ctm_mcp.server.dispatch")


class DispatcherViews:
    """Telemetry and reports; every attribute it uses is the :class:`Dispatcher`'s."""

    # --------------------------------------------------------------------------------- telemetry (robot thread)

    # The observers run inside the control loop: whatever goes wrong in them is logged (once) and swallowed, so
    # telemetry can never break a motion.

    def _on_joint_tick(self, robot: Any, force: bool = False) -> None:
        try:
            sample = robot.joint_state_sample()
            self._sim_time_s = _float(sample.get("sim_time_s"), self._sim_time_s)
            if self.log is not None:
                self.log.log_joint_state(_joint_state(sample), force=force)
        except Exception:
            self._telemetry_failed("joint state")

    def _on_scene_tick(self, robot: Any) -> None:
        try:
            self._snapshot(log=True)
        except Exception:
            self._telemetry_failed("scene snapshot")

    def _telemetry_failed(self, what: str) -> None:
        if what not in self._telemetry_errors:
            self._telemetry_errors.add(what)
            _log.exception("telemetry (%s) failed; the motion carries on", what)

    def _snapshot(self, *, log: bool, force: bool = False) -> None:
        """Read the scene and the robot state (robot thread): the cache queries use during a motion, and the log."""
        robot = self.robot
        self._sim_time_s = _float(robot.sim_time_s, self._sim_time_s)
        self._scene_cache = robot.scene_state()
        self._robot_state_cache = robot.robot_state()
        if log and self.log is not None:
            base_pose = [_float(v) for v in robot.pelvis_pose()]
            self.log.log_objects(robot.object_poses(), self._sim_time_s, base_pose=base_pose,
                                 info=robot.object_info(), force=force)
            self._scene3d.on_snapshot(robot, self.log, force)  # a new world (start, reset): its scene first

    def _end_of_job_sample(self) -> None:
        """One joint state and one object snapshot when a job ends (and at the start), at full fidelity: never
        decimated or dropped, they are what ``--rerun`` compares each call's end state against."""
        self._on_joint_tick(self.robot, force=True)
        self._snapshot(log=True, force=True)

    # ------------------------------------------------------------------------------------------- reports

    def _summary(self, scene: SceneState | None = None) -> T.RobotSummary:
        scene = scene or self._scene_cache
        if scene is None:  # before the first snapshot
            return T.RobotSummary(base=T.BasePose(x=0.0, y=0.0, yaw=0.0), holding=T.Holding(),
                                  estop_latched=self.estop_latched, busy=self._running)
        return T.RobotSummary(
            base=T.BasePose(x=_float(scene.x), y=_float(scene.y), yaw=_float(scene.yaw)), location=scene.location,
            holding=T.Holding(**scene.holding), estop_latched=self.estop_latched, busy=self._running,
        )

    def _scene_report(self, scene: SceneState | None, stale: bool) -> T.SceneReport:
        # A stale answer's time is the latest the control loop has reported, a fresh one's the read's own.
        sim_time_s = self._sim_time_s if stale or scene is None else _float(scene.sim_time_s, self._sim_time_s)
        return T.SceneReport(
            robot=self._summary(scene),
            locations=[T.LocationReport(name=loc.name, position=[_float(v) for v in loc.position])
                       for loc in (scene.locations if scene else ())],
            objects=[T.ObjectReport(name=o.name, kind=o.kind, position=o.position, location=o.location,
                                    held_by=o.held_by)
                     for o in (scene.objects if scene else ())],
            scene=self._scene_text or "", seed=int(self._seed or 0), sim_time_s=sim_time_s, stale=stale,
        )

    def _robot_state_report(self, state: RobotState | None, stale: bool) -> T.RobotStateReport:
        if state is None:  # before the first snapshot
            return T.RobotStateReport(sim_time_s=self._sim_time_s, joint_names=[], position=[], velocity=[],
                                      torque_command=[], torque_filtered=[], pwm=[],
                                      base=T.BasePose(x=0.0, y=0.0, yaw=0.0), hand_contacts={},
                                      estop_latched=self.estop_latched, busy=self._running, stale=stale)
        return T.RobotStateReport(
            sim_time_s=_float(state.sim_time_s, self._sim_time_s), joint_names=[str(n) for n in state.joint_names],
            position=state.position, velocity=state.velocity, torque_command=state.torque_command,
            torque_filtered=state.torque_filtered, pwm=state.pwm,
            base=T.BasePose(x=_float(state.x), y=_float(state.y), yaw=_float(state.yaw)),
            hand_contacts={str(k): _float(v) for k, v in state.hand_contacts.items()},
            estop_latched=self.estop_latched, busy=self._running, stale=stale,
        )

    def _read_scene(self) -> SceneState:
        scene = self.robot.scene_state()
        self._scene_cache = scene
        self._sim_time_s = _float(scene.sim_time_s)
        return scene

    def _read_robot_state(self) -> RobotState:
        state = self.robot.robot_state()
        self._robot_state_cache = state
        return state


__all__ = ["DispatcherViews"]
