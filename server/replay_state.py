"""What a session log holds for the end of each call, and how far a re-run's state is from it: the comparison
``ctm-mcp-replay --rerun`` makes after every re-issued call (:mod:`ctm_mcp.server.replay_rerun`).

:class:`StateDiff` is the largest joint, base and object difference at one instant; :class:`LoggedStates` finds the
joint state and object snapshot the dispatcher logged when a call's job ended; :func:`compare_state` compares them
with the robot's state now.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.vocabulary import TOOL_RESET_SCENE
from ctm_mcp.server.replay_read import SessionRecording, _num

_SIM_TIME_MATCH_S = 1e-9  # two logged sim times are the same instant
_BASE_JOINTS = frozenset({"base_x", "base_y", "base_yaw"})  # in the joint arrays too; compared as the base pose


@dataclass
class StateDiff:
    """How far the re-run's state is from the log's at one instant: the largest difference of each kind, and what
    could not be compared (names or objects in only one of the two, a missing sample)."""

    joint_rad: float = 0.0  # largest |dq| over the logged joint positions (the base's planar joints aside)
    joint: str | None = None
    base: float = 0.0  # largest of |dx|, |dy| (m), |dyaw| (rad)
    base_axis: str | None = None
    object_m: float = 0.0  # largest distance between logged and re-run object positions
    object: str | None = None
    problems: list[str] = field(default_factory=list)

    @property
    def largest(self) -> float:
        return max(self.joint_rad, self.base, self.object_m)

    def off(self, tolerance: float) -> list[str]:
        """What is more than ``tolerance`` off, in words, plus what could not be compared."""
        out = list(self.problems)
        if self.joint_rad > tolerance:
            out.append(f"joint {self.joint} off by {self.joint_rad:.3e} rad")
        if self.base > tolerance:
            out.append(f"base {self.base_axis} off by {self.base:.3e} {'rad' if self.base_axis == 'yaw' else 'm'}")
        if self.object_m > tolerance:
            out.append(f"object {self.object} off by {self.object_m:.3e} m")
        return out


def _motion_report(call: dict[str, Any]) -> dict[str, Any] | None:
    """The MotionReport a logged motion call produced: the result, or the failure's ``motion`` (stopped, ...)."""
    result = call.get("result")
    if not isinstance(result, dict):
        return None
    if "skill" in result and "reason" in result:
        return result
    motion = result.get("motion")
    return motion if isinstance(motion, dict) else None


class LoggedStates:
    """The joint states and object snapshots of a log, found by call: the dispatcher logs one of each when a job
    ends, at the sim time the call ended, before the call's own record. The end state of a call is the last one at
    that sim time logged before its record and after the record of the ``reset_scene`` before it (sim time starts
    over at a reset). Log times only order the messages (the writer stamps them in file order); they are not
    compared with the records' wall times."""

    def __init__(self, rec: SessionRecording) -> None:
        self.joints = [(m, float(m.data["sim_time_s"])) for m in rec.messages.get(S.TOPIC_JOINT_STATES, [])
                       if _num(m.data.get("sim_time_s"))]
        infos = rec.messages.get(S.TOPIC_OBJECTS_INFO, [])
        objects = rec.messages.get(S.TOPIC_OBJECTS, [])
        # Each /scene/objects message comes with an /scene/objects_info of the same log time giving its sim time.
        by_time = {m.log_time_ns: m.data.get("sim_time_s") for m in infos}
        if len(infos) == len(objects):
            times = [i.data.get("sim_time_s") for i in infos]
        else:
            times = [by_time.get(m.log_time_ns) for m in objects]
        self.objects = [(o, float(t)) for o, t in zip(objects, times) if _num(t)]
        self.joint_log_times = [m.log_time_ns for m, _ in self.joints]
        self.object_log_times = [m.log_time_ns for m, _ in self.objects]
        records = rec.messages.get(S.TOPIC_CALLS, [])
        self.record_time = {m.data.get("call_id"): m.log_time_ns for m in records}
        self.resets = sorted(m.log_time_ns for m in records if m.data.get("tool") == TOOL_RESET_SCENE)

    def _last(self, lo: int, hi: int, sim_t: float) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """The last joint state and the last object snapshot logged in [lo, hi] (log time) at sim time ``sim_t``."""
        found: list[dict[str, Any] | None] = []
        for items, times in ((self.joints, self.joint_log_times), (self.objects, self.object_log_times)):
            hit = None
            for i in range(bisect.bisect_right(times, hi) - 1, bisect.bisect_left(times, lo) - 1, -1):
                if abs(items[i][1] - sim_t) <= _SIM_TIME_MATCH_S:
                    hit = items[i][0].data
                    break
            found.append(hit)
        return found[0], found[1]

    def end_of(self, call: dict[str, Any], after: Sequence[int] = ()) -> tuple[dict[str, Any] | None,
                                                                            dict[str, Any] | None]:
        """The joint state and object snapshot logged at the end of ``call`` (None where the log has none), logged
        after the log times ``after`` that precede the call's record too (for a call refused without a job of its
        own: the records of the re-run calls, so that it is not given the state another call ended with)."""
        hi = self.record_time.get(call.get("call_id"))
        sim_t = _end_sim_time(call)
        if not isinstance(hi, int) or sim_t is None:
            return None, None
        lo = max((t for t in (*self.resets, *after) if t < hi), default=-1) + 1
        return self._last(lo, hi, sim_t)

    def at_start(self, sim_t: float) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
        """The joint state and object snapshot logged at ``sim_t`` before the first call's record (the built
        scene), where the log has them."""
        return self._last(0, min(self.record_time.values(), default=1 << 62), sim_t)


