"""The deterministic re-run of a session log (``ctm-mcp-replay FILE --rerun``): rebuild the recorded scene and seed,
re-issue the recorded calls that reached the robot, and compare every call's outcome and end state with the log.

:func:`rerun_session` and :func:`rerun` are re-exported by :mod:`ctm_mcp.server.replay`. The robot, the
dispatcher and the SDK-free tool models are imported when a re-run starts, so reading a log stays light.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.vocabulary import MOTION_TOOLS, TOOL_RESET_SCENE, Reason
from ctm_mcp.server.replay_read import SessionRecording, _num, read_session
from ctm_mcp.server.replay_state import LoggedStates, StateDiff, _motion_report, _overlaps, _wall_span, compare_state


class RerunError(RuntimeError):
    """The log cannot be re-run (no session metadata, a scene spec the robot cannot build, ...)."""


#: A re-run is exact when every joint position, base coordinate and object position at the end of every re-run call
#: is within this of what the log holds for it (rad or m).
EXACT_TOLERANCE = 1e-6

#: Failures that mean the call never reached the robot's motion code: a re-run skips them (and still compares the
#: state after them with the log where the log has one: a skipped call must not have moved anything).
_NOT_RUN_ERRORS = frozenset({"busy", "estop_latched", "invalid_arguments", "refused_by_gate", "unknown_target",
                             "not_available", "internal"})


@dataclass
class CallCheck:
    """One logged call in the re-run: what was done with it and how the result compares with the log."""

    call_id: Any
    tool: str
    arguments: dict[str, Any]
    rerun: bool  # re-issued (False: skipped, it never reached the robot in the recording)
    logged: str  # the logged outcome (reason, error code), in words
    outcome: str | None = None  # the re-run's outcome, in words (None when skipped)
    halted_at_s: float | None = None  # where the re-run halted a motion the log says was stopped
    state: StateDiff | None = None  # None: the log holds no end-of-call state for this call
    differences: list[str] = field(default_factory=list)  # every way the re-run differs from the log

    @property
    def exact(self) -> bool:
        return not self.differences

    def describe(self) -> str:
        shown = json.dumps(self.arguments, separators=(",", ":"), ensure_ascii=False)
        return f"#{self.call_id} {self.tool} {shown}"


@dataclass
class RerunReport:
    """What :func:`rerun_session` did and how far the result is from the log."""

    checks: list[CallCheck]
    tolerance: float
    build: StateDiff | None = None  # the rebuilt scene against the first logged state (None: none at that time)

    @property
    def calls(self) -> int:
        """Calls re-issued."""
        return sum(c.rerun for c in self.checks)

    @property
    def skipped(self) -> int:
        """Motion and reset calls that never reached the robot in the recording (refused, invalid, busy, ...)."""
        return sum(not c.rerun for c in self.checks)

    @property
    def compared(self) -> int:
        """Calls whose end state was compared with the log."""
        return sum(c.state is not None for c in self.checks)

    @property
    def mismatches(self) -> list[CallCheck]:
        return [c for c in self.checks if not c.exact]

    @property
    def build_differences(self) -> list[str]:
        return self.build.off(self.tolerance) if self.build is not None else []

    @property
    def exact(self) -> bool:
        """Every re-run outcome as logged, and every compared state within the tolerance."""
        return not self.mismatches and not self.build_differences

    def largest(self) -> tuple[float, float, float]:
        """The largest joint (rad), base and object (m) differences over the build and every compared call."""
        states = [s for s in (self.build, *(c.state for c in self.checks)) if s is not None]
        return (max((s.joint_rad for s in states), default=0.0), max((s.base for s in states), default=0.0),
                max((s.object_m for s in states), default=0.0))


def _reissued(call: dict[str, Any]) -> bool:
    """Whether the recorded call reached the robot (and may have changed the world), so the re-run issues it too."""
    tool = call.get("tool")
    if tool not in (*MOTION_TOOLS, TOOL_RESET_SCENE):
        return False
    result = call.get("result") if isinstance(call.get("result"), dict) else {}
    if call.get("is_error"):
        if tool == TOOL_RESET_SCENE:  # a reset that failed or was halted left the world as it was; one whose call
            # was cancelled after the rebuild had completed holds the rebuilt world's report
            return "scene" in result and "seed" in result and "error" not in result
        if _motion_report(call) is not None:
            return True  # ran (stopped, slipped, ...) or was refused by the robot itself: its report says how
        return isinstance(result.get("error"), str) and result["error"] not in _NOT_RUN_ERRORS  # diverged, failed
    return True


def _outcome_words(result: Any, is_error: bool) -> tuple[tuple[Any, ...], str]:
    """A comparable key of a call's outcome and its words: a motion's success and reason, else the error code (or
    ``ok``); a reset's scene and seed."""
    if not isinstance(result, dict):
        return ("no result",), "no result"
    motion = result if "skill" in result and "reason" in result else result.get("motion")
    if isinstance(motion, dict):
        ok = bool(motion.get("success"))
        return ("motion", ok, motion.get("reason")), f"{motion.get('reason')} ({'success' if ok else 'failure'})"
    if "scene" in result and "seed" in result and "error" not in result:
        return ("reset", result["scene"], result["seed"]), f"reset to {result['scene']!r} (seed {result['seed']})"
    if is_error or "error" in result:
        return ("error", result.get("error")), f"error {result.get('error')}"
    return ("ok",), "ok"


