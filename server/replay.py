"""``ctm-mcp-replay``: read a session log back: a summary, a joint-trajectory plot, and a deterministic re-run.

    ctm-mcp-replay runs/logs/session-....mcap                 # summary
    ctm-mcp-replay runs/logs/session-....mcap --plot out.png  # and a plot of the moving joints over sim time
    ctm-mcp-replay runs/logs/session-....mcap --rerun         # rebuild the scene, re-issue the calls, compare
                                                              # every call's outcome and end state; exit 1 if any differ

Files left by a killed server (no summary, no footer) are read up to the torn tail; the summary says so.
:func:`read_session` is the reading API the tests and other tools use.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from ctm_mcp.schemas import log as S
from ctm_mcp.server.mcap_log import read_raw

# ---------------------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------------------


@dataclass
class LoggedMessage:
    topic: str
    log_time_ns: int
    schema_name: str
    data: dict[str, Any]


@dataclass
class SessionRecording:
    """One session log, decoded. ``messages`` maps each topic to its messages in log-time order."""

    path: Path
    finalised: bool
    error: str | None  # why reading stopped early when not finalised
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # record name -> map (later records win)
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    library: str = ""

    @property
    def session(self) -> dict[str, str]:
        """The ``session`` metadata record (empty if missing)."""
        return self.metadata.get(S.METADATA_SESSION, {})

    def topic(self, name: str) -> list[dict[str, Any]]:
        """The decoded messages of one topic, in log-time order."""
        return [m.data for m in self.messages.get(name, [])]

    def counts(self) -> dict[str, int]:
        """Messages per topic (every topic with a channel, zero included)."""
        return {t: len(self.messages.get(t, [])) for t in sorted(set(self.schemas) | set(self.messages))}

    @property
    def calls(self) -> list[dict[str, Any]]:
        """The ``/mcp/calls`` records, ordered by call id (then log time)."""
        msgs = self.topic(S.TOPIC_CALLS)
        return sorted(msgs, key=lambda d: (d.get("call_id") if isinstance(d.get("call_id"), int) else 1 << 62))

    @property
    def joint_states(self) -> list[dict[str, Any]]:
        return self.topic(S.TOPIC_JOINT_STATES)

    @property
    def gates(self) -> list[dict[str, Any]]:
        return self.topic(S.TOPIC_GATE)

    def gate_by_call(self) -> dict[int, dict[str, Any]]:
        """The gate decision of each call id (the later message wins when one was logged twice)."""
        out: dict[int, dict[str, Any]] = {}
        for g in self.gates:
            cid = g.get("call_id")
            if isinstance(cid, int):
                out[cid] = g
        return out

    @property
    def wall_span_ns(self) -> tuple[int, int] | None:
        times = [m.log_time_ns for msgs in self.messages.values() for m in msgs]
        return (min(times), max(times)) if times else None

    @property
    def sim_span_s(self) -> tuple[float, float] | None:
        times: list[float] = []
        for msgs in self.messages.values():
            for m in msgs:
                t = m.data.get("sim_time_s")
                if isinstance(t, dict):
                    times.extend(v for v in (t.get("start"), t.get("end")) if _num(v))
                elif _num(t):
                    times.append(float(t))
        return (min(times), max(times)) if times else None


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def read_session(path: Path | str) -> SessionRecording:
    """Decode a session log, finalised or left truncated by a killed process (then ``finalised`` is False)."""
    path = Path(path)
    raw = read_raw(path)
    rec = SessionRecording(path=path, finalised=raw.finalised, error=raw.error)
    rec.library = raw.header.library if raw.header else ""
    for m in raw.metadata:
        rec.metadata[m.name] = dict(m.metadata)
    for ch in raw.channels.values():
        schema = raw.schemas.get(ch.schema_id)
        rec.schemas[ch.topic] = schema.name if schema else ""
        rec.messages.setdefault(ch.topic, [])
    for ch, msg in raw.messages:
        try:
            data = json.loads(msg.data)
            if not isinstance(data, dict):
                data = {"value": data}
        except (ValueError, UnicodeDecodeError) as exc:
            data = {"_undecodable": f"{type(exc).__name__}: {exc}", "_size": len(msg.data)}
        rec.messages[ch.topic].append(LoggedMessage(ch.topic, msg.log_time, rec.schemas.get(ch.topic, ""), data))
    for msgs in rec.messages.values():
        msgs.sort(key=lambda m: m.log_time_ns)  # stable: file order within equal times
    return rec


# ---------------------------------------------------------------------------------------------------------------------
# Analysis
# ---------------------------------------------------------------------------------------------------------------------

#: A joint "moves" between two samples when its position changes by more than this (rad) ...
MOTION_POS_EPS = 1e-4
#: ... or its speed exceeds this (rad/s).
MOTION_VEL_EPS = 1e-2


@dataclass
class RateStats:
    samples: int  # samples inside motion
    motion_s: float  # sim seconds of motion covered
    median_hz: float | None
    min_hz: float | None  # 1 / the longest gap during motion

    def describe(self) -> str:
        if self.median_hz is None:
            return "no motion"
        return (f"{self.median_hz:.1f} Hz median, {self.min_hz:.1f} Hz worst gap, "
                f"{self.samples} samples over {self.motion_s:.2f} s of motion (sim time)")


def _max_abs(values: Any) -> float:
    best = 0.0
    for v in values or ():
        if _num(v):
            best = max(best, abs(float(v)))
    return best


def motion_intervals(joint_states: Sequence[dict[str, Any]]) -> list[tuple[int, float, float]]:
    """Consecutive joint-state pairs (index of the first, sim t0, sim t1) during which something moved.

    Pairs whose sim time does not increase (a ``reset_scene``, a duplicate) are skipped.
    """
    out = []
    for i in range(len(joint_states) - 1):
        a, b = joint_states[i], joint_states[i + 1]
        ta, tb = a.get("sim_time_s"), b.get("sim_time_s")
        if not (_num(ta) and _num(tb)) or tb <= ta:
            continue
        pa, pb = a.get("position") or [], b.get("position") or []
        dpos = _max_abs([y - x for x, y in zip(pa, pb) if _num(x) and _num(y)])
        speed = max(_max_abs(a.get("velocity")), _max_abs(b.get("velocity")))
        base_moved = any(
            _num(a.get(k)) and _num(b.get(k)) and abs(b[k] - a[k]) > MOTION_POS_EPS for k in ("base_x", "base_y", "base_yaw")
        )
        if dpos > MOTION_POS_EPS or speed > MOTION_VEL_EPS or base_moved:
            out.append((i, float(ta), float(tb)))
    return out


def joint_state_rate(joint_states: Sequence[dict[str, Any]]) -> RateStats:
    """The joint-state rate in sim Hz while the robot moves."""
    intervals = motion_intervals(joint_states)
    if not intervals:
        return RateStats(0, 0.0, None, None)
    gaps = sorted(t1 - t0 for _, t0, t1 in intervals)
    mid = len(gaps) // 2
    median_gap = gaps[mid] if len(gaps) % 2 else 0.5 * (gaps[mid - 1] + gaps[mid])
    samples = len({i for i, _, _ in intervals} | {i + 1 for i, _, _ in intervals})
    return RateStats(samples, sum(gaps), 1.0 / median_gap, 1.0 / gaps[-1])


def sampled_rate_during(times: Sequence[float], windows: Sequence[tuple[float, float]]) -> RateStats:
    """Rate of a topic with sim times ``times`` inside the motion ``windows`` (e.g. object poses)."""
    if not windows:
        return RateStats(0, 0.0, None, None)
    merged: list[list[float]] = []
    for t0, t1 in sorted(windows):
        if merged and t0 <= merged[-1][1] + 1e-9:
            merged[-1][1] = max(merged[-1][1], t1)
        else:
            merged.append([t0, t1])
    gaps: list[float] = []
    n = 0
    ts = [t for t in times if _num(t)]
    for t0, t1 in merged:
        inside = sorted(t for t in ts if t0 <= t <= t1)
        n += len(inside)
        gaps.extend(b - a for a, b in zip(inside, inside[1:]) if b > a)
    if not gaps:
        return RateStats(n, sum(t1 - t0 for t0, t1 in merged), None, None)
    gaps.sort()
    mid = len(gaps) // 2
    median_gap = gaps[mid] if len(gaps) % 2 else 0.5 * (gaps[mid - 1] + gaps[mid])
    return RateStats(n, sum(t1 - t0 for t0, t1 in merged), 1.0 / median_gap, 1.0 / gaps[-1])


def _short(value: Any, width: int) -> str:
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"), ensure_ascii=False)
    text = text.replace("\n", " ")
    return text if len(text) <= width else text[: max(width - 3, 0)] + "..."


def _fmt_wall(ns: int) -> str:
    import datetime as dt

    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.timezone.utc).isoformat(timespec="milliseconds")


def call_rows(rec: SessionRecording, args_width: int = 48, reason_width: int = 60) -> list[tuple[str, ...]]:
    """The rows of the call table: (id, tool, arguments, outcome, gate, sim duration)."""
    gates = rec.gate_by_call()
    rows = []
    for c in rec.calls:
        cid = c.get("call_id")
        if c.get("is_error"):
            outcome = "error: " + _short(c.get("error") or "(no message)", reason_width)
        elif "_log_error" in c:
            outcome = "?: " + _short(c["_log_error"], reason_width)
        else:
            outcome = "ok"
        g = gates.get(cid) if isinstance(cid, int) else None
        gate = "-"
        if g:
            gate = str(g.get("decision", "?"))
            if _num(g.get("certainty")):
                gate += f" ({g['certainty']:.2f})"
            if g.get("agrees") is False:
                gate += " !"
        sim = c.get("sim_time_s") or {}
        dur = "-"
        if isinstance(sim, dict) and _num(sim.get("start")) and _num(sim.get("end")):
            dur = f"{sim['end'] - sim['start']:.2f}s"
        rows.append((str(cid), str(c.get("tool", "?")), _short(c.get("arguments", {}), args_width), outcome, gate, dur))
    return rows


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max([len(h)] + [len(r[i]) for r in rows]) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return [line(headers), line(["-" * w for w in widths])] + [line(r) for r in rows]


def summarize(rec: SessionRecording, out: TextIO | None = None) -> None:
    """Print the summary of a session: file, metadata, time spans, counts, rates and the call table."""
    out = out or sys.stdout
    p = lambda *a: print(*a, file=out)  # noqa: E731
    size = rec.path.stat().st_size if rec.path.exists() else 0
    p(f"file: {rec.path} ({size} bytes)")
    if rec.finalised:
        p("state: finalised")
    else:
        p(f"state: NOT FINALISED (the writer did not close it, e.g. it was killed); read up to the torn tail"
          f" [{rec.error}]")
    if rec.library:
        p(f"writer: {rec.library}")
    p("session metadata:")
    if not rec.session:
        p("  (none)")
    for k, v in sorted(rec.session.items()):
        p(f"  {k}: {_short(v, 100)}")
    end = rec.metadata.get(S.METADATA_SESSION_END)
    if end:
        p("session end: " + ", ".join(f"{k}={_short(v, 60)}" for k, v in sorted(end.items()) if k != "counts"))
    wall = rec.wall_span_ns
    if wall:
        p(f"wall time: {_fmt_wall(wall[0])} .. {_fmt_wall(wall[1])} ({(wall[1] - wall[0]) / 1e9:.3f} s)")
    else:
        p("wall time: (no messages)")
    sim = rec.sim_span_s
    p(f"sim time: {sim[0]:.3f} .. {sim[1]:.3f} s ({sim[1] - sim[0]:.3f} s)" if sim else "sim time: (none)")
    p("messages per topic:")
    counts = rec.counts()
    tw = max([len(t) for t in counts] + [5])
    if not counts:
        p("  (none: no channel was written before the file ended)")
    for t, n in counts.items():
        p(f"  {t.ljust(tw)}  {n:6d}  {rec.schemas.get(t, '')}")
    js = rec.joint_states
    rate = joint_state_rate(js)
    p(f"joint-state rate during motion: {rate.describe()}")
    windows = [(t0, t1) for _, t0, t1 in motion_intervals(js)]
    obj_times = [m.get("sim_time_s") for m in rec.topic(S.TOPIC_OBJECTS_INFO)]
    orate = sampled_rate_during(obj_times, windows)
    p(f"object-pose rate during motion: {orate.describe()}")
    rows = call_rows(rec)
    p(f"tool calls: {len(rows)}")
    if rows:
        for line in _table(("id", "tool", "arguments", "outcome", "gate", "sim dur"), rows):
            p("  " + line)
    gates = rec.gates
    if gates:
        decisions: dict[str, int] = {}
        for g in gates:
            decisions[str(g.get("decision"))] = decisions.get(str(g.get("decision")), 0) + 1
        known = [g for g in gates if isinstance(g.get("agrees"), bool)]
        line = "gate decisions: " + ", ".join(f"{k}={v}" for k, v in sorted(decisions.items()))
        if known:
            line += f"; prediction agreed with the outcome {sum(g['agrees'] for g in known)}/{len(known)}"
        p(line)


# ---------------------------------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------------------------------


def _continuous_sim_time(js: Sequence[dict[str, Any]]) -> list[float | None]:
    """Sim times made monotonic across resets (each restart continues from where the previous run ended)."""
    out: list[float | None] = []
    offset, last = 0.0, None
    for m in js:
        t = m.get("sim_time_s")
        if not _num(t):
            out.append(None)
            continue
        if last is not None and t + offset < last - 1e-9:
            offset = last - t
        out.append(t + offset)
        last = t + offset
    return out


def plot_session(rec: SessionRecording, out_png: Path | str, *, max_joints: int = 24) -> Path:
    """Plot the positions of the joints that move over sim time, with a labelled marker at each tool call's start.

    Sim time restarts at ``reset_scene``; the x axis then continues across restarts and calls are placed by
    their wall-clock start. Uses the Agg backend (no display needed).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    js = rec.joint_states
    ts = _continuous_sim_time(js)
    names: list[str] = []
    for m in js:
        for n in m.get("names") or []:
            if n not in names:
                names.append(n)
    series: dict[str, tuple[list[float], list[float]]] = {n: ([], []) for n in names}
    for m, t in zip(js, ts):
        if t is None:
            continue
        for n, q in zip(m.get("names") or [], m.get("position") or []):
            if _num(q):
                series[n][0].append(t)
                series[n][1].append(float(q))
    ranges = {n: (max(v) - min(v)) for n, (_, v) in series.items() if v}
    moving = sorted((n for n, r in ranges.items() if r > 1e-3), key=lambda n: -ranges[n])[:max_joints]
    moving.sort(key=names.index)

    fig = Figure(figsize=(12, 6.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for n in moving:
        x, y = series[n]
        ax.plot(x, y, linewidth=1.0, label=n)
    ax.set_xlabel("sim time (s)" + (" (continued across resets)" if _has_reset(js) else ""))
    ax.set_ylabel("joint position (rad)")
    ax.set_title(f"{rec.path.name}: {len(moving)} moving joints" + ("" if rec.finalised else " (not finalised)"))

    # tool-call markers: by sim start time, or by wall start mapped onto the (continuous) sim axis after a reset
    wall_pts = [(m.log_time_ns, t) for m, t in zip(rec.messages.get(S.TOPIC_JOINT_STATES, []), ts) if t is not None]
    reset = _has_reset(js)
    xs = [t for t in ts if t is not None]
    for c in rec.calls:
        sim = c.get("sim_time_s") or {}
        x = sim.get("start") if isinstance(sim, dict) else None
        if (reset or not _num(x)) and wall_pts:
            w = (c.get("wall_time_ns") or {}).get("start")
            x = _interp(w, wall_pts) if _num(w) else None
        if not _num(x):
            continue
        colour = "tab:red" if c.get("is_error") else "0.35"
        ax.axvline(x, color=colour, linestyle="--", linewidth=0.8, alpha=0.8)
        ax.text(x, 1.0, f" {c.get('tool', '?')}#{c.get('call_id', '')}", transform=ax.get_xaxis_transform(),
                rotation=90, va="top", ha="right", fontsize=7, color=colour)
        xs.append(float(x))
    if xs:
        lo, hi = min(xs), max(xs)
        ax.set_xlim(lo - 0.02 * (hi - lo + 1e-6), hi + 0.02 * (hi - lo + 1e-6))
    if moving:
        ax.legend(fontsize=7, ncol=max(1, math.ceil(len(moving) / 12)), loc="upper left", bbox_to_anchor=(1.01, 1.0))
    else:
        ax.text(0.5, 0.5, "no joint motion logged", transform=ax.transAxes, ha="center", va="center")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, format="png")
    return out_png


def _has_reset(js: Sequence[dict[str, Any]]) -> bool:
    last = None
    for m in js:
        t = m.get("sim_time_s")
        if _num(t):
            if last is not None and t < last - 1e-9:
                return True
            last = t
    return False


def _interp(x: float, pts: Sequence[tuple[int, float]]) -> float:
    if x <= pts[0][0]:
        return pts[0][1]
    for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
        if x0 <= x <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return pts[-1][1]


# ---------------------------------------------------------------------------------------------------------------------
# Re-run
# ---------------------------------------------------------------------------------------------------------------------


class RerunError(RuntimeError):
    """The log cannot be re-run (no session metadata, a scene spec the robot cannot build, ...)."""


#: A re-run is exact when every joint position, base coordinate and object position at the end of every re-run call
#: is within this of what the log holds for it (rad or m).
EXACT_TOLERANCE = 1e-6

#: Failures that mean the call never reached the robot's motion code: a re-run skips them (and still compares the
#: state after them with the log where the log has one: a skipped call must not have moved anything).
_NOT_RUN_ERRORS = frozenset({"busy", "estop_latched", "invalid_arguments", "refused_by_gate", "unknown_target",
                             "not_available", "internal"})
_MOTION_TOOLS = ("move_to", "grasp", "place")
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


def _motion_report(call: dict[str, Any]) -> dict[str, Any] | None:
    """The MotionReport a logged motion call produced: the result, or the failure's ``motion`` (stopped, ...)."""
    result = call.get("result")
    if not isinstance(result, dict):
        return None
    if "skill" in result and "reason" in result:
        return result
    motion = result.get("motion")
    return motion if isinstance(motion, dict) else None


def _reissued(call: dict[str, Any]) -> bool:
    """Whether the recorded call reached the robot (and may have changed the world), so the re-run issues it too."""
    tool = call.get("tool")
    if tool not in (*_MOTION_TOOLS, "reset_scene"):
        return False
    result = call.get("result") if isinstance(call.get("result"), dict) else {}
    if call.get("is_error"):
        if tool == "reset_scene":  # a reset that failed or was halted left the world as it was; one whose call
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


class _LoggedStates:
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
        self.resets = sorted(m.log_time_ns for m in records if m.data.get("tool") == "reset_scene")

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


def _compare_state(logged_js: dict[str, Any] | None, logged_objects: dict[str, Any] | None,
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
    from ctm_mcp.robot import KitchenRobot, RobotError
    from ctm_mcp.robot.scene_spec import SceneSpecError
    from ctm_mcp.server.dispatch import Dispatcher
    from ctm_mcp.server.robot_thread import RobotThread

    meta = _session_metadata(rec)
    scene, seed = meta.get("scene"), meta.get("seed")
    if not scene or seed is None:
        raise RerunError(f"{rec.path}: the session metadata has no scene and seed to rebuild")
    if not rec.topic(S.TOPIC_OBJECTS) or not rec.topic(S.TOPIC_JOINT_STATES):
        raise RerunError(f"{rec.path}: no {S.TOPIC_OBJECTS} or {S.TOPIC_JOINT_STATES} message to compare with")
    thread = RobotThread("rerun")
    try:
        try:
            robot = thread.call(KitchenRobot, scene, int(seed))
        except (SceneSpecError, RobotError, ValueError) as exc:
            raise RerunError(f"cannot rebuild the recorded scene {scene!r} (seed {seed}): {exc}") from None
        # No wall-clock budget on rebuilds: a re-run on a loaded machine must not refuse a reset the log holds.
        dispatcher = Dispatcher(robot, thread, scene_text=robot.scene_text, seed=robot.seed, reset_budget_s=None)
        logged = _LoggedStates(rec)

        def state_now() -> tuple[dict[str, Any], dict[str, list[float]]]:
            return robot.joint_state_sample(), robot.object_poses()

        build = None
        js, objects = logged.at_start(robot.sim_time_s)
        if objects is not None:  # the dispatcher logs the objects when it starts; a joint state maybe
            build = _compare_state(js, objects, *thread.call(state_now), joints_required=False)
        checks = []
        jobs = [_wall_span(c) for c in rec.calls if _reissued(c)]
        job_records = [logged.record_time[c.get("call_id")] for c in rec.calls
                       if _reissued(c) and isinstance(logged.record_time.get(c.get("call_id")), int)]
        for call in rec.calls:
            tool = str(call.get("tool"))
            if tool not in (*_MOTION_TOOLS, "reset_scene"):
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
                check.state = _compare_state(js, objects, *thread.call(state_now))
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
    from ctm_mcp.schemas import tools as T
    from ctm_mcp.server.dispatch import ToolRejection

    tool = str(call.get("tool"))
    arguments = call.get("arguments") if isinstance(call.get("arguments"), dict) else {}
    logged_key, logged_words = _outcome_words(call.get("result"), bool(call.get("is_error")))
    check = CallCheck(call.get("call_id"), tool, arguments, _reissued(call), logged_words)
    if not check.rerun:
        return check
    try:
        if tool == "reset_scene":  # the result holds the scene and seed as resolved (arguments may leave them out)
            result = call.get("result") or {}
            args: Any = T.ResetSceneArgs(scene=result.get("scene"), seed=result.get("seed"))
        else:
            args = T.TOOL_ARGS[tool].model_validate(arguments)
    except Exception as exc:
        check.differences.append(f"the logged arguments do not validate: {exc}")
        return check
    trace = dispatcher.begin_call(tool, arguments)
    halt = None
    report = _motion_report(call) or {}
    if tool != "reset_scene" and report.get("reason") == "stopped":
        halt = _halt_time(call)
        if halt is None:  # a log from before halted_at_s: the skill's duration also counts the settling
            halt = thread.call(lambda: robot.sim_time_s) + max(float(report.get("duration_s") or 0.0)
                                                               - REST_SETTLE_S, 0.0)
        thread.call(robot.request_stop_at, halt)
    try:
        if tool == "reset_scene":
            done: Any = await dispatcher.reset_scene(args, trace)
        else:
            done = await dispatcher.motion(trace, tool, args)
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


# ---------------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ctm-mcp-replay",
        description="Summarise a ctm-mcp session log (MCAP): metadata, time spans, message counts, joint-state rate, "
        "and a table of the tool calls. Also reads logs left unfinished by a killed server.",
        epilog="A killed server leaves a file without summary/footer: this tool reads it as far as it is intact. To "
        "rewrite it as a finalised file: python -m ctm_mcp.server.mcap_log recover IN.mcap OUT.mcap (or the Go CLI: "
        "mcap recover IN.mcap -o OUT.mcap). Open logs in Foxglove for the 3D scene, the camera and the plots.",
    )
    parser.add_argument("file", type=Path, metavar="FILE.mcap", help="the session log")
    parser.add_argument("--plot", type=Path, metavar="OUT.png",
                        help="also write a plot of the moving joints' positions over sim time, with tool-call markers")
    parser.add_argument("--rerun", action="store_true",
                        help="rebuild the logged scene and seed, re-issue the logged motion and reset calls through "
                        "the dispatcher (a stopped motion halts at its logged halted_at_s), and compare each call's "
                        "outcome and end state (base, joints, objects) with the log; exit 1 unless all are exact "
                        "(within 1e-6)")
    parser.add_argument("--quiet", action="store_true", help="do not print the summary")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.file.exists():
        print(f"ctm-mcp-replay: {args.file}: no such file", file=sys.stderr)
        return 2
    try:
        rec = read_session(args.file)
    except Exception as exc:  # not an MCAP file at all (bad magic), unreadable
        print(f"ctm-mcp-replay: {args.file}: cannot read: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        summarize(rec)
    if args.plot:
        out = plot_session(rec, args.plot)
        print(f"plot: {out}")
    if args.rerun:
        try:
            report = rerun(args.file)
        except RerunError as exc:
            print(f"ctm-mcp-replay: --rerun: {exc}", file=sys.stderr)
            return 3
        if not report.exact:
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
