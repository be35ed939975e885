"""The summary ``ctm-mcp-replay`` prints of a session log: metadata, time spans, message counts, the joint-state and
object-pose rates during motion (sim time), the table of tool calls and the gate's decisions.

:func:`motion_intervals` and the rates are replay's own test of motion, which the log's idle decimation keeps
(:mod:`ctm_mcp.server.log_decimation`). Re-exported by :mod:`ctm_mcp.server.replay`.
"""

from __future__ import annotations

import datetime as dt
import json
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from ctm_mcp.schemas import log as S
from ctm_mcp.server.replay_read import SessionRecording, _num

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
        base_moved = any(_num(a.get(k)) and _num(b.get(k)) and abs(b[k] - a[k]) > MOTION_POS_EPS
                         for k in ("base_x", "base_y", "base_yaw"))
        if dpos > MOTION_POS_EPS or speed > MOTION_VEL_EPS or base_moved:
            out.append((i, float(ta), float(tb)))
    return out


def joint_state_rate(joint_states: Sequence[dict[str, Any]]) -> RateStats:
    """The joint-state rate in sim Hz while the robot moves."""
    intervals = motion_intervals(joint_states)
    if not intervals:
        return RateStats(0, 0.0, None, None)
    gaps = sorted(t1 - t0 for _, t0, t1 in intervals)
    median_gap = statistics.median(gaps)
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
    median_gap = statistics.median(gaps)
    return RateStats(n, sum(t1 - t0 for t0, t1 in merged), 1.0 / median_gap, 1.0 / gaps[-1])


def _short(value: Any, width: int) -> str:
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"), ensure_ascii=False)
    text = text.replace("\n", " ")
    return text if len(text) <= width else text[: max(width - 3, 0)] + "..."


def _fmt_wall(ns: int) -> str:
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


__all__ = ["MOTION_POS_EPS", "MOTION_VEL_EPS", "RateStats", "motion_intervals", "joint_state_rate",
           "sampled_rate_during", "call_rows", "summarize"]