def _wall_span(call: dict[str, Any]) -> tuple[int, int] | None:
    wall = call.get("wall_time_ns") or {}
    start, end = wall.get("start"), wall.get("end")
    return (start, end) if isinstance(start, int) and isinstance(end, int) else None


def _overlaps(span: tuple[int, int] | None, others: Sequence[tuple[int, int] | None]) -> bool:
    """Whether ``span`` overlaps one of ``others`` (other than itself)."""
    if span is None:
        return True  # unknown: do not compare
    return any(o is not None and o != span and o[0] < span[1] and span[0] < o[1] for o in others)


def _end_sim_time(call: dict[str, Any]) -> float | None:
    """The sim time a call ended at: its report's (written by the job itself), else its record's span."""
    result = call.get("result") if isinstance(call.get("result"), dict) else {}
    report = _motion_report(call) or (result if "scene" in result else {})
    if _num(report.get("sim_time_s")):
        return float(report["sim_time_s"])
    span = call.get("sim_time_s") or {}
    return float(span["end"]) if isinstance(span, dict) and _num(span.get("end")) else None


def _object_positions(frames: dict[str, Any]) -> dict[str, list[float]]:
    out = {}
    for tf in frames.get("transforms") or []:
        child = tf.get("child_frame_id")
        t = tf.get("translation") or {}
        if child and child != S.ROBOT_BASE_FRAME:
            out[str(child)] = [float(t[k]) if _num(t.get(k)) else math.nan for k in ("x", "y", "z")]
    return out


def _distance(a: Sequence[float], b: Sequence[float]) -> float:
    d = math.dist(a, b)
    return d if math.isfinite(d) else math.inf


def _compare_objects(diff: StateDiff, logged: dict[str, Any], now: dict[str, list[float]]) -> None:
    positions = _object_positions(logged)
    for name in sorted(set(positions) ^ set(now)):
        diff.problems.append(f"object {name} only in the {'log' if name in positions else 're-run'}")
    for name in sorted(set(positions) & set(now)):
        d = _distance(positions[name], now[name][:3])
        if diff.object is None or d > diff.object_m:
            diff.object_m, diff.object = d, name


def compare_state(logged_js: dict[str, Any] | None, logged_objects: dict[str, Any] | None,
                   now_js: dict[str, Any], now_objects: dict[str, list[float]], *,
                   joints_required: bool = True) -> StateDiff:
    diff = StateDiff()
    if logged_js is None:
        if joints_required:
            diff.problems.append("the log has no joint state for the end of this call")
    else:
        names, pos = logged_js.get("names") or [], logged_js.get("position") or []
        now = dict(zip(now_js["names"], now_js["position"]))
        if list(names) != list(now_js["names"]) or len(pos) != len(names):
            diff.problems.append("the logged joint names differ from the robot's")
        for name, q in zip(names, pos):
            if name in _BASE_JOINTS:
                continue
            d = abs(q - now[name]) if _num(q) and name in now else math.inf
            if diff.joint is None or d > diff.joint_rad:
                diff.joint_rad, diff.joint = d, name
        for axis in ("x", "y", "yaw"):
            a, b = logged_js.get(f"base_{axis}"), now_js[f"base_{axis}"]
            if not _num(a):
                d = math.inf
            elif axis == "yaw":
                d = abs(math.remainder(a - b, math.tau))
            else:
                d = abs(a - b)
            if diff.base_axis is None or d > diff.base:
                diff.base, diff.base_axis = d, axis
    if logged_objects is None:
        diff.problems.append("the log has no object snapshot for the end of this call")
    else:
        _compare_objects(diff, logged_objects, now_objects)
    return diff


__all__ = ["StateDiff", "LoggedStates", "compare_state"]
