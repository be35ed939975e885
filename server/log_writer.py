"""The session log's writer: :class:`SessionLog`, one session's MCAP log, and the signal handlers.

The public names are re-exported by :mod:`ctm_mcp.server.mcap_log`, whose docstring is the user's guide; import
them from there.

:class:`SessionLog` is the public face: opening the log, its counters, the ``log_*`` calls and the sinks. What it
is made of lives in one module per concept:

==============================  ==================================================================================
module                          what
==============================  ==================================================================================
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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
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
from ctm_mcp.server.log_joint_states import _ROUNDED_ARRAYS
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


class SessionLog(LogQueue, PartWriter, Decimation):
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

    def counts(self) -> dict[str, int]:
        """Messages written per topic, all parts together (every topic, zero included), once what was logged
        before this call is written (waits for the writer thread at most 1 s)."""
        self.sync(1.0)
        return dict(self._counts)

    def stats(self) -> dict[str, Any]:
        """Counters of the whole session: ``counts``, ``errors``, ``dropped``, ``decimated``, ``suppressed``,
        ``telemetry_stopped``, ``parts``, ``bytes`` (finalised parts plus what the current one holds on disk)."""
        counts = self.counts()
        return {"counts": counts, "errors": self._errors, "dropped": self._dropped, "decimated": self._decimated,
                "suppressed": self._suppressed, "telemetry_stopped": self._telemetry_stopped,
                "parts": len(self._paths), "bytes": self._bytes_done + self._stream.pos}

    # ------------------------------------------------------------------------------------------------ logging

    def log_call(self, record: S.CallRecord) -> None:
        """One tool call on ``/mcp/calls`` (never decimated or stopped by the total cap). It reaches the OS with
        the next chunk flush, within ``flush_interval_s`` (and at ``flush``, ``close`` and the signal handlers):
        a flush per call cost more than the rest of an idle query's round trip."""
        with self._guard():
            try:
                cid = record.call_id if isinstance(record, S.CallRecord) else None
                if isinstance(cid, int) and cid > self._last_call_id:
                    self._last_call_id = cid
            except Exception:
                pass
            self._put(_K_MSG, S.TOPIC_CALLS, record, _F_KEEP)

    def log_gate(self, msg: S.GateMsg) -> None:
        """One gate decision on ``/ctm/gate`` (never decimated or stopped; flushed like a call record)."""
        self._put(_K_MSG, S.TOPIC_GATE, msg, _F_KEEP)

    def log_joint_state(self, msg: S.JointStateMsg | Mapping[str, Any], *, force: bool = False) -> None:
        """One joint state on ``/robot/joint_states``. The caller picks the rate (>= 50 Hz of sim time in motion).

        ``msg``: a :class:`~ctm_mcp.schemas.log.JointStateMsg`, or the mapping of its fields as
        ``KitchenRobot.joint_state_sample()`` returns it (float lists, or with ``arrays=True`` float64 arrays, the
        dispatcher's way; keys that are not fields are ignored): the
        cheap way from inside the control loop. Such a sample is copied into one array here (a few µs, no pydantic
        model; :class:`~ctm_mcp.server.log_encoding.JointSample`) and rounded and encoded on the writer thread
        into the same message; one that does not fit (a None, a string, ragged arrays) is validated there as a
        ``JointStateMsg``.

        While the robot is still (every velocity under ``idle_velocity``) the log keeps one every ``1 / idle_hz``
        of sim time. ``force=True``: a full-fidelity sample (the first state and the end of every job) that is
        always written: never decimated, never stopped by the total cap, kept when the queue is full.
        The message is encoded later, on the writer thread: do not change it after the call.
        """
        if type(msg) is dict:  # read into one array now (see JointSample.of); what does not fit: on the writer
            try:
                sample = JointSample.of(msg, self._producer_names)
                if sample is None:  # validated on the writer as a JointStateMsg, which takes lists, not arrays
                    msg = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in msg.items()}
                else:
                    msg = sample
            except Exception:  # pragma: no cover - JointSample.of raises nothing; a log call never raises
                pass
        self._put(_K_MSG, S.TOPIC_JOINT_STATES, msg, (_F_KEEP | _F_FORCE) if force else 0)

    def log_joint_rows(self, sim_time_s: float | None, names: list[str], values: np.ndarray,
                       base: tuple[float, float, float], *, force: bool = False) -> None:
        """:meth:`log_joint_state` of ``KitchenRobot.joint_state_rows()``'s parts, the dispatcher's way from inside
        the control loop: kept as they are (:meth:`JointSample.of_rows`; do not change the array after the call).
        What does not fit goes the general way, as the mapping of the message's fields."""
        sample = JointSample.of_rows(sim_time_s, names, values, base, self._producer_names)
        if sample is not None:
            self._put(_K_MSG, S.TOPIC_JOINT_STATES, sample, (_F_KEEP | _F_FORCE) if force else 0)
            return
        try:
            msg: Any = {"sim_time_s": sim_time_s, "names": names, **dict(zip(_ROUNDED_ARRAYS, values, strict=True)),
                        "base_x": base[0], "base_y": base[1], "base_yaw": base[2]}
        except Exception:  # not rows at all: the writer validates it, and writes its error record
            msg = {"sim_time_s": sim_time_s, "names": names, "position": values}
        self.log_joint_state(msg, force=force)

    def log_objects(
        self,
        poses: Mapping[str, Any] | S.FrameTransforms,
        sim_time_s: float | None,
        *,
        base_pose: Any = None,
        info: Mapping[str, Mapping[str, Any] | S.ObjectInfo] | None = None,
        base_frame: str = S.ROBOT_BASE_FRAME,
        force: bool = False,
    ) -> None:
        """Object poses as ``foxglove.FrameTransforms`` on ``/scene/objects`` (parent ``world``, child = object
        name, plus ``base_frame`` for the robot base when ``base_pose`` is given), and an ``/scene/objects_info``
        message with the same log time carrying ``sim_time_s`` and each object's kind / location / held_by
        (from ``info``: name -> {kind, location, held_by}; absent fields are null).

        Each pose is MuJoCo-style: ``[x, y, z, qw, qx, qy, qz]`` (or ``[x, y, z]``, or {pos, quat}); see
        :func:`pose_transform`. A pose with a non-finite number is left out and named in ``non_finite_frames``.
        The caller picks the rate (>= 10 Hz of sim time while anything moves); while the robot is still and no
        frame moves, the log keeps one snapshot every ``1 / idle_hz``. ``force=True``: a full-fidelity snapshot
        (the first one and the end of every job), always written, as for :meth:`log_joint_state`.
        The poses are read later, on the writer thread: do not change them after the call.
        """
        try:
            if isinstance(poses, Mapping) and not isinstance(poses, S.FrameTransforms):
                poses = dict(poses)
            if isinstance(info, Mapping):
                info = dict(info)
        except Exception:
            pass
        self._put(_K_OBJECTS, (poses, sim_time_s, base_pose, info, base_frame), None,
                  (_F_KEEP | _F_FORCE) if force else 0)

    def log_image(
        self,
        png_bytes: bytes,
        width: int | None,
        height: int | None,
        sim_time_s: float | None,
        *,
        frame_id: str = S.HEAD_CAMERA_FRAME,
    ) -> None:
        """One camera frame as ``foxglove.CompressedImage`` on ``/camera/head/rgb``, and its size and sim time on
        ``/camera/head/info`` with the same log time.

        ``png_bytes`` is written exactly as given (the encoded frame ``look`` returned: format from its magic,
        png, else jpeg/webp). Anything that is not ``bytes``-like (a raw pixel array, say) is not logged: the pair
        is written with no image data and ``log_error`` saying why, so nothing bigger than the encoded frame
        ever goes in. Camera frames are telemetry: dropped when the queue is full or the total cap is reached.
        """
        if isinstance(png_bytes, (bytes, bytearray, memoryview)):
            try:
                data: bytes | None = bytes(png_bytes)
                err = None
            except Exception as exc:
                data, err = None, f"{type(exc).__name__}: {exc}"
        else:
            data, err = None, f"not an encoded image: {type(png_bytes).__name__} (log the PNG that look returned)"
        cost = NOMINAL_ITEM_BYTES + (len(data) if data else 0)
        self._put(_K_IMAGE, (data, err, width, height, sim_time_s, frame_id), None, 0, cost)

    def log_message(self, topic: str, msg: Any, *, keep: bool = False, cost: int = NOMINAL_ITEM_BYTES) -> None:
        """One message on a registered topic that has no method of its own (the 3D scene's topics), encoded on the
        writer thread like the others (do not change it after the call). ``keep``: not telemetry (never dropped
        for a full queue unless past the second allowance, nor stopped by the total cap); ``cost``: its
        approximate size in the queue.

        A ``msg`` with an ``encode_messages(log_time_ns)`` method decides on the writer thread what it becomes: the
        encoded messages it returns (zero or more) are written on ``topic`` with its log time (what the robot
        thread hands over for ``/robot/links``: the bodies' poses, turned into link frames there)."""
        if topic not in self._topic_models:
            self._count_error(KeyError(f"{topic}: not a topic of this log"))
            return
        self._put(_K_MSG, topic, msg, _F_KEEP if keep else 0, max(int(cost), 1))

    def add_sink(self, sink: Callable[[str, bytes, int], None]) -> None:
        """Also hand every message written to ``sink(topic, data, log_time_ns)``: the exact bytes that go into the
        file, once written (after decimation and the total cap), on the writer thread, in log-time order, in
        batches a writer tick apart (a fifth of ``flush_interval_s``, 0.1 s by default). The live
        Foxglove bridge (:mod:`ctm_mcp.server.foxglove_live`) is one. A sink must not block; what it raises is
        logged (once) and does not stop the log or the sink."""
        self._sinks = [*self._sinks, sink]

    def remove_sink(self, sink: Callable[[str, bytes, int], None]) -> None:
        self._sinks = [s for s in self._sinks if s is not sink]

    def log_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """An extra MCAP Metadata record (values serialised to strings like the ``session`` record)."""
        try:
            strings = S.metadata_to_strings(dict(data or {}))
        except Exception as exc:
            self._count_error(exc)
            return
        self._put(_K_META, str(name), strings, _F_KEEP)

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