def _halt_time(call: dict[str, Any]) -> float | None:
    """The logged sim time where a stopped motion halted (``halted_at_s``), when it has one."""
    report = _motion_report(call) or {}
    for v in (report.get("halted_at_s"), (report.get("details") or {}).get("halted_at_s")):
        if _num(v):
            return float(v)
    return None


def rerun_session(rec: SessionRecording, *, out: TextIO | None = None,
                  tolerance: float = EXACT_TOLERANCE) -> RerunReport:
    """Rebuild the recorded scene and seed, re-issue the recorded calls that reached the robot in ``call_id`` order
    through a :class:`~ctm_mcp.server.dispatch.Dispatcher` (no log, no gate; the server's own code path from the
    arguments to the report), and after each one compare the outcome and the state (the base pose, every joint
    position, every object position) with what the log holds for the end of that call.

    A motion the log says was stopped (an e-stop or a cancelled call) is halted at the control step where the
    original noticed its stop (the report's ``halted_at_s``; for logs written before it was logged, the start plus
    ``duration_s`` less the settling after the halt), then damped like the server does."""
    import anyio

    say = (lambda *a: print(*a, file=out)) if out is not None else (lambda *a: None)
    return anyio.run(_rerun, rec, say, tolerance)


async def _rerun(rec: SessionRecording, say: Any, tolerance: float) -> RerunReport:
    from ctm_mcp.robot import RobotError, make_robot
    from ctm_mcp.robot.scene_spec import SceneSpecError
    from ctm_mcp.server.dispatch import Dispatcher
    from ctm_mcp.server.robot_thread import RobotThread

    meta = _session_metadata(rec)
    scene, seed, base = meta.get("scene"), meta.get("seed"), meta.get("base") or "planar"
    if not scene or seed is None:
        raise RerunError(f"{rec.path}: the session metadata has no scene and seed to rebuild")
    if not rec.topic(S.TOPIC_OBJECTS) or not rec.topic(S.TOPIC_JOINT_STATES):
        raise RerunError(f"{rec.path}: no {S.TOPIC_OBJECTS} or {S.TOPIC_JOINT_STATES} message to compare with")
    thread = RobotThread("rerun")
    try:
        try:
            robot = thread.call(make_robot, scene, int(seed), str(base))
        except (SceneSpecError, RobotError, ValueError) as exc:
            raise RerunError(f"cannot rebuild the recorded scene {scene!r} (seed {seed}): {exc}") from None
        # No wall-clock budget on rebuilds: a re-run on a loaded machine must not refuse a reset the log holds.
        dispatcher = Dispatcher(robot, thread, scene_text=robot.scene_text, seed=robot.seed, reset_budget_s=None)
        logged = LoggedStates(rec)

        def state_now() -> tuple[dict[str, Any], dict[str, list[float]]]:
            return robot.joint_state_sample(), robot.object_poses()

        build = None
        js, objects = logged.at_start(robot.sim_time_s)
        if objects is not None:  # the dispatcher logs the objects when it starts; a joint state maybe
            build = compare_state(js, objects, *thread.call(state_now), joints_required=False)
        checks = []
        jobs = [_wall_span(c) for c in rec.calls if _reissued(c)]
        job_records = [logged.record_time[c.get("call_id")] for c in rec.calls
                       if _reissued(c) and isinstance(logged.record_time.get(c.get("call_id")), int)]
        for call in rec.calls:
            tool = str(call.get("tool"))
            if tool not in (*MOTION_TOOLS, TOOL_RESET_SCENE):
                continue
            check = await _rerun_call(call, dispatcher, robot, thread)
            if not check.rerun and _overlaps(_wall_span(call), jobs):
                # Refused while another call's motion ran (busy, or right after a cancel): the log's state at
                # its end is that motion half-way, not comparable; that call's own end is compared.
                checks.append(check)
                say(_check_line(check))
                continue
            js, objects = logged.end_of(call, () if check.rerun else job_records)
            if check.rerun or js is not None or objects is not None:
                check.state = compare_state(js, objects, *thread.call(state_now))
                check.differences.extend(check.state.off(tolerance))
            checks.append(check)
            say(_check_line(check))
        return RerunReport(checks, tolerance, build)
    finally:
        thread.shutdown(wait=True)


