"""What the dispatcher sees of the robot and shows of it: the telemetry observers that run inside the control loop
(joint states, object snapshots, the 3D scene, on the session log) and the snapshots and reports the queries answer
from. A mixin of :class:`~ctm_mcp.server.dispatch.Dispatcher`, whose state it reads."""

from __future__ import annotations

import logging
from typing import Any

from ctm_mcp.robot.state import RobotState, SceneState
from ctm_mcp.schemas import tools as T
from ctm_mcp.server.jobs import _float

_log = logging.getLogger("ctm_mcp.server.dispatch")


class DispatcherViews:
    """Telemetry and reports; every attribute it uses is the :class:`Dispatcher`'s."""

    #: Exclusive jobs started so far (the dispatcher counts them), and the count each cache was taken under: a
    #: cache taken before the latest job began may be of a world that job changed.
    _jobs_started: int = 0
    _scene_epoch: int = -1
    _robot_state_epoch: int = -1

    # --------------------------------------------------------------------------------- telemetry (robot thread)

    # The observers run inside the control loop: whatever goes wrong in them is logged (once) and swallowed, so
    # telemetry can never break a motion.

    def _on_joint_tick(self, robot: Any, force: bool = False) -> None:
        try:
            if self.log is None:  # only the time is read (the queries' snapshots are the scene tick's)
                self._sim_time_s = _float(robot.sim_time_s, self._sim_time_s)
                return
            t, names, values, base = robot.joint_state_rows()
            self._sim_time_s = _float(t, self._sim_time_s)
            # the numbers as they are: the log rounds and encodes them on its writer, not in the control loop
            self.log.log_joint_rows(t, names, values, base, force=force)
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
        self._scene_epoch = self._robot_state_epoch = self._jobs_started
        if log and self.log is not None:
            # Only what must be read now, on this thread: the poses. Each object's kind, location and holder are
            # the scene state's just read (robot.object_info() would work them out a second time); the log turns
            # it all into messages on its writer thread.
            info = {o.name: o for o in self._scene_cache.objects}
            base_pose = [_float(v) for v in robot.pelvis_pose()]
            self.log.log_objects(robot.object_poses(), self._sim_time_s, base_pose=base_pose, info=info, force=force)
            self._scene3d.on_snapshot(robot, self.log, force)  # a new world (start, reset): its scene first

    def _end_of_job_sample(self) -> None:
        """One joint state and one object snapshot when a job ends (and at the start), at full fidelity: never
        decimated or dropped, they are what ``--rerun`` compares each call's end state against."""
        self._on_joint_tick(self.robot, force=True)
        self._snapshot(log=True, force=True)

    # ------------------------------------------------------------------------------------------- queries

    async def query_scene(self) -> T.SceneReport:
        return self.scene_report(*await self.scene_view())

    async def robot_state(self) -> T.RobotStateReport:
        return self.robot_state_report(*await self.robot_state_view())

    async def scene_view(self) -> tuple[SceneState | None, bool]:
        """The scene a ``query_scene`` answers from, and whether it is stale (the last snapshot of a motion)."""
        if self._lock().locked():
            return self._scene_cache, True
        return await self._idle_scene(), False

    async def robot_state_view(self) -> tuple[RobotState | None, bool]:
        """The robot state a ``get_robot_state`` answers from, and whether it is stale."""
        if self._lock().locked():
            return self._robot_state_cache, True
        return await self._idle_robot_state(), False

    # ------------------------------------------------------------------------------------------- reports

    def view_key(self, state: SceneState | RobotState | None, stale: bool) -> tuple:
        """Everything a query's report is made of besides ``state`` (a snapshot, never changed once taken): two
        answers with the same snapshot (``is``) and the same key are the same report, word for word."""
        sim_time = self._sim_time_s if stale or state is None else None  # a fresh report takes the snapshot's
        return (state, stale, self.estop_latched, self._running, sim_time, self._scene_text, self._seed)

    def _summary(self, scene: SceneState | None = None) -> T.RobotSummary:
        scene = scene or self._scene_cache
        if scene is None:  # before the first snapshot
            return T.RobotSummary(base=T.BasePose(x=0.0, y=0.0, yaw=0.0), holding=T.Holding(),
                                  estop_latched=self.estop_latched, busy=self._running)
        return T.RobotSummary(
            base=T.BasePose(x=_float(scene.x), y=_float(scene.y), yaw=_float(scene.yaw)), location=scene.location,
            holding=T.Holding(**scene.holding), estop_latched=self.estop_latched, busy=self._running,
        )

    def scene_report(self, scene: SceneState | None, stale: bool) -> T.SceneReport:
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

    def robot_state_report(self, state: RobotState | None, stale: bool) -> T.RobotStateReport:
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
            balance=None if state.balance is None else T.BalanceReport(**state.balance),
            estop_latched=self.estop_latched, busy=self._running, stale=stale,
        )

    def _read_scene(self) -> SceneState:
        scene = self.robot.scene_state()
        self._scene_cache = scene
        self._scene_epoch = self._jobs_started
        self._sim_time_s = _float(scene.sim_time_s)
        return scene

    def _read_robot_state(self) -> RobotState:
        state = self.robot.robot_state()
        self._robot_state_cache = state
        self._robot_state_epoch = self._jobs_started
        return state

    # ---------------------------------------------------------------------- idle queries without the thread hop

    # An idle query (no job holds the robot) may answer from the cache instead of reading the robot on its thread
    # when the cache is current: taken since the latest job began, at the sim time the robot is at now (the sim
    # only steps inside a job, and every job ends with a snapshot, so after a motion or a reset the next query
    # finds it current). What the robot itself does not hold (the e-stop, busy) is read live by the reports either
    # way. Called on the event loop with no job running, so nothing changes the world while it reads.

    def _is_current(self, cache: SceneState | RobotState | None, epoch: int) -> bool:
        if cache is None or epoch != self._jobs_started:
            return False
        # A robot thread that was shut down (the session is closing) answers nothing: the query then fails as the
        # read on it would, rather than answering for a robot that is going away.
        if getattr(getattr(self.thread, "_executor", None), "_shutdown", False):
            return False
        try:
            return bool(cache.sim_time_s == self.robot.sim_time_s)
        except Exception:  # a robot that cannot say: read it afresh
            return False

    async def _idle_scene(self) -> SceneState:
        """The scene now, for an idle query: the cache when current, else a fresh read on the robot thread."""
        if self._is_current(self._scene_cache, self._scene_epoch):
            return self._scene_cache  # type: ignore[return-value]
        return await self.thread.run(self._read_scene)

    async def _idle_robot_state(self) -> RobotState:
        """The robot state now, for an idle query (as :meth:`_idle_scene`)."""
        if self._is_current(self._robot_state_cache, self._robot_state_epoch):
            return self._robot_state_cache  # type: ignore[return-value]
        return await self.thread.run(self._read_robot_state)


__all__ = ["DispatcherViews"]
