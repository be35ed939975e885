"""The session log's writer: :class:`SessionLog`, one session's MCAP log, and the signal handlers.

The public names are re-exported by :mod:`ctm_mcp.server.mcap_log`, whose docstring is the user's guide; import
them from there.

:class:`SessionLog` is the public face: opening the log, its counters and the writing of each item. What it is made
of lives in one module per concept:

==============================  ==================================================================================
module                          what
==============================  ==================================================================================
:mod:`~.log_calls`              the ``log_*`` calls and the sinks: what runs on the caller's thread
:mod:`~.log_queue`              the bounded queue, the log's clock, the writer thread, ``sync`` / ``flush`` /
                                ``close`` (why no log call ever waits for the disk)
:mod:`~.log_parts`              the file in parts: writing, flushing, rotation at ``max_file_mb``, the total cap
:mod:`~.log_decimation`         idle decimation (``idle_hz``) and the held samples
:mod:`~.log_encoding`           the messages a log call becomes and their JSON bytes
:mod:`~.log_signals`            :func:`install_signal_handlers`
==============================  ==================================================================================
"""

from __future__ import annotations

import atexit
import os
import time
import weakref
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType

from ctm_mcp.schemas import log as S
from ctm_mcp.server.log_common import compression_type, iso_utc, package_version
from ctm_mcp.server.log_decimation import IDLE_POSE_TOLERANCE, IDLE_POSITION_TOLERANCE, IDLE_VELOCITY, Decimation
from ctm_mcp.server.log_encoding import (
    PERIODIC_DECIMALS,
    JointSample,
    ObjectSnapshot,
    encode,
    image_messages,
    pose_transform,
)
from ctm_mcp.server.log_calls import LogCalls
from ctm_mcp.server.log_parts import PartWriter, _open_unique
from ctm_mcp.server.log_queue import (
    _F_FLUSH,
    _F_FORCE,
    _F_KEEP,
    _K_FLUSH,
    _K_IMAGE,
    _K_META,
    _K_MSG,
    _K_OBJECTS,
    NOMINAL_ITEM_BYTES,
    LogQueue,
)
from ctm_mcp.server.log_signals import install_signal_handlers

_JOINT_FIELDS = frozenset(S.JointStateMsg.model_fields) - {"timestamp"}
_TELEMETRY_TOPICS = frozenset({S.TOPIC_JOINT_STATES, S.TOPIC_OBJECTS, S.TOPIC_OBJECTS_INFO, S.TOPIC_CAMERA,
                               S.TOPIC_CAMERA_INFO, S.TOPIC_LINKS})


