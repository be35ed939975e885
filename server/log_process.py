"""The session log with its writing in a process of its own: :class:`ProcessSessionLog` (``open_session_log(...,
writer="process")`` in :mod:`~ctm_mcp.server.mcap_log`; the server's default).

Why: MuJoCo's ``mj_step`` releases the GIL, and a Python thread that is busy when it returns keeps the control loop
waiting for the GIL until its switch interval ends (a thread spinning in Python stretched a 80 µs step to 5.4 ms
here). The log's writer thread (JSON, MCAP records, zstd) is such a thread: in one process it cost 10–13 % of a
motion's wall time on two cores, about what it cost on one. In a process of its own, that work runs beside the
control loop on another core, and this process keeps only the log calls (the samples copied into the queue, as
before) and the hand-over: each batch the queue's writer thread takes (every 0.1 s) is pickled onto a pipe.

What stays the same: every ``log_*`` call, the queue and its bounds, ``sync``/``flush``/``close``, the counters,
the sinks (the written messages come back with each batch's answer and are handed to them here), rotation and the
caps, and the bytes of the file: the writer process runs the same :class:`~ctm_mcp.server.log_writer.SessionLog`
code on the batches (``_handle_batch``), in the same order. The file is created here (its unique name) and
written there. If this process dies (even by SIGKILL) the writer process reads the end of its pipe and finalises
the file. If the writer process dies, the batches from then on are counted as dropped and as an error (the file
keeps what was written and flushed; ``ctm-mcp-recover`` reads it).

Costs: the writer process starts with the log (about half a second, not waited for) and holds about 60 MB.
"""

from __future__ import annotations

import copyreg
import io
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

from ctm_mcp.schemas import log as S
from ctm_mcp.server.foxglove_scene import LinkStream, stream_by_key
from ctm_mcp.server.log_queue import _K_CLOSE, _K_FLUSH
from ctm_mcp.server.log_writer import SessionLog

_log = logging.getLogger("ctm_mcp.server.mcap_log")

_LEN = struct.Struct("<Q")
#: The counters the writer process keeps (its part writer's and its decimation's) and this process reads: each answer
#: carries them all, under their attribute names, and sets them here.
_MIRRORED = ("_counts", "_decimated", "_suppressed", "_telemetry_stopped")
_PROTOCOL = pickle.HIGHEST_PROTOCOL
#: Seconds the writer process is given to finalise the file after the close.
FINALISE_TIMEOUT_S = 10.0


class _BatchPickler(pickle.Pickler):
    """Pickles a batch, sending each :class:`~ctm_mcp.server.foxglove_scene.LinkStream` in full the first time
    only (its link frames weigh 20 kB) and by its key after that (a per-pickler dispatch table: consulted for
    those objects alone, not for every number)."""

    def __init__(self, file: Any, sent: set) -> None:
        super().__init__(file, protocol=_PROTOCOL)
        self._sent = sent
        self.dispatch_table = {**copyreg.dispatch_table, LinkStream: self._reduce_stream}

    def _reduce_stream(self, stream: LinkStream) -> tuple:
        key = stream.key
        if key in self._sent:
            return stream_by_key, (key,)
        self._sent.add(key)
        return stream.__reduce__()


def _dumps_batch(items: list, sent: set) -> bytes:
    buf = io.BytesIO()
    _BatchPickler(buf, sent).dump(items)
    return buf.getvalue()


def _send_frame(stream: BinaryIO, data: bytes) -> None:
    stream.write(_LEN.pack(len(data)) + data)


def _send(stream: BinaryIO, obj: Any) -> None:
    _send_frame(stream, pickle.dumps(obj, protocol=_PROTOCOL))
    stream.flush()


def _recv_frame(stream: BinaryIO) -> bytes:
    head = stream.read(_LEN.size)
    if len(head) < _LEN.size:
        raise EOFError("the pipe was closed")
    n = _LEN.unpack(head)[0]
    data = stream.read(n)
    if len(data) < n:
        raise EOFError("the pipe was closed mid-message")
    return data


def _recv(stream: BinaryIO) -> Any:
    return pickle.loads(_recv_frame(stream))


