"""The session log's queue and its writer thread: what makes every ``log_*`` call cheap and safe.

A ``log_*`` call (from the robot thread inside the control step, or from the event loop) only stamps the message
with its log time and appends it to a bounded queue: no encoding, no I/O, no lock held for longer than a
``deque.append``, and no wake-up of the writer. One writer thread (``mcap-log-writer``) takes the queue in
batches on its own tick (a fifth of ``flush_interval_s``: 0.1 s by default), decides what to keep (idle
decimation, the total cap), encodes, writes, flushes and rotates. It is the only thread that touches the MCAP
writer and the file, so nothing there needs a lock. Only a queue a quarter full, :meth:`LogQueue.sync` (and so
``flush`` and ``counts``) and ``close`` wake it before its tick: a wake-up per joint state cost a thread switch
per item, a fifth of the control loop's time on a single CPU.

The queue is bounded in approximate bytes (``queue_max_mb``; an image counts its size, any other message a nominal
8 KB). When it is full, telemetry (joint states, object poses, camera frames) is dropped at once and counted in
:attr:`SessionLog.dropped`; what must not be lost (tool calls, gate decisions, forced samples, metadata) may use a
second allowance of the same size, and only past that waits, at most ``block_timeout_s``, before it too is dropped
and counted. No log call ever waits for the disk.

:class:`LogQueue` is the base of :class:`ctm_mcp.server.log_writer.SessionLog`; the writer thread calls the
session log's ``_process`` for each item, and its part writer's ``_flush_due``, ``_flush_part`` and
``_finalise_part`` and its decimation's ``_release_held`` (:mod:`~ctm_mcp.server.log_parts`,
:mod:`~ctm_mcp.server.log_decimation`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from ctm_mcp.server.log_common import megabytes

_log = logging.getLogger("ctm_mcp.server.mcap_log")

#: Queue cost of a message other than an image (about what a 46-joint JointStateMsg occupies in memory).
NOMINAL_ITEM_BYTES = 8 * 1024

# queue item kinds
_K_MSG, _K_OBJECTS, _K_IMAGE, _K_META, _K_FLUSH, _K_CLOSE = range(6)
# item flags
_F_KEEP = 1  # not telemetry: never dropped for a full queue unless past the second allowance
_F_FLUSH = 2  # flush to the OS right after writing (no log call sets it now: calls flush within the interval)
_F_FORCE = 4  # a forced (full-fidelity) sample: never decimated, never stopped by the total cap


class LogQueue:
    """The bounded queue of log items, the log's clock, and the writer thread that drains the queue."""

    def _init_queue(self, *, queue_max_mb: float, block_timeout_s: float) -> None:
        self._qmax = max(megabytes(queue_max_mb), NOMINAL_ITEM_BYTES)
        self._wake_cost = self._qmax // 4  # a queue past this wakes the writer before its tick
        self._block_timeout_s = max(float(block_timeout_s), 0.0)
        # --- shared with the producers, under self._cv
        self._lock = lock = threading.Lock()
        self._cv = threading.Condition(lock)  # the writer waits on it for work
        self._room = threading.Condition(lock)  # producers wait on it for room, sync() for progress
        self._q: deque[tuple] = deque()
        self._qcost = 0
        self._enqueued = 0
        self._processed = 0
        self._writer_waiting = False
        self._closed = False
        self._dropped = 0
        self._last_call_id = 0
        self._tls = threading.local()  # .depth: this thread is inside a log call (see _guard)
        self._deferred: Callable[[], None] | None = None  # a signal that arrived inside a main-thread log call
        # --- the clock: wall time read once, monotonic offsets after that
        self._start_ns = time.time_ns()
        self._mono0 = time.monotonic_ns()
        self._errors = 0
        self.last_error: str | None = None
        self._thread: threading.Thread | None = None
        self._finished = threading.Event()  # the writer thread has finalised the file (or given up)

    def _start_writer(self) -> None:
        self._thread = threading.Thread(target=self._run, name="mcap-log-writer", daemon=True)
        self._thread.start()

    def next_call_id(self) -> int:
        """A fresh call id (1, 2, 3, ...), thread-safe, for callers that do not number calls themselves."""
        with self._locked():
            self._last_call_id += 1
            return self._last_call_id

    def log_time_ns(self) -> int:
        """The log's clock now: the wall time at start plus the monotonic time elapsed since (ns)."""
        return self._start_ns + (time.monotonic_ns() - self._mono0)

    # ------------------------------------------------------------------------------------------------ lifecycle

    def sync(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything logged before this call is written (not necessarily flushed). False on
        timeout, or if the writer thread is gone."""
        if threading.current_thread() is self._thread:
            return True
        with self._guard():
            with self._cv:
                target = self._enqueued
                if self._processed < target and self._writer_waiting:  # do not wait for its tick
                    self._writer_waiting = False
                    self._cv.notify()
                deadline = time.monotonic() + max(timeout_s, 0.0)
                while self._processed < target:
                    left = deadline - time.monotonic()
                    if left <= 0 or self._thread is None or not self._thread.is_alive():
                        return False
                    self._room.wait(min(left, 0.1))
                return True

    def flush(self, timeout_s: float = 5.0) -> None:
        """Write everything logged so far, close the chunk in progress and hand it to the OS (waits for the writer
        thread, at most ``timeout_s``)."""
        if not self._closed and self._put(_K_FLUSH, None, None, _F_KEEP):
            self.sync(timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Write everything queued, then finalise the file (last chunk, ``session_end`` metadata, summary,
        footer) and close it. Idempotent. New log calls are dropped from the moment it is called.

        Waits up to ``timeout_s`` for the writer thread; if it is stuck (a stalled disk), gives up, leaving the
        file readable but not finalised.
        """
        if self._depth() > 0 and threading.current_thread() is threading.main_thread():
            # called from a signal handler that interrupted this thread's own log call: finish at its end
            self._deferred = self._deferred or self.close
            return
        with self._guard():
            with self._cv:
                if not self._closed:
                    self._closed = True
                    self._q.append((_K_CLOSE, None, None, 0, 0, _F_KEEP, 0))
                    self._enqueued += 1
                    self._cv.notify()
        thread = self._thread
        if thread is None or thread is threading.current_thread():
            return
        if not self._finished.wait(timeout_s):
            _log.error("session log %s: the writer thread is stuck; not finalised", self._path)
            return
        thread.join(timeout=1.0)

    # ------------------------------------------------------------------------------------------------ producers

    # Every log call runs inside _guard. Its per-thread depth counter tells the signal handler (which Python runs in
    # the main thread, between two bytecodes) whether it interrupted a log call of the main thread; if so the
    # handler defers its work to the end of that call, a safe point, instead of deadlocking on the queue's lock or
    # raising in the middle of an append. So a log call never raises, not even for a signal.

    def _depth(self) -> int:
        return getattr(self._tls, "depth", 0)

    @contextmanager
    def _guard(self) -> Iterator[None]:
        tls = self._tls
        tls.depth = getattr(tls, "depth", 0) + 1
        try:
            yield
        finally:
            self._unguard(tls)

    def _unguard(self, tls: threading.local) -> None:
        tls.depth -= 1
        if tls.depth == 0 and self._deferred is not None and threading.current_thread() is threading.main_thread():
            deferred, self._deferred = self._deferred, None
            deferred()

    @contextmanager
    def _locked(self) -> Iterator[None]:
        with self._guard():
            with self._cv:
                yield

    def _put(self, kind: int, a: Any, b: Any, flags: int, cost: int = NOMINAL_ITEM_BYTES) -> bool:
        """Stamp and enqueue one item; False if it was dropped (counted). Never raises, never waits for I/O."""
        tls = self._tls  # _guard, inlined: this runs for every joint state, inside the control step
        tls.depth = getattr(tls, "depth", 0) + 1
        try:
            try:
                with self._lock:  # the Condition's own lock: entered in C, not through Condition.__enter__
                    if self._closed:
                        self._dropped += 1
                        return False
                    if self._qcost + cost > self._qmax and self._qcost > 0:
                        if not flags & _F_KEEP:  # telemetry: dropped at once
                            self._dropped += 1
                            return False
                        if self._qcost + cost > 2 * self._qmax:  # the second allowance is used up too: wait a bit
                            deadline = time.monotonic() + self._block_timeout_s
                            while self._qcost + cost > 2 * self._qmax and self._qcost > 0:
                                left = deadline - time.monotonic()
                                if left <= 0 or self._closed or self._thread is None or not self._thread.is_alive():
                                    self._dropped += 1
                                    return False
                                self._room.wait(left)
                    mono = time.monotonic_ns()  # stamped under the lock: file order is log-time order
                    self._q.append((kind, a, b, self._start_ns + (mono - self._mono0), mono, flags, cost))
                    self._qcost += cost
                    self._enqueued += 1
                    # No wake-up per item: the writer drains the queue on its tick. Waking it for each joint state
                    # cost a thread switch per item (a fifth of the control loop's time on one CPU). Only a queue
                    # filling up (a quarter of its bound) wakes it early.
                    if self._writer_waiting and self._qcost > self._wake_cost:
                        self._writer_waiting = False
                        self._cv.notify()
                    return True
            except Exception as exc:  # pragma: no cover - nothing above raises
                self._count_error(exc)
                return False
        finally:
            self._unguard(tls)

    # ------------------------------------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        cv = self._cv
        tick = max(self._flush_interval_ns / 5e9, 0.01) if self._flush_interval_ns > 0 else 0.5
        try:
            while True:
                with cv:
                    if not self._q:
                        self._writer_waiting = True
                        cv.wait(tick)
                        self._writer_waiting = False
                    batch, self._q = self._q, deque()
                    self._qcost = 0
                    self._room.notify_all()
                closing = self._handle_batch(batch)
                with cv:
                    self._processed += len(batch)
                    self._room.notify_all()
                if closing:
                    self._finish_writing()
                    return
        except BaseException as exc:  # pragma: no cover - a bug in the loop: say so, leave the file readable
            self._count_error(exc)
            _log.exception("session log %s: the writer thread failed", self._path)
        finally:
            self._finished.set()
            with cv:
                self._room.notify_all()

    def _handle_batch(self, batch: Any) -> bool:
        """Write one batch taken off the queue (the writer thread's work per tick); True if it ended with the
        close. A process-backed log (:mod:`~ctm_mcp.server.log_process`) hands the batch to its writer process
        instead; that process calls this same method."""
        closing = False
        try:
            batch = self._prepare(batch)
        except Exception as exc:  # pragma: no cover - _prepare leaves what it cannot read as it was
            self._count_error(exc)
        for item in batch:
            if item[0] == _K_CLOSE:
                closing = True
                break  # nothing is queued after CLOSE
            try:
                self._process(item)
            except Exception as exc:  # disk full, closed stream, ...: count, carry on
                self._count_error(exc)
        if not closing:
            try:
                if self._flush_due(time.monotonic_ns()):
                    self._flush_part()
            except Exception as exc:
                self._count_error(exc)
        return closing

    def _finish_writing(self) -> None:
        """After the close: the held samples, then the last part finalised."""
        try:
            self._release_held()
        except Exception as exc:
            self._count_error(exc)
        self._finalise_part(last=True)

    def _prepare(self, batch: deque[tuple]) -> Any:
        """Read a whole batch before its items are processed one by one (the session log reads its joint states
        together); the items in the same order. Here: the batch as it is."""
        return batch

    def _count_error(self, exc: BaseException) -> None:
        self._errors += 1
        try:
            self.last_error = f"{type(exc).__name__}: {exc}"
        except Exception:
            self.last_error = type(exc).__name__
        _log.warning("session log: %s", self.last_error)


__all__ = ["LogQueue", "NOMINAL_ITEM_BYTES"]
