"""``ctm-mcp-replay``: read a session log back: a summary, a joint-trajectory plot, and a deterministic re-run.

    ctm-mcp-replay runs/logs/session-....mcap                 # summary
    ctm-mcp-replay runs/logs/session-....mcap --plot out.png  # and a plot of the moving joints over sim time
    ctm-mcp-replay runs/logs/session-....mcap --rerun         # rebuild the scene, re-issue the calls, compare
                                                              # every call's outcome and end state; exit 1 if any differ

Files left by a killed server (no summary, no footer) are read up to the torn tail; the summary says so.
:func:`read_session` is the reading API the tests and other tools use.

This module is the command and the public face; each part is a module of its own, and every name is importable
from here:

============================  ======================================================================================
module                        what
============================  ======================================================================================
:mod:`~.replay_read`          :func:`read_session`: a log (or a killed server's file) as decoded messages
:mod:`~.replay_summary`       :func:`summarize`: metadata, spans, counts, rates during motion, the call table
:mod:`~.replay_plot`          :func:`plot_session`: the moving joints over sim time with the tool calls marked
:mod:`~.replay_state`         what the log holds for the end of each call, and how far a re-run's state is from it
:mod:`~.replay_rerun`         :func:`rerun_session` / :func:`rerun`: the deterministic re-run
============================  ======================================================================================
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from ctm_mcp.server.replay_plot import plot_session
from ctm_mcp.server.replay_read import LoggedMessage, SessionRecording, read_session
from ctm_mcp.server.replay_rerun import (
    EXACT_TOLERANCE,
    CallCheck,
    RerunError,
    RerunReport,
    _halt_time,  # noqa: F401  (the tests read logged halts with it)
    rerun,
    rerun_session,
)
from ctm_mcp.server.replay_state import StateDiff, _motion_report  # noqa: F401  (the tests read logged reports with it)
from ctm_mcp.server.replay_summary import (
    MOTION_POS_EPS,
    MOTION_VEL_EPS,
    RateStats,
    call_rows,
    joint_state_rate,
    motion_intervals,
    sampled_rate_during,
    summarize,
)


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


__all__ = [
    "LoggedMessage", "SessionRecording", "read_session", "MOTION_POS_EPS", "MOTION_VEL_EPS", "RateStats",
    "motion_intervals", "joint_state_rate", "sampled_rate_during", "call_rows", "summarize", "plot_session",
    "RerunError", "EXACT_TOLERANCE", "StateDiff", "CallCheck", "RerunReport", "rerun_session", "rerun",
    "build_parser", "main",
]

if __name__ == "__main__":
    raise SystemExit(main())