async def _rerun_call(call: dict[str, Any], dispatcher: Any, robot: Any, thread: Any) -> CallCheck:
    """Re-issue one logged call through ``dispatcher`` (a stopped motion halted at its logged halt time) and
    compare its outcome with the log's."""
    from ctm_mcp.robot.skills.common import REST_SETTLE_S
    from ctm_mcp.robot.tools import motion_tool
    from ctm_mcp.schemas import tools as T
    from ctm_mcp.server.dispatch import ToolRejection

    tool = str(call.get("tool"))
    arguments = call.get("arguments") if isinstance(call.get("arguments"), dict) else {}
    logged_key, logged_words = _outcome_words(call.get("result"), bool(call.get("is_error")))
    check = CallCheck(call.get("call_id"), tool, arguments, _reissued(call), logged_words)
    if not check.rerun:
        return check
    try:
        if tool == TOOL_RESET_SCENE:  # the result holds the scene and seed as resolved (arguments may leave them out)
            result = call.get("result") or {}
            args: Any = T.ResetSceneArgs(scene=result.get("scene"), seed=result.get("seed"))
        else:
            args = motion_tool(tool).parse(arguments)
    except Exception as exc:
        check.differences.append(f"the logged arguments do not validate: {exc}")
        return check
    trace = dispatcher.begin_call(tool, arguments)
    halt = None
    report = _motion_report(call) or {}
    if tool != TOOL_RESET_SCENE and report.get("reason") == Reason.STOPPED:
        halt = _halt_time(call)
        if halt is None:  # a log from before halted_at_s: the skill's duration also counts the settling
            halt = thread.call(lambda: robot.sim_time_s) + max(float(report.get("duration_s") or 0.0)
                                                               - REST_SETTLE_S, 0.0)
        thread.call(robot.request_stop_at, halt)
    try:
        if tool == TOOL_RESET_SCENE:
            done: Any = await dispatcher.reset_scene(args, trace)
        else:
            done = await dispatcher.motion(trace, motion_tool(tool), args)
        result, is_error = done.model_dump(mode="json"), False
    except ToolRejection as exc:
        result, is_error = exc.failure.model_dump(mode="json"), True
    except Exception as exc:  # a bug on the re-run's side: this call cannot be compared
        result, is_error = {"error": f"the re-run raised {type(exc).__name__}: {exc}"}, True
    finally:
        pending = thread.call(lambda: robot.sim.stop_at_s)
        thread.call(robot.request_stop_at, None)
    key, check.outcome = _outcome_words(result, is_error)
    if halt is not None:
        check.halted_at_s = _halt_time({"result": result})
        if pending is not None:
            check.differences.append(f"the logged halt at {halt:.3f} s of sim time was never reached")
    if key != logged_key:
        check.differences.append(f"outcome {check.outcome}, logged {logged_words}")
    return check


def _check_line(c: CallCheck) -> str:
    if not c.rerun:
        head = f"  {c.describe()} -> skipped (logged {c.logged}: it never reached the robot)"
    else:
        halted = f" at {c.halted_at_s:.3f} s" if c.halted_at_s is not None else ""
        head = f"  {c.describe()} -> {c.outcome}{halted}"
    if not c.exact:
        return head + ": DIFFERS: " + "; ".join(c.differences)
    if c.state is None:
        return head
    return head + f": exact (largest difference {c.state.largest:.1e})"


def _session_metadata(rec: SessionRecording) -> dict[str, Any]:
    """The ``session`` metadata with its JSON values decoded."""
    return S.SessionMetadata.from_mcap(rec.session).model_dump()


def rerun(path: Path | str, *, tolerance: float = EXACT_TOLERANCE) -> RerunReport:
    """Re-run a session log (see :func:`rerun_session`), print one line per re-run call and a verdict: ``exact``
    when every outcome is as logged and every compared state within ``tolerance``; else which calls differ, how and
    by how much. The simulation is deterministic: expect exact."""
    rec = read_session(path)
    print(f"rerun of {rec.path}:")
    report = rerun_session(rec, out=sys.stdout, tolerance=tolerance)
    print(f"re-issued {report.calls} calls, skipped {report.skipped} that never reached the robot; compared the "
          f"state after {report.compared} of them with the log")
    j, b, o = report.largest()
    largest = f"joints {j:.3e} rad, base {b:.3e}, objects {o:.3e} m"
    if report.exact:
        print(f"rerun: exact: every outcome as logged, every state within {tolerance:g} of the log "
              f"(largest differences: {largest})")
        return report
    print(f"rerun: NOT EXACT (tolerance {tolerance:g}; largest differences: {largest})")
    if report.build_differences:
        print(f"  the rebuilt scene: {'; '.join(report.build_differences)}")
    for c in report.mismatches:
        print(f"  {c.describe()}: {'; '.join(c.differences)}")
    return report


__all__ = ["RerunError", "EXACT_TOLERANCE", "CallCheck", "RerunReport", "rerun_session", "rerun"]