class SessionLog(LogCalls, LogQueue, PartWriter, Decimation):
    """One session's MCAP log (possibly in several parts). Thread-safe; every ``log_*`` method only enqueues,
    returns ``None`` and never raises. Create with :meth:`open`; see :mod:`ctm_mcp.server.mcap_log`."""

    def __init__(
        self,
        path: Path,
        stream: BinaryIO,
        *,
        chunk_size: int,
        compression: CompressionType,
        flush_interval_s: float,
        flush_every: int,
        max_file_mb: float | None = None,
        max_total_mb: float | None = None,
        idle_hz: float | None = None,
        idle_velocity: float = IDLE_VELOCITY,
        queue_max_mb: float = 64.0,
        block_timeout_s: float = 1.0,
        extra_topics: Mapping[str, Any] | None = None,
    ) -> None:
        self._init_queue(queue_max_mb=queue_max_mb, block_timeout_s=block_timeout_s)
        self._init_parts(path, stream, chunk_size=chunk_size, compression=compression,
                         flush_interval_s=flush_interval_s, flush_every=flush_every, max_file_mb=max_file_mb,
                         max_total_mb=max_total_mb, extra_topics=extra_topics)
        self._init_decimation(idle_hz, idle_velocity)
        self._names_cache: list = []  # the last joint name list JointSample.of validated on the writer thread
        self._producer_names: list = []  # ... and in log_joint_state (a list swapped whole: no lock needed)

    # ------------------------------------------------------------------------------------------------ creation

    @classmethod
    def open(
        cls,
        log_dir: Path | str,
        metadata: Mapping[str, Any] | None = None,
        *,
        chunk_size: int = 512 * 1024,
        compression: str | CompressionType | None = "auto",
        flush_interval_s: float = 0.5,
        flush_every: int = 256,
        register_atexit: bool = True,
        max_file_mb: float | None = None,
        max_total_mb: float | None = None,
        idle_hz: float | None = None,
        idle_velocity: float = IDLE_VELOCITY,
        queue_max_mb: float = 64.0,
        block_timeout_s: float = 1.0,
        extra_topics: Mapping[str, Any] | None = None,
    ) -> SessionLog:
        """Create ``log_dir/session-<UTC timestamp>-<pid>.mcap``, write the header, every topic's schema and
        channel and the ``session`` metadata record, and start the writer thread.

        ``metadata`` is the ``session`` record (str -> str; other values are serialised as JSON, e.g. the dict of
        model file hashes). ``package_version``, ``start_wall_time`` (ISO UTC), ``start_wall_time_ns``, ``pid``,
        ``log_format`` and ``part`` are added unless given.

        ``max_file_mb``: rotate to a new part past this size; ``max_total_mb``: stop telemetry once all parts
        together reach it; ``idle_hz``: the rate of joint states and object poses while the robot is still
        (None or 0: each is off, the library's default; the server's defaults are in
        :class:`ctm_mcp.server.config.ServerConfig`). ``queue_max_mb`` and ``block_timeout_s`` bound the queue.
        ``extra_topics``: topic -> model of channels beyond :data:`~ctm_mcp.schemas.log.TOPIC_MODELS` to register
        (e.g. the 3D scene's, :data:`~ctm_mcp.schemas.log.SCENE_TOPIC_MODELS`), written with :meth:`log_message`.
        The writing is done on a thread of this process; :class:`~ctm_mcp.server.log_process.ProcessSessionLog`
        (the server's default) does it in a writer process beside this one, the same file either way.
        """
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        now = time.time_ns()
        path, stream = _open_unique(log_dir, now)
        try:
            self = cls._construct(path, stream, chunk_size=chunk_size, compression=compression_type(compression),
                                  flush_interval_s=flush_interval_s, flush_every=flush_every, max_file_mb=max_file_mb,
                                  max_total_mb=max_total_mb, idle_hz=idle_hz, idle_velocity=idle_velocity,
                                  queue_max_mb=queue_max_mb, block_timeout_s=block_timeout_s,
                                  extra_topics=extra_topics)
            self._begin(metadata, now)
        except BaseException:
            stream.close()
            raise
        if register_atexit:
            atexit.register(_close_ref, weakref.ref(self))
        return self

    @classmethod
    def _construct(cls, path: Path, stream: BinaryIO, **options: Any) -> SessionLog:
        """The log of the file :meth:`open` created (``stream``, open for writing)."""
        return cls(path, stream, **options)

    def _begin(self, metadata: Mapping[str, Any] | None, now: int) -> None:
        self._start_ns = now
        self._mono0 = time.monotonic_ns()
        self._last_flush_mono = self._mono0
        meta = S.metadata_to_strings(dict(metadata or {}))
        meta.setdefault("package_version", package_version())
        meta.setdefault("start_wall_time", iso_utc(now))
        meta.setdefault("start_wall_time_ns", str(now))
        meta.setdefault("pid", str(os.getpid()))
        meta.setdefault("log_format", S.LOG_FORMAT_VERSION)
        self._session_meta = dict(meta)
        for topic in self._topic_models:
            self._counts[topic] = 0
            self._sequence[topic] = 0
        self._start_part({"part": "1"})
        self._start_writer()

    # ------------------------------------------------------------------------------------------------ properties

    @property
    def path(self) -> Path:
        """The file being written (the latest part)."""
        return self._path

    @property
    def paths(self) -> list[Path]:
        """Every part written so far, in order (one path unless the log rotated)."""
        return list(self._paths)

    @property
    def topics(self) -> tuple[str, ...]:
        """Every topic this log has a channel for (``TOPIC_MODELS`` and the ``extra_topics`` it was opened with)."""
        return tuple(self._topic_models)

    @property
    def closed(self) -> bool:
        """:meth:`close` was called (new log calls are dropped; what was queued before is still written)."""
        return self._closed

    @property
    def errors(self) -> int:
        """Messages that could not be encoded (logged as error records) or written."""
        return self._errors

    @property
    def dropped(self) -> int:
        """Log calls not written: made after :meth:`close`, or that found the queue full."""
        return self._dropped

    @property
    def decimated(self) -> int:
        """Messages skipped because the robot was still (``idle_hz``): joint states, and object snapshots (an
        ``/scene/objects`` message and its ``/scene/objects_info``, two each)."""
        return self._decimated

    @property
    def suppressed(self) -> int:
        """Telemetry messages not written because the total cap was reached (``max_total_mb``)."""
        return self._suppressed

    @property
    def telemetry_stopped(self) -> bool:
        """The total cap was reached: only calls, gate decisions and forced samples are logged from now on."""
        return self._telemetry_stopped

    @property
    def compression(self) -> str:
        return {CompressionType.ZSTD: "zstd", CompressionType.LZ4: "lz4"}.get(self._compression, "none")

    def counts(self, timeout_s: float = 5.0) -> dict[str, int]:
        """Messages written per topic, all parts together (every topic, zero included), once what was logged
        before this call is written (waits for the writer at most ``timeout_s``; a writer process that is still
        starting, about 0.7 s on an idle machine, answers once it has started)."""
        self.sync(timeout_s)
        return dict(self._counts)

    def stats(self) -> dict[str, Any]:
        """Counters of the whole session: ``counts``, ``errors``, ``dropped``, ``decimated``, ``suppressed``,
        ``telemetry_stopped``, ``parts``, ``bytes`` (finalised parts plus what the current one holds on disk)."""
        counts = self.counts()
        return {"counts": counts, "errors": self._errors, "dropped": self._dropped, "decimated": self._decimated,
                "suppressed": self._suppressed, "telemetry_stopped": self._telemetry_stopped,
                "parts": len(self._paths), "bytes": self._bytes_done + self._stream.pos}

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"SessionLog({str(self._path)!r}, {state})"

    # ------------------------------------------------------------------------------------------------ writer thread

    def _process(self, item: tuple) -> None:
        kind, a, b, log_ns, mono, flags, _cost = item
        if kind == _K_MSG:
            if a == S.TOPIC_JOINT_STATES:
                if isinstance(b, Mapping):
                    b = self._joint_sample(b, log_ns, mono)
                    if b is None:
                        return
                self._joint_state(b, log_ns, mono, flags)
                return
            if flags & _F_KEEP:
                self._release_held()
            if a in _TELEMETRY_TOPICS and self._telemetry_stopped and not flags & _F_FORCE:
                self._suppressed += 1
                return
            expand = getattr(b, "encode_messages", None)
            if callable(expand):  # decides on this thread what it becomes: zero or more messages on the topic
                for data in expand(log_ns):
                    self._write(a, data, log_ns, mono, flags & _F_FLUSH)
                return
            self._write(a, encode(b, log_ns, self._count_error), log_ns, mono, flags & _F_FLUSH)
        elif kind == _K_OBJECTS:
            snap = ObjectSnapshot.of(a) or ObjectSnapshot.from_models(a, log_ns, self._count_error)
            self._object_snapshot(snap, log_ns, mono, flags)
        elif kind == _K_IMAGE:
            if self._telemetry_stopped:
                self._suppressed += 2
                return
            self._write_image(a, log_ns, mono)
        elif kind == _K_META:
            self._release_held()
            self._writer.add_metadata(a, b)
            self._flush_part()
        elif kind == _K_FLUSH:
            self._release_held()
            self._flush_part()

    def _prepare(self, batch: Any) -> Any:
        """Read the batch's samples together: its joint states rounded and tested for stillness
        (:meth:`JointSample.prepare`), and any message whose type has a ``prepare_batch`` (the link frames'
        :class:`~ctm_mcp.server.foxglove_scene.LinkSample`) handed all of its kind at once."""
        samples: list[JointSample] = []
        others: dict[type, list[Any]] = {}
        for it in batch:
            b = it[2]
            t = type(b)
            if t is JointSample:
                samples.append(b)
            elif it[0] == _K_MSG and hasattr(t, "prepare_batch"):
                others.setdefault(t, []).append(b)
        if samples:
            JointSample.prepare(samples, self._idle_velocity)
        for t, group in others.items():
            try:
                t.prepare_batch(group)
            except Exception as exc:  # each is then read on its own
                self._count_error(exc)
        return batch

    def _joint_sample(self, sample: Mapping[str, Any], log_ns: int, mono: int) -> Any:
        """A joint state logged as a mapping: a :class:`JointSample` (the fast path), else the ``JointStateMsg`` of
        its fields; if it is not one, its error record is written here (never decimated) and None returned."""
        fast = JointSample.of(sample, self._names_cache)
        if fast is not None:
            return fast
        try:
            return S.JointStateMsg(**{k: v for k, v in sample.items() if k in _JOINT_FIELDS})
        except Exception as exc:
            self._count_error(exc)
            self._write(S.TOPIC_JOINT_STATES, encode(sample, log_ns, self._count_error), log_ns, mono, False)
            return None

    def _write_image(self, args: tuple, log_ns: int, mono: int) -> None:
        img, meta = image_messages(args, log_ns, self._count_error)
        self._write(S.TOPIC_CAMERA, encode(img, log_ns, self._count_error), log_ns, mono, False, pair=True)
        self._write(S.TOPIC_CAMERA_INFO, encode(meta, log_ns, self._count_error), log_ns, mono, False)


def _close_ref(ref: weakref.ref[SessionLog]) -> None:
    log = ref()
    if log is not None:
        log.close()


__all__ = ["SessionLog", "install_signal_handlers", "pose_transform", "IDLE_VELOCITY", "IDLE_POSITION_TOLERANCE",
           "IDLE_POSE_TOLERANCE", "PERIODIC_DECIMALS", "NOMINAL_ITEM_BYTES"]
