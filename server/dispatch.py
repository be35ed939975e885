"""Dispatch: the one writer to the robot. Turns validated tool arguments into robot calls and robot results into
tool reports, and keeps the rules every client sees.

* One exclusive job at a time (a motion, a render, a rebuild): a second one gets a ``busy`` failure, or waits when
  its arguments say ``wait: true``.
* The latched emergency stop: :meth:`Dispatcher.stop` latches it and calls ``robot.request_stop()`` straight from
  the event loop (thread-safe, never queued behind the motion), which halts a running motion within one control
  step. While latched, motions and resets refuse; :meth:`Dispatcher.resume` releases it on the robot thread, i.e.
  after the halted motion has really ended.
* Cancellation of a call: ``robot.request_stop()`` at once (the robot damps itself to rest), then the call ends
  when the skill has returned (see :class:`~ctm_mcp.server.robot_thread.RobotThread`); the e-stop is not latched,
  so the next motion runs normally.
* Queries while a job runs are answered from the snapshot the control loop takes every ``SCENE_PERIOD_S`` of sim
  time (flagged ``stale``); when idle, from the snapshot if the sim has not stepped since it was taken (the one at
  the end of every job), else they read the robot afresh on the robot thread.
* Telemetry: observers inside the sim loop log joint states every ``JOINT_PERIOD_S`` and object poses every
  ``SCENE_PERIOD_S`` of sim time while anything moves, and one of each when a job ends.
* A motion is one typed call from the MCP boundary to the skill: its tool (:data:`ctm_mcp.robot.tools.REGISTRY`)
  binds the validated arguments against the world once, the gate (:mod:`ctm_mcp.server.gate`) decides on the bound
  call (``gate.decide``, on the robot thread, right before the skill), the tool runs it, ``gate.after_motion``
  gets the outcome.

Failures are raised as :class:`~ctm_mcp.server.failures.ToolRejection` (a :class:`~ctm_mcp.schemas.tools.ToolFailure`
inside; :mod:`ctm_mcp.server.failures`) and turned into error results by the MCP layer; nothing here knows about MCP.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import anyio
import numpy as np
from pydantic import BaseModel

from ctm_mcp.robot.scene_spec import RESET_BUDGET_S
from ctm_mcp.robot.state import RobotState, SceneState
from ctm_mcp.robot.tools import MotionTool, motion_tool
from ctm_mcp.schemas import log as L
from ctm_mcp.schemas import tools as T
from ctm_mcp.schemas.vocabulary import MOTION_TOOLS
from ctm_mcp.server.failures import ToolRejection, failure
from ctm_mcp.server.dispatch_views import DispatcherViews
from ctm_mcp.server.foxglove_scene import FoxgloveScene
from ctm_mcp.server.gate import GateUnavailableError, MotionGate, NoGate, checks_assessment
from ctm_mcp.server.jobs import (
    CallTrace,
    JobToken,
    LookFrame,
    MotionResult,
    ProgressSink,
    _float,
    _Latched,
    _png,
    _ProgressBridge,
    damp_if_halted,
)
from ctm_mcp.server.robot_thread import RobotThread

_log = logging.getLogger(__name__)

#: Joint states are logged every this many seconds of sim time while a motion runs (100 Hz, twice the 50 Hz asked).
JOINT_PERIOD_S = 0.01
#: Object poses (and the snapshot queries read during a motion) every this many seconds of sim time (20 Hz).
SCENE_PERIOD_S = 0.05

class Dispatcher(DispatcherViews):
    """The rules between the tools and one robot. Create it on the event loop's side; ``start()`` once."""

    def __init__(self, robot: Any, thread: RobotThread, *, log: Any | None = None, gate: MotionGate | None = None,
                 scene_text: str | None = None, seed: int | None = None,
                 joint_period_s: float = JOINT_PERIOD_S, reset_budget_s: float | None = RESET_BUDGET_S) -> None:
        self.robot = robot
        self.thread = thread
        self.log = log  # a SessionLog or None
        self.gate: MotionGate = gate or NoGate()
        self.estop_latched = False
        self._stop_lock = threading.Lock()  # latch + request_stop vs. check + clear_stop (microseconds)
        self._exclusive: anyio.Lock | None = None
        self._running: str | None = None
        self._call_ids = itertools.count(1)
        self._sim_time_s: float = 0.0
        self._scene_cache: SceneState | None = None
        self._robot_state_cache: RobotState | None = None
        self._scene_text = scene_text
        self._seed = seed
        self._telemetry_errors: set[str] = set()
        self.joint_period_s = joint_period_s
        self._reset_budget = reset_budget_s   # wall-clock budget of a scene rebuild; None: none (the re-run)
        self._scene3d = FoxgloveScene()       # the 3D panel's scene and link frames, logged with each snapshot

    # ------------------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Install the telemetry observers and take the first snapshot (blocking, on the robot thread)."""
        self.thread.call(self._start_on_robot)

    def _start_on_robot(self) -> None:
        self.robot.add_observer(self.joint_period_s, self._on_joint_tick)
        self.robot.add_observer(SCENE_PERIOD_S, self._on_scene_tick)
        self._scene_text = getattr(self.robot, "scene_text", self._scene_text)
        self._seed = int(getattr(self.robot, "seed", self._seed or 0))
        self._end_of_job_sample()        # the start state, at full fidelity

    def shutdown(self) -> None:
        """Halt whatever runs and stop the robot thread (blocking; for the end of the process)."""
        try:
            self.robot.request_stop()
        except Exception:
            _log.debug("request_stop at shutdown failed", exc_info=True)
        self.thread.shutdown(wait=True)

    @property
    def busy(self) -> str | None:
        """The tool that has the robot now, or None."""
        return self._running

    @property
    def scene_text(self) -> str | None:
        return self._scene_text

    @property
    def seed(self) -> int | None:
        return self._seed

    @property
    def sim_time_s(self) -> float:
        """The sim time of the last sample (updated inside the control loop; safe to read from the loop)."""
        return self._sim_time_s

    def _lock(self) -> anyio.Lock:
        if self._exclusive is None:
            self._exclusive = anyio.Lock()
        return self._exclusive

    # ------------------------------------------------------------------------------------------- call records

    def _now_ns(self) -> int:
        """Wall time on the log's clock (its monotonic-anchored time), so call spans order with the messages."""
        return self.log.log_time_ns() if self.log is not None else time.time_ns()

    def begin_call(self, tool: str, arguments: dict[str, Any]) -> CallTrace:
        return CallTrace(next(self._call_ids), tool, dict(arguments or {}), self._now_ns(), self._sim_time_s)

    def end_call(self, trace: CallTrace, result: dict[str, Any] | None, is_error: bool, error: str | None) -> None:
        if self.log is None:
            return
        self.log.log_call(L.CallRecord(
            call_id=trace.call_id, tool=trace.tool, arguments=trace.arguments, result=result, is_error=is_error,
            error=error, wall_time_ns=L.WallSpanNs(start=trace.wall_start_ns, end=self._now_ns()),
            sim_time_s=L.SimSpanS(start=trace.sim_start_s, end=self._sim_time_s),
        ))

    # ------------------------------------------------------------------------------------------- e-stop

    def stop(self) -> T.StopReport:
        """Latch the e-stop and halt the running motion now (event loop; never waits for the robot)."""
        with self._stop_lock:
            was = self.estop_latched
            self.estop_latched = True
            self.robot.request_stop()
        halted = self._running if self._running in MOTION_TOOLS else None
        if halted:
            message = f"Emergency stop latched; the running {halted} is being halted. Call resume to release."
        elif self._running:
            message = (f"Emergency stop latched; the running {self._running} does not move the robot and finishes. "
                       "Call resume to release.")
        elif was:
            message = "The emergency stop was already latched. Call resume to release it."
        else:
            message = "Emergency stop latched; nothing was moving. Call resume to release it."
        return T.StopReport(halted=halted, message=message)

    async def resume(self) -> T.ResumeReport:
        """Release the e-stop. Runs on the robot thread, so a motion halted by ``stop`` has ended first."""
        was = self.estop_latched
        await self.thread.run(self._release_on_robot)
        message = "Emergency stop released; motions are allowed again." if was else \
            "The emergency stop was not latched; nothing changed."
        return T.ResumeReport(was_latched=was, message=message)

    def _release_on_robot(self) -> None:
        with self._stop_lock:
            self.estop_latched = False
            self.robot.clear_stop()

    def _arm_on_robot(self, token: JobToken) -> bool:
        """Robot thread, right before a motion or reset: False if the e-stop is latched; else clear any stop left
        by an earlier call, so it cannot halt this job, but keep this job's own cancellation: a cancel that came
        between the job's start and this point halts it at its first control step."""
        with self._stop_lock:
            if self.estop_latched:
                return False
            self.robot.clear_stop()
            if token.cancelled:
                self.robot.request_stop()
            return True

    def _cancel(self, token: JobToken) -> None:
        """Event loop: the job's call was cancelled; halt it now (the e-stop is not latched)."""
        with self._stop_lock:
            token.cancelled = True
            self.robot.request_stop()

    # ------------------------------------------------------------------------------------------- exclusive jobs

    async def _exclusive_job(self, tool: str, wait: bool, job: Callable[[JobToken], Any], *,
                             stoppable: bool, needs_release: bool, progress: _ProgressBridge | None = None) -> Any:
        if needs_release and self.estop_latched:
            raise failure(tool, "estop_latched", f"{tool} refused: the emergency stop is latched.")
        lock = self._lock()
        if lock.locked() and not wait:
            raise failure(tool, "busy", f"{tool} refused: the robot is busy with {self._running or 'another call'}.")
        async with lock:
            if needs_release and self.estop_latched:  # latched while this call waited
                raise failure(tool, "estop_latched", f"{tool} refused: the emergency stop is latched.")
            self._running = tool
            self._jobs_started += 1  # the caches taken before this job are not current any more
            try:
                token = JobToken()
                on_cancel = (lambda: self._cancel(token)) if stoppable else None
                if progress is None:
                    return await self.thread.run(job, token, on_cancel=on_cancel)
                async with anyio.create_task_group() as tg:
                    tg.start_soon(progress.pump)
                    try:
                        return await self.thread.run(job, token, on_cancel=on_cancel)
                    finally:
                        tg.cancel_scope.cancel()
            finally:
                self._running = None

    # ------------------------------------------------------------------------------------------- motions

    async def motion(self, trace: CallTrace, tool: MotionTool, args: BaseModel, progress: ProgressSink | None = None
                     ) -> T.MotionReport:
        """Run a motion tool's call (``args``: its validated argument model); raises :class:`ToolRejection` unless
        it succeeded.

        If the call is cancelled, the motion is halted and ``trace.partial_result`` says how it ended."""
        bridge = _ProgressBridge(progress)
        call_id = trace.call_id

        def job(token: JobToken) -> MotionResult:
            result = self._motion_on_robot(call_id, tool, args, bridge, token)
            trace.partial_result = self._partial(tool.name, result)
            return result

        result: MotionResult = await self._exclusive_job(
            tool.name, bool(getattr(args, "wait", False)), job, stoppable=True, needs_release=True, progress=bridge)
        return self._motion_report(tool.name, result)

    def _partial(self, tool: str, result: MotionResult) -> dict[str, Any] | None:
        """The logged result of a motion (also of one whose call was cancelled): the report, or the failure."""
        if result.gate_record is not None and self.log is not None:
            self.log.log_gate(result.gate_record)
        try:
            return self._motion_report(tool, result).model_dump(mode="json")
        except ToolRejection as exc:
            return exc.failure.model_dump(mode="json")
        except Exception:
            return None

    def _motion_on_robot(self, call_id: int, tool: MotionTool, args: BaseModel, bridge: _ProgressBridge,
                         token: JobToken) -> MotionResult:
        out = MotionResult()
        if not self._arm_on_robot(token):
            out.refused = True
            out.error = _Latched()
            return out
        try:
            # Names and numbers are checked first, once: an unknown object is an unknown_target error, not a verdict.
            call = self.robot.bind(tool, args)
            # The preconditions are exact and cheap: an infeasible call is refused by them, moves nothing and never
            # becomes a gate decision. The gate judges only calls that can be tried.
            out.outcome = self.robot.precheck(call)
            if out.outcome is None:
                out.verdict = self.gate.decide(call_id, call, self.robot)
                if out.verdict is not None and out.verdict.refuses:
                    out.refused = True
                else:
                    out.outcome = self.robot.run(call, progress=bridge.from_robot)
                    damp_if_halted(self.robot, out.outcome)
        except Exception as exc:  # RobotError subclasses, and bugs: reported, the server carries on
            out.error = exc
            self._hold_still_after(tool.name, exc)
        finally:
            try:
                self._end_of_job_sample()
            except Exception:
                _log.exception("snapshot after %s failed", tool.name)
        out.summary = self._summary()
        out.sim_time_s = self._sim_time_s
        try:
            ok = out.outcome is not None and bool(out.outcome.success)
            out.gate_record = self.gate.after_motion(out.verdict, out.outcome, not ok)
        except Exception:
            _log.exception("gate.after_motion failed")
        return out

    def _hold_still_after(self, tool: str, exc: BaseException) -> None:
        """A skill that raised may have left trajectories running toward its goal: drop them and damp the robot
        to rest where it is. Input errors raise before anything moves, and leave nothing to stop."""
        from ctm_mcp.robot import InvalidArgumentError, SimulationDivergedError, UnknownTargetError

        # A divergence has already put the last good state back.
        if isinstance(exc, (InvalidArgumentError, UnknownTargetError, SimulationDivergedError)):
            return
        try:
            self.robot.stop()
        except Exception:
            _log.exception("holding still after %s raised failed", tool)

    # ------------------------------------------------------------------------------------------- assess

    async def assess(self, args: T.AssessArgs) -> T.AssessReport:
        """The gate's verdict on a motion call, without running it (read-only; the thinking state stays put)."""
        if self.gate.mode == "off":
            raise failure(T.TOOL_ASSESS, "not_available",
                          "assess needs the thinking layer, and this server runs with --gate off.",
                          hint="Start the server with --gate on or --gate shadow.")
        tool = motion_tool(args.tool)
        try:
            inner = tool.parse(args.arguments)
        except Exception as exc:
            raise failure(T.TOOL_ASSESS, "invalid_arguments", f"invalid arguments for {args.tool}: {exc}") from None

        def job(token: JobToken) -> T.AssessReport:
            from ctm_mcp.robot import InvalidArgumentError, UnknownTargetError

            try:
                call = self.robot.bind(tool, inner)
            except UnknownTargetError as exc:
                raise failure(T.TOOL_ASSESS, "unknown_target", str(exc)) from None
            except InvalidArgumentError as exc:
                raise failure(T.TOOL_ASSESS, "invalid_arguments", str(exc)) from None
            refusal = self.robot.precheck(call)
            if refusal is not None:
                return checks_assessment(call, refusal, float(getattr(self.gate, "gamma", 0.0)))
            try:
                return self.gate.assess(call, self.robot).assessment()
            except GateUnavailableError as exc:
                raise failure(T.TOOL_ASSESS, "not_available", str(exc),
                              hint="Start the server with --gate on or --gate shadow.") from None

        return await self._exclusive_job(T.TOOL_ASSESS, args.wait, job, stoppable=False, needs_release=False)

    def last_trace(self) -> dict[str, Any] | None:
        """The latest gate decision with its per-slab trace and, once known, the call's outcome."""
        return self.gate.last_trace()

    def _motion_report(self, tool: str, result: MotionResult) -> T.MotionReport:
        summary = (result.summary or self._summary()).model_copy(
            update={"busy": self._running, "estop_latched": self.estop_latched})
        return result.report(tool, summary)

    # ------------------------------------------------------------------------------------------- look

    async def look(self, args: T.LookArgs) -> LookFrame:
        return await self._exclusive_job(T.TOOL_LOOK, args.wait, lambda token: self._look_on_robot(args),
                                         stoppable=False, needs_release=False)

    def _look_on_robot(self, args: T.LookArgs) -> LookFrame:
        from ctm_mcp.robot import InvalidArgumentError, RenderError, RobotError

        try:
            frame = self.robot.look(args.camera, args.width, args.height)
        except (InvalidArgumentError, RenderError) as exc:
            raise failure(T.TOOL_LOOK, "not_available", str(exc)) from None
        except RobotError as exc:
            raise failure(T.TOOL_LOOK, "failed", str(exc), hint_key="internal") from None
        rgb = np.asarray(frame.rgb)
        png = _png(rgb)
        depth = getattr(frame, "depth", None)
        depth_range: list[float | None] = []
        if depth is not None:
            d = np.asarray(depth, dtype=float)
            finite = d[np.isfinite(d) & (d > 0)]
            if finite.size:
                depth_range = [float(finite.min()), float(finite.max())]
        sim_t = _float(self.robot.sim_time_s, self._sim_time_s)
        self._sim_time_s = sim_t
        if self.log is not None:
            self.log.log_image(png, int(rgb.shape[1]), int(rgb.shape[0]), sim_t)
        report = T.LookReport(camera=str(getattr(frame, "camera", args.camera)), width=int(rgb.shape[1]),
                              height=int(rgb.shape[0]), size_bytes=len(png),
                              visible=[str(v) for v in (getattr(frame, "visible", None) or [])],
                              depth_range_m=depth_range, sim_time_s=sim_t)
        return LookFrame(report, png)

    # ------------------------------------------------------------------------------------------- reset

    async def reset_scene(self, args: T.ResetSceneArgs, trace: CallTrace | None = None) -> T.ResetReport:
        """Rebuild the world. Cancelling the call halts the rebuild (the old world stays, and
        ``trace.partial_result`` says so); a rebuild over its wall-clock budget is refused the same way."""

        def job(token: JobToken) -> T.ResetReport:
            try:
                report = self._reset_on_robot(args, token)
            except ToolRejection as exc:
                if trace is not None:
                    trace.partial_result = exc.failure.model_dump(mode="json")
                raise
            if trace is not None:
                trace.partial_result = report.model_dump(mode="json")
            return report

        report: T.ResetReport = await self._exclusive_job(T.TOOL_RESET_SCENE, args.wait, job, stoppable=True,
                                                          needs_release=True)
        robot = report.robot.model_copy(update={"busy": self._running, "estop_latched": self.estop_latched})
        return report.model_copy(update={"robot": robot})

    def _reset_on_robot(self, args: T.ResetSceneArgs, token: JobToken) -> T.ResetReport:
        from ctm_mcp.robot import ResetCancelledError, RobotError
        from ctm_mcp.robot.scene_spec import SceneSpecError

        if not self._arm_on_robot(token):
            raise failure(T.TOOL_RESET_SCENE, "estop_latched", "reset_scene refused: the emergency stop is latched.")
        scene = args.scene if args.scene is not None else self._scene_text
        seed = args.seed if args.seed is not None else int(self._seed or 0)
        try:
            self.robot.reset(scene, seed, budget_s=self._reset_budget)
            self.gate.reset()         # a new world: the thinking starts over
        except SceneSpecError as exc:
            raise failure(T.TOOL_RESET_SCENE, "invalid_arguments", f"bad scene spec: {exc}",
                          hint="Write the scene as e.g. 'coke on table, sponge on far counter, robot at user'; "
                          "the world was left as it was.") from None
        except ResetCancelledError as exc:
            code = "stopped" if token.cancelled or self.estop_latched else "failed"
            raise failure(T.TOOL_RESET_SCENE, code, f"reset_scene halted: {exc}.",
                          hint="The old world is unchanged (query_scene). Ask for a scene with fewer objects held "
                          "at the start, or call reset_scene again.") from None
        except RobotError as exc:
            raise failure(T.TOOL_RESET_SCENE, "failed", str(exc), hint_key="internal") from None
        self._scene_text = getattr(self.robot, "scene_text", scene)
        self._seed = int(getattr(self.robot, "seed", seed))
        self._end_of_job_sample()
        scene_state = self._scene_cache
        return T.ResetReport(scene=self._scene_text or "", seed=self._seed, sim_time_s=self._sim_time_s,
                             objects=[o.name for o in (scene_state.objects if scene_state else ())],
                             robot=self._summary(scene_state))


__all__ = ["Dispatcher", "ToolRejection", "CallTrace", "LookFrame", "failure", "JOINT_PERIOD_S", "SCENE_PERIOD_S"]
