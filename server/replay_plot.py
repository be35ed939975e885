"""The joint-trajectory plot of a session log (``ctm-mcp-replay FILE --plot OUT.png``): :func:`plot_session`.

Re-exported by :mod:`ctm_mcp.server.replay`. matplotlib is imported when a plot is drawn, not before.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ctm_mcp.schemas import log as S
from ctm_mcp.server.replay_read import SessionRecording, _num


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


__all__ = ["plot_session"]
