"""``ctm-mcp-replay``: read a session log back: a summary, a joint-trajectory plot, and a deterministic re-run.

    ctm-mcp-replay runs/logs/session-....mcap                 # summary
    ctm-mcp-replay runs/logs/session-....mcap --plot out.png  # and a plot of the moving joints over sim time
    ctm-mcp-replay runs/logs/session-....mcap --rerun         # rebuild the scene, re-issue the calls, compare

Files left by a killed server (no summary, no footer) are read up to the torn tail; the summary says so.
:func:`read_session` is the reading API the tests and other tools use.
"""

from __future__ import annotations

import argparse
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


#: Failures that mean the call never reached the robot's motion code: a re-run skips them.
_NOT_RUN_ERRORS = frozenset({"busy", "estop_latched", "invalid_arguments", "refused_by_gate", "unknown_target",
                             "not_available", "internal"})
_MOTION_TOOLS = ("move_to", "grasp", "place")


@dataclass
class RerunReport:
    """What :func:`rerun_session` did and how far the result is from the log."""

    calls: int  # calls re-issued
    skipped: int  # calls that did not reach the robot in the recording (refused, invalid, busy, ...)
    differences_m: dict[str, float]  # object -> distance between logged and re-run final positions
    missing: list[str]  # objects in only one of the two

    @property
    def max_difference_m(self) -> float:
        return max(self.differences_m.values(), default=0.0) if not self.missing else math.inf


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
    """Whether the recorded call changed the world, so the re-run must issue it too."""
    tool = call.get("tool")
    if tool not in (*_MOTION_TOOLS, "reset_scene"):
        return False
    result = call.get("result") if isinstance(call.get("result"), dict) else {}
    if call.get("is_error"):
        if tool == "reset_scene":  # a reset that failed left the world as it was; a cancelled one still completed
            return "scene" in result and "seed" in result and "error" not in result
        if result.get("error") in _NOT_RUN_ERRORS:
            return False
        return _motion_report(call) is not None  # ran (stopped, slipped, ...): its report says how far
    return True


def _final_positions(rec: SessionRecording) -> dict[str, list[float]]:
    objects = rec.topic(S.TOPIC_OBJECTS)
    if not objects:
        raise RerunError(f"{rec.path}: no {S.TOPIC_OBJECTS} message to compare with")
    out = {}
    for tf in objects[-1].get("transforms") or []:
        child = tf.get("child_frame_id")
        t = tf.get("translation") or {}
        if child and child != S.ROBOT_BASE_FRAME:
            out[str(child)] = [float(t.get(k) if _num(t.get(k)) else math.nan) for k in ("x", "y", "z")]
    return out


def rerun_session(rec: SessionRecording, *, out: TextIO | None = None) -> RerunReport:
    """Rebuild the recorded scene and seed with ``KitchenRobot``, re-issue the recorded calls that changed the world
    in ``call_id`` order (a motion that was halted is halted again at the same sim time, then damped like the
    server does), and compare the final object positions with the last logged ``/scene/objects``."""
    from ctm_mcp.robot import KitchenRobot, RobotError
    from ctm_mcp.robot.scene_spec import SceneSpecError
    from ctm_mcp.server.dispatch import damp_if_halted

    say = (lambda *a: print(*a, file=out)) if out is not None else (lambda *a: None)
    meta = _session_metadata(rec)
    scene, seed = meta.get("scene"), meta.get("seed")
    if not scene or seed is None:
        raise RerunError(f"{rec.path}: the session metadata has no scene and seed to rebuild")
    try:
        robot = KitchenRobot(scene, int(seed))
    except (SceneSpecError, RobotError, ValueError) as exc:
        raise RerunError(f"cannot rebuild the recorded scene {scene!r} (seed {seed}): {exc}") from None
    halt_at: list[float | None] = [None]

    def halt(r: Any) -> None:
        if halt_at[0] is not None and r.sim_time_s >= halt_at[0] - 1e-9:
            r.request_stop()
            halt_at[0] = None

    robot.add_observer(1e-6, halt)  # every control step
    calls = rec.calls
    issued = skipped = 0
    for call in calls:
        tool, args = call.get("tool"), call.get("arguments") or {}
        if not _reissued(call):
            skipped += tool in (*_MOTION_TOOLS, "reset_scene")
            continue
        issued += 1
        if tool == "reset_scene":  # the result holds the scene and seed as resolved (arguments may leave them out)
            result = call.get("result") or {}
            robot.reset(result.get("scene") or args.get("scene") or robot.scene_text,
                        int(result.get("seed", args.get("seed", robot.seed))))
            say(f"  #{call.get('call_id')} reset_scene -> {robot.scene_text} (seed {robot.seed})")
            continue
        report = _motion_report(call) or {}
        robot.clear_stop()
        halt_at[0] = None
        if report.get("reason") == "stopped":
            duration_s = float(report.get("duration_s") or 0.0)
            if duration_s > 0.0:
                halt_at[0] = robot.sim_time_s + duration_s
            else:  # stopped before its first control step
                robot.request_stop()
        if tool == "move_to":
            outcome = robot.navigate(target=args.get("target"), x=args.get("x"), y=args.get("y"), yaw=args.get("yaw"))
        elif tool == "grasp":
            outcome = robot.grasp(args["object"], args.get("hand", "auto"))
        else:
            outcome = robot.place(args["location"], args.get("hand", "auto"))
        halt_at[0] = None
        damp_if_halted(robot, outcome)
        logged_reason = report.get("reason", "?")
        mark = "" if outcome.reason.value == logged_reason else f"  (logged: {logged_reason})"
        shown = json.dumps(args, separators=(",", ":"))
        say(f"  #{call.get('call_id')} {tool} {shown} -> {outcome.reason.value}{mark}")
    logged = _final_positions(rec)
    now = {name: pose[:3] for name, pose in robot.object_poses().items()}
    diffs = {n: math.dist(logged[n], now[n]) for n in sorted(set(logged) & set(now))}
    missing = sorted(set(logged) ^ set(now))
    return RerunReport(issued, skipped, diffs, missing)


def _session_metadata(rec: SessionRecording) -> dict[str, Any]:
    """The ``session`` metadata with its JSON values decoded."""
    return S.SessionMetadata.from_mcap(rec.session).model_dump()


def rerun(path: Path | str) -> float:
    """Re-run a session log (see :func:`rerun_session`), print what was re-issued and the per-object differences,
    and return the largest difference in final object position (m; ``inf`` if the objects differ). The simulation
    is deterministic, so expect 0 within 1e-6 m."""
    rec = read_session(path)
    print(f"rerun of {rec.path}:")
    report = rerun_session(rec, out=sys.stdout)
    print(f"re-issued {report.calls} calls, skipped {report.skipped} that never reached the robot")
    for name, d in report.differences_m.items():
        print(f"  {name}: {d:.3e} m")
    if report.missing:
        print(f"  objects in only one of log and re-run: {', '.join(report.missing)}")
    return report.max_difference_m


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
                        "the robot, and print the largest difference in final object positions (expect 0)")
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
            score = rerun(args.file)
        except RerunError as exc:
            print(f"ctm-mcp-replay: --rerun: {exc}", file=sys.stderr)
            return 3
        print(f"rerun: largest difference in final object positions: {score:.3e} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
