"""The session log: every tool call, gate decision, joint state, object pose and camera frame, in MCAP files.

Usage (the CLI)::

    log = SessionLog.open(Path("runs/logs"), SessionMetadata(seed=0, scene=spec, gate_mode="gate",
                                                             model_hashes=hashes).to_mcap(),
                          max_file_mb=256, max_total_mb=4096, idle_hz=5)
    install_signal_handlers(log)          # main thread, before anyio.run / uvicorn
    try:
        anyio.run(serve, log)
    finally:
        log.close()                       # idempotent; also registered with atexit

The message models and topics are the contract in :mod:`ctm_mcp.schemas.log`. The writer is
:mod:`ctm_mcp.server.log_writer`, the reader :mod:`ctm_mcp.server.log_reader`; this module is their public face.
``open_session_log(log_dir, metadata, writer="process", ...)`` (what the server does) opens the same log with its
encoding and writing in a writer process beside this one (:mod:`ctm_mcp.server.log_process`: off the GIL that the
control loop needs each time ``mj_step`` returns).

Off the control step
--------------------
The ``log_*`` methods are called from the robot thread inside the control loop. They only stamp the message with
its log time and append it to a bounded queue (microseconds; never any I/O, encoding or wait for the disk, and
no wake-up of the writer: it drains the queue on its own tick, a fifth of ``flush_interval_s``). A joint state
given as the robot's sample (a dict of float lists) is copied into one array first; the 3D scene's link frames
are handed over as a copy of the bodies' poses. One writer thread builds the messages, encodes, writes, flushes
and rotates. If the queue ever fills (a stalled disk), telemetry is dropped
and counted in :attr:`SessionLog.dropped`; calls, gate decisions and forced samples get a second allowance and then
wait at most ``block_timeout_s`` (1 s) before being dropped and counted too. :meth:`SessionLog.close` writes
everything queued before finalising, so nothing logged before it is lost.

Log times come from a clock anchored to the wall clock once: ``time.time_ns()`` when the log is opened plus
``time.monotonic_ns()`` since, read when the ``log_*`` call is made. A wall-clock step cannot reorder the log.

Size
----
An episode of the coke task is about 8 MB: joint states at 100 Hz of sim time as JSON are most of it. Three bounds:

* ``max_file_mb`` (``--log-max-mb``, server default 256): past this size the file is finalised and the next part,
  ``session-…-<pid>-part2.mcap``, ``-part3``, ..., is started with the header, schemas, channels and the ``session``
  metadata repeated (plus ``part``, ``first_part``, ``previous_part``); ``session_end`` of a part names the
  ``next_part``. Sequence numbers continue across parts. A part ends up under the cap (its chunk in progress is
  estimated from the last chunk's compression ratio), give or take one message. :func:`session_parts` lists the
  parts of a session, :func:`read_raw_parts` reads them as one.
* ``max_total_mb`` (``--log-total-mb``, server default 4096): once all parts together reach it, **telemetry
  stops** (joint states, object poses, camera frames; counted in :attr:`SessionLog.suppressed`, and a
  ``telemetry_stopped`` metadata record says when). Tool calls, gate decisions and forced samples are still logged:
  they are what ``ctm-mcp-replay --rerun`` and the evaluation need, and a few KB per call. Nothing is deleted: the
  oldest parts hold the session's first calls, without which a re-run is impossible.
* ``idle_hz`` (``--log-idle-hz``, server default 5): while the robot is still (every joint velocity, base included,
  under 1e-2 rad/s or m/s, and no position more than 1e-4 from the last logged sample: what replay does not count
  as motion) joint states are kept at this rate of sim time instead of the full rate, and object snapshots too when,
  besides, no frame moved by more than 1e-6 since the last one logged (so a skipped snapshot holds nothing new).
  The latest skipped sample is written after all as soon as anything else happens (motion, a call, a gate
  decision), so the state just before every event is in the log. Counted in :attr:`SessionLog.decimated`. **Forced samples** are never decimated nor stopped:
  ``log_joint_state(msg, force=True)`` and ``log_objects(..., force=True)`` for the first state and the state at the
  end of every job, the ones a re-run compares against.

Camera frames are logged exactly as ``look`` returned them (the PNG bytes); :meth:`SessionLog.log_image` refuses
anything that is not already encoded bytes.

Durability
----------
Messages are written into MCAP *chunks* (zstd at level 1, else lz4, when available: level 1 is faster than
mcap's default 3 and compresses this JSON as well). A chunk is closed and handed to the OS when it reaches
``chunk_size`` bytes, every ``flush_every`` messages, within ``flush_interval_s`` (0.5 s) of wall time after the
oldest unflushed message was logged (the writer thread sees to this even when nothing else is logged),
``/mcp/calls`` and ``/ctm/gate`` messages included (no flush per call: it cost more than the rest of an idle
query's round trip), and at ``flush()``, ``close()`` and in the signal handlers. Data handed to the OS survives
the process being killed (SIGKILL), so a kill loses at most the last ~0.5 s, calls included. Nothing is fsync'ed: a
power cut can lose more.

A killed process leaves a file without its summary and footer. It is still readable front to back:

* :func:`ctm_mcp.server.replay.read_session` and ``ctm-mcp-replay FILE.mcap`` read it directly and say it was not
  finalised;
* with the ``mcap`` library, read it with a non-seeking reader in file order and stop at the truncation::

      from mcap.reader import NonSeekingReader
      with open(path, "rb") as f:
          try:
              for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                  ...
          except Exception:      # EndOfFile / McapError / a CRC or decompression error at the torn tail
              pass

* to rewrite it as a finalised, indexed file: ``python -m ctm_mcp.server.mcap_log recover IN.mcap OUT.mcap`` (this
  module's :func:`recover`), or with the Go CLI, ``mcap recover IN.mcap -o OUT.mcap``.

SIGINT and SIGTERM finalise the file when :func:`install_signal_handlers` was called; a normal interpreter exit does
through ``atexit``. Logging never raises because of what is logged: content that cannot be encoded is logged as an
error record on its topic (with ``log_error`` saying why), and a log call after ``close()`` is dropped (and
counted).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ctm_mcp.server.log_common import best_compression
from ctm_mcp.server.log_reader import RawSession, read_raw, read_raw_parts, recover, session_parts
from ctm_mcp.server.log_writer import (
    IDLE_POSE_TOLERANCE,
    IDLE_POSITION_TOLERANCE,
    IDLE_VELOCITY,
    SessionLog,
    install_signal_handlers,
    pose_transform,
)
from ctm_mcp.server.log_process import ProcessSessionLog

#: Where a session log is encoded and written: ``thread`` (a thread of this process) or ``process`` (a writer
#: process beside it: :class:`ProcessSessionLog`, the server's default).
WRITERS = ("thread", "process")


def open_session_log(log_dir: Path | str, metadata: Mapping[str, Any] | None = None, *, writer: str = "thread",
                     **options: Any) -> SessionLog:
    """:meth:`SessionLog.open` (``writer="thread"``) or :meth:`ProcessSessionLog.open` (``"process"``), with the
    same options; the same file either way."""
    if writer not in WRITERS:
        raise ValueError(f"writer must be one of {', '.join(WRITERS)}, not {writer!r}")
    return (ProcessSessionLog if writer == "process" else SessionLog).open(log_dir, metadata, **options)


def _main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m ctm_mcp.server.mcap_log", description="Session log tools.")
    sub = parser.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("recover", help="rewrite the readable part of a truncated (killed) log as a finalised one")
    rec.add_argument("src", type=Path)
    rec.add_argument("dst", type=Path)
    args = parser.parse_args(argv)
    raw = read_raw(args.src)
    n = recover(args.src, args.dst)
    state = "was finalised" if raw.finalised else f"was not finalised ({raw.error})"
    print(f"{args.src} {state}; wrote {n} messages to {args.dst}")
    return 0


__all__ = ["SessionLog", "ProcessSessionLog", "open_session_log", "WRITERS", "install_signal_handlers", "pose_transform", "best_compression", "RawSession", "read_raw",
           "read_raw_parts", "recover", "session_parts", "IDLE_VELOCITY", "IDLE_POSITION_TOLERANCE",
           "IDLE_POSE_TOLERANCE"]

if __name__ == "__main__":
    raise SystemExit(_main())