class ProcessSessionLog(SessionLog):
    """A :class:`~ctm_mcp.server.log_writer.SessionLog` whose batches are written by a child process
    (``python -m ctm_mcp.server.log_process``). Create with :meth:`open` (as a ``SessionLog``: the file is created
    here, its unique name, and the writer process started to write it, not waited for)."""

    def __init__(self, path: Path, *, chunk_size: int, compression: Any, flush_interval_s: float, flush_every: int,
                 max_file_mb: float | None = None, max_total_mb: float | None = None, idle_hz: float | None = None,
                 idle_velocity: float, queue_max_mb: float = 64.0, block_timeout_s: float = 1.0,
                 extra_topics: Mapping[str, Any] | None = None) -> None:
        self._init_queue(queue_max_mb=queue_max_mb, block_timeout_s=block_timeout_s)
        # What the producers and the readers of this object use of the part writer and the decimation; the child
        # holds the real ones, and each of its answers updates these.
        self._path = path
        self._paths = [path]
        self._compression = compression
        self._flush_interval_ns = int(max(flush_interval_s, 0.0) * 1e9)
        self._topic_models: dict[str, Any] = {**S.TOPIC_MODELS, **dict(extra_topics or {})}
        self._counts: dict[str, int] = {}
        self._sinks: list = []
        self._sink_failed: set[int] = set()
        self._decimated = 0
        self._suppressed = 0
        self._telemetry_stopped = False
        self._bytes = 0
        self._child_errors = 0
        self._producer_names: list = []
        self._options = {
            "chunk_size": int(chunk_size), "compression": compression, "flush_interval_s": float(flush_interval_s),
            "flush_every": int(flush_every), "max_file_mb": max_file_mb, "max_total_mb": max_total_mb,
            "idle_hz": idle_hz, "idle_velocity": float(idle_velocity), "extra_topics": dict(extra_topics or {})}
        self._proc: subprocess.Popen | None = None
        self._child_dead = False
        self._streams_sent: set[tuple[int, int]] = set()  # the link streams the writer process has in full

    @classmethod
    def _construct(cls, path: Path, stream: BinaryIO, **options: Any) -> ProcessSessionLog:
        stream.close()  # created by open() (its unique name, here); the writer process opens it
        return cls(path, **options)

    def _begin(self, metadata: Mapping[str, Any] | None, now: int) -> None:
        self._start_ns = now
        self._mono0 = time.monotonic_ns()
        meta = dict(metadata or {})
        meta.setdefault("pid", str(os.getpid()))  # this process's, not the writer's
        self._counts = dict.fromkeys(self._topic_models, 0)
        env = dict(os.environ)
        # the child imports this package the way this process did (an editable install, a PYTHONPATH, a checkout)
        env["PYTHONPATH"] = os.pathsep.join([p for p in sys.path if p] + [env.get("PYTHONPATH", "")])
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "ctm_mcp.server.log_process"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            env=env, close_fds=True, start_new_session=True)  # its own session: a Ctrl-C here does not reach it
        assert self._proc.stdin is not None and self._proc.stdout is not None
        _send(self._proc.stdin, {"path": str(self._path), "metadata": meta, "now": now, "mono0": self._mono0,
                                 **self._options})
        self._start_writer()

    # ------------------------------------------------------------------------------------------------ readers

    @property
    def errors(self) -> int:
        return self._errors + self._child_errors

    def stats(self) -> dict[str, Any]:
        counts = self.counts()
        return {"counts": counts, "errors": self.errors, "dropped": self._dropped, "decimated": self._decimated,
                "suppressed": self._suppressed, "telemetry_stopped": self._telemetry_stopped,
                "parts": len(self._paths), "bytes": self._bytes}

    @property
    def writer_pid(self) -> int | None:
        """The writer process's pid (None once it has exited)."""
        proc = self._proc
        return proc.pid if proc is not None and proc.poll() is None else None

    # ------------------------------------------------------------------------------------------------ writer thread

    def _handle_batch(self, batch: Any) -> bool:
        items = list(batch)
        closing = any(it[0] == _K_CLOSE for it in items)
        if self._child_dead:
            self._lost(items)
            return closing
        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        try:
            sent = set(self._streams_sent)
            try:
                data = _dumps_batch(items, sent)
            except Exception:
                sent = set(self._streams_sent)
                data = _dumps_batch(self._picklable(items), sent)
            _send_frame(proc.stdin, data)
            _send(proc.stdin, (self._dropped, self._errors, self.last_error, bool(self._sinks)))
            self._streams_sent = sent
            reply = _recv(proc.stdout)
        except (OSError, EOFError, pickle.PickleError, ValueError) as exc:
            self._child_failed(exc, items)
            return closing
        self._apply(reply)
        for topic, data, log_ns in reply.get("sinks") or ():
            self._to_sinks(topic, data, log_ns)
        return closing

    def _picklable(self, items: list[tuple]) -> list[tuple]:
        """The items that pickle; each one that does not is counted as an error (and named in ``last_error``)."""
        out = []
        for it in items:
            try:
                pickle.dumps(it, protocol=_PROTOCOL)
                out.append(it)
            except Exception as exc:
                self._count_error(TypeError(f"a log item could not be handed to the writer process: {exc}"))
        return out

    def _apply(self, reply: Mapping[str, Any]) -> None:
        for name in _MIRRORED:  # the writer's own counters, as its answer has them
            setattr(self, name, reply[name])
        self._child_errors = int(reply["errors"])
        if reply.get("last_error"):
            self.last_error = reply["last_error"]
        self._paths = [Path(p) for p in reply["paths"]]
        self._path = self._paths[-1]
        self._bytes = int(reply["bytes"])

    def _child_failed(self, exc: BaseException, items: list[tuple]) -> None:
        self._child_dead = True
        rc = self._proc.poll() if self._proc is not None else None
        self._count_error(RuntimeError(f"the log's writer process is gone (exit code {rc}): {exc}"))
        _log.error("session log %s: the writer process is gone (exit code %s); what is logged from now on is "
                   "dropped", self._path, rc)
        self._lost(items)

    def _lost(self, items: list[tuple]) -> None:
        self._dropped += sum(1 for it in items if it[0] not in (_K_CLOSE, _K_FLUSH))

    def _finish_writing(self) -> None:
        """The child finalised the file when it read the close; wait for it to exit."""
        proc = self._proc
        if proc is None:
            return
        for stream in (proc.stdin, proc.stdout):
            try:
                if stream is not None:
                    stream.close()
            except OSError:
                pass
        try:
            proc.wait(FINALISE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _log.error("session log %s: the writer process did not exit; killed", self._path)
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------------------------------------------------------------
# The writer process
# ---------------------------------------------------------------------------------------------------------------------


class _ChildLog(SessionLog):
    """The writing half, in the writer process: batches are handed to ``_handle_batch`` by :func:`main`, on its
    main thread; there is no queue thread here."""

    def _start_writer(self) -> None:
        pass


def main() -> int:
    """Read the log's options, then batches, from stdin; answer each batch on stdout with the counters (and the
    messages written, for the sinks). The end of stdin without a close (the parent died) is a close."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the parent closes the log; its end of the pipe is the signal
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing else may write on the answer pipe
    opts = _recv(inp)
    path = Path(opts.pop("path"))
    metadata, now, mono0 = opts.pop("metadata"), opts.pop("now"), opts.pop("mono0")
    log = _ChildLog(path, open(path, "wb"), **opts)
    log._begin(metadata, now)
    log._mono0 = mono0  # the parent's clock (CLOCK_MONOTONIC is the machine's), for the end time and the caps
    log._last_flush_mono = time.monotonic_ns()
    parent_errors = 0
    written: list[tuple[str, bytes, int]] = []

    def collect(topic: str, data: bytes, log_ns: int) -> None:
        written.append((topic, data, log_ns))

    while True:
        try:
            raw = _recv_frame(inp)
            dropped, errors, last_error, want_sinks = _recv(inp)
            try:
                items = pickle.loads(raw)
            except Exception as exc:  # a batch that does not read back: counted, and the log goes on
                log._count_error(exc)
                items = []
        except EOFError:  # the parent is gone: finish what was handed over, finalise
            items, want_sinks = [(_K_CLOSE, None, None, 0, 0, 0, 0)], False
            dropped, errors, last_error = log._dropped, parent_errors, None
        log._dropped = int(dropped)
        log._errors += int(errors) - parent_errors  # the summary's counts are the session's, both halves
        parent_errors = int(errors)
        if last_error and not log.last_error:
            log.last_error = last_error
        log._sinks = [collect] if want_sinks else []
        closing = log._handle_batch(items)
        if closing:
            log._finish_writing()
        reply = {**{name: getattr(log, name) for name in _MIRRORED}, "errors": log._errors - parent_errors,
                 "last_error": log.last_error if log.last_error != last_error else None,
                 "paths": [str(p) for p in log._paths],
                 "bytes": log._bytes_done + (0 if closing else log._stream.pos), "sinks": written if want_sinks else None}
        try:
            _send(out, reply)
        except OSError:  # the parent is gone
            if closing:
                return 0
        written = []
        if closing:
            return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["ProcessSessionLog", "FINALISE_TIMEOUT_S"]
