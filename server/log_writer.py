"""The session log's writer: :class:`SessionLog` (a bounded queue and one writer thread) and the signal handlers.

The public names are re-exported by :mod:`ctm_mcp.server.mcap_log`, whose docstring is the user's guide; import
them from there.

Threads
-------
A ``log_*`` call (from the robot thread inside the control step, or from the event loop) only stamps the message
with its log time and appends it to a bounded queue: no encoding, no I/O, no lock held for longer than a
``deque.append``. One writer thread (``mcap-log-writer``) takes the queue in batches, decides what to keep (idle
decimation, the total cap), encodes, writes, flushes and rotates. It is the only thread that touches the MCAP
writer and the file, so nothing there needs a lock.

The queue is bounded in approximate bytes (``queue_max_mb``; an image counts its size, any other message a nominal
8 KB). When it is full, telemetry (joint states, object poses, camera frames) is dropped at once and counted in
:attr:`SessionLog.dropped`; what must not be lost (tool calls, gate decisions, forced samples, metadata) may use a
second allowance of the same size, and only past that waits, at most ``block_timeout_s``, before it too is dropped
and counted. No log call ever waits for the disk.
"""

from __future__ import annotations

import atexit
import datetime as _dt
import logging
import math
import os
import signal
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Literal

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from ctm_mcp.schemas import log as S
from ctm_mcp.server.log_common import compression_type, package_version

_log = logging.getLogger("ctm_mcp.server.mcap_log")

#: Joint velocities (rad/s, and m/s for the base) under this, all of them, mean the robot is still (the same
#: threshold as ``ctm_mcp.server.replay.MOTION_VEL_EPS``).
IDLE_VELOCITY = 1e-2
#: A joint state is decimated only if no position (rad, m; base included) moved by more than this since the last
#: logged one: half of replay's ``MOTION_POS_EPS``, so two logged samples on either side of a skipped run never
#: read as motion to replay, the 1e-6 rounding of periodic samples included (a slow creep is logged before it
#: adds up to what replay counts).
IDLE_POSITION_TOLERANCE = 5e-5
#: An object snapshot is decimated only if no frame in it moved by more than this (m, and quaternion components)
#: since the last logged one: a skipped snapshot holds nothing the last logged one does not.
IDLE_POSE_TOLERANCE = 1e-6
#: Queue cost of a message other than an image (about what a 46-joint JointStateMsg occupies in memory).
NOMINAL_ITEM_BYTES = 8 * 1024

# The MCAP writer never closes a chunk by itself: _write does, at chunk_size, so the size accounting is exact.
_NO_AUTO_CHUNK = 1 << 62

# queue item kinds
_K_MSG, _K_OBJECTS, _K_IMAGE, _K_META, _K_FLUSH, _K_CLOSE = range(6)
# item flags
_F_KEEP = 1  # not telemetry: never dropped for a full queue unless past the second allowance
_F_FLUSH = 2  # flush to the OS right after writing
_F_FORCE = 4  # a forced (full-fidelity) sample: never decimated, never stopped by the total cap

#: Periodic joint states are written rounded to this many decimals (1 µrad, 1 µrad/s, 1 µN m, 1e-6 duty): JSON
#: then carries about 8 characters a number instead of 18, a quarter of the bytes, far below what any joint
#: sensor resolves. Forced samples (the start state and the end of every job, which ``--rerun`` compares to
#: 1e-6) keep full double precision.
PERIODIC_DECIMALS = 6
_ROUNDED_ARRAYS = ("position", "velocity", "torque_command", "torque_filtered", "pwm")


def _rounded_joint_state(msg: Any) -> Any:
    def r(v: Any) -> Any:
        return round(v, PERIODIC_DECIMALS) if isinstance(v, float) and math.isfinite(v) else v

    try:
        update = {k: [r(v) for v in getattr(msg, k)] for k in _ROUNDED_ARRAYS if getattr(msg, k, None)}
        update.update({k: r(getattr(msg, k)) for k in ("base_x", "base_y", "base_yaw") if hasattr(msg, k)})
        return msg.model_copy(update=update)
    except Exception:  # a message of another shape: write it as it is
        return msg


def _utc_stamp(ns: int) -> str:
    t = _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc)
    return t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond:06d}Z"


def _iso(ns: int) -> str:
    return _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc).isoformat()


def _open_unique(log_dir: Path, now_ns: int) -> tuple[Path, BinaryIO]:
    base = f"session-{_utc_stamp(now_ns)}-{os.getpid()}"
    for i in range(1000):
        path = log_dir / (f"{base}.mcap" if i == 0 else f"{base}-{i}.mcap")
        try:
            return path, open(path, "xb")  # 'x': never overwrite, even if two logs open in the same microsecond
        except FileExistsError:
            continue
    raise FileExistsError(f"could not find a free session file name in {log_dir}")


def _open_part(first: Path, n: int) -> tuple[Path, BinaryIO]:
    for i in range(1000):
        path = first.with_name(f"{first.stem}-part{n}{'' if i == 0 else f'-{i}'}{first.suffix}")
        try:
            return path, open(path, "xb")
        except FileExistsError:
            continue
    raise FileExistsError(f"could not find a free name for part {n} of {first}")


class _TrackedStream:
    """A binary stream that knows its own position (bytes written), so the size of a part costs no syscall and a
    pipe works too. What the MCAP writer writes to."""

    def __init__(self, raw: BinaryIO, start: int = 0) -> None:
        self.raw = raw
        self.pos = start

    def write(self, data: bytes) -> int:
        self.raw.write(data)
        self.pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        self.raw.flush()

    def close(self) -> None:
        self.raw.close()


def _floats(values: Any, n: int) -> list[float]:
    """``n`` floats from ``values`` (padded with NaN); never raises."""
    out: list[float] = []
    try:
        for v in values if values is not None else ():
            try:
                out.append(float(v))
            except (TypeError, ValueError):
                out.append(float("nan"))
    except TypeError:
        pass
    return (out + [float("nan")] * n)[:n]


def pose_transform(parent: str, child: str, pose: Any, stamp: S.Time) -> S.FrameTransform:
    """A FrameTransform from a pose given the MuJoCo way.

    ``pose``: 7 numbers ``[x, y, z, qw, qx, qy, qz]`` (a free joint's qpos, or ``xpos`` + ``xquat``), 3 numbers
    ``[x, y, z]`` (identity rotation), a mapping with ``pos`` and ``quat`` (w, x, y, z), or a FrameTransform.
    Missing or malformed numbers become NaN (and such a transform is left out of the log: see
    :meth:`ctm_mcp.schemas.log.FrameTransforms.split_finite`).
    """
    if isinstance(pose, S.FrameTransform):
        return pose.model_copy(update={"parent_frame_id": parent, "child_frame_id": child, "timestamp": stamp})
    if isinstance(pose, Mapping):
        pos = _floats(pose.get("pos", pose.get("position")), 3)
        quat = _floats(pose.get("quat", pose.get("quat_wxyz", (1.0, 0.0, 0.0, 0.0))), 4)
    else:
        vals = _floats(pose, 7)
        try:
            n = len(pose)
        except TypeError:
            n = 0
        pos = vals[:3]
        quat = vals[3:7] if n >= 7 else [1.0, 0.0, 0.0, 0.0]
    w, x, y, z = quat
    return S.FrameTransform(
        timestamp=stamp,
        parent_frame_id=parent,
        child_frame_id=child,
        translation=S.Vector3(x=pos[0], y=pos[1], z=pos[2]),
        rotation=S.Quaternion(x=x, y=y, z=z, w=w),
    )


def _opt_int(v: Any) -> int | None:
    try:
        return None if v is None else int(v)
    except (TypeError, ValueError, OverflowError):
        return None


def _detect_format(data: bytes) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return "png"


def _mb(v: float | None) -> int:
    """Megabytes (MiB) -> bytes; None or <= 0: 0 (no cap)."""
    return int(float(v) * 1024 * 1024) if v is not None and float(v) > 0 else 0


# Models whose fields are all typed (no dict[str, Any]), so model_dump_json() already follows the encoding rules.
_TYPED_MODELS: frozenset[type] = frozenset({S.JointStateMsg, S.ObjectsInfo, S.ImageInfo, S.FrameTransforms,
                                            S.CompressedImage})
_TELEMETRY_TOPICS = frozenset({S.TOPIC_JOINT_STATES, S.TOPIC_OBJECTS, S.TOPIC_OBJECTS_INFO, S.TOPIC_CAMERA,
                               S.TOPIC_CAMERA_INFO, S.TOPIC_LINKS})


class SessionLog:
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
        self._path = path
        self._paths = [path]
        self._stream = _TrackedStream(stream)
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._writer = Writer(self._stream, chunk_size=_NO_AUTO_CHUNK, compression=compression)
        self._flush_interval_ns = int(max(flush_interval_s, 0.0) * 1e9)
        self._flush_every = max(int(flush_every), 1)
        self._max_file = _mb(max_file_mb)
        self._max_total = _mb(max_total_mb)
        self._idle_period_s = 1.0 / float(idle_hz) if idle_hz is not None and float(idle_hz) > 0 else 0.0
        self._idle_velocity = float(idle_velocity)
        self._qmax = max(_mb(queue_max_mb), NOMINAL_ITEM_BYTES)
        self._block_timeout_s = max(float(block_timeout_s), 0.0)
        # --- shared with the producers, under self._cv
        lock = threading.Lock()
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
        # --- the writer thread's own state
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._part_counts: dict[str, int] = {}
        self._session_meta: dict[str, str] = {}
        self._part = 1
        self._bytes_done = 0  # sizes of the finalised parts
        self._pending = 0  # messages since the last flush
        self._pending_bytes = 0  # their encoded size
        self._oldest_pending_mono: int | None = None
        self._last_flush_mono = self._mono0
        self._ratio = 1.0  # compressed / raw bytes of the last chunk flushed (to estimate the part's size)
        self._summary_reserve = 16 * 1024
        self._errors = 0
        self._decimated = 0
        self._suppressed = 0
        self._telemetry_stopped = False
        self._rotation_failed = False
        self._robot_still = False
        self._last_js: tuple | None = None  # (sim time, positions + base, still) of the last logged joint state
        self._last_obj: tuple[float, dict[str, tuple[float, ...]], list[tuple]] | None = None
        self._held_js: tuple | None = None  # the latest skipped joint state: (msg, log_ns, mono)
        self._held_obj: tuple | None = None  # the latest skipped snapshot: (tfs, info, log_ns, mono)
        self.last_error: str | None = None
        self._thread: threading.Thread | None = None
        self._finished = threading.Event()  # the writer thread has finalised the file (or given up)
        self._topic_models: dict[str, Any] = {**S.TOPIC_MODELS, **dict(extra_topics or {})}
        self._sinks: list[Callable[[str, bytes, int], None]] = []  # see add_sink
        self._sink_failed: set[int] = set()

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
        """
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        now = time.time_ns()
        path, stream = _open_unique(log_dir, now)
        try:
            self = cls(path, stream, chunk_size=chunk_size, compression=compression_type(compression),
                       flush_interval_s=flush_interval_s, flush_every=flush_every, max_file_mb=max_file_mb,
                       max_total_mb=max_total_mb, idle_hz=idle_hz, idle_velocity=idle_velocity,
                       queue_max_mb=queue_max_mb, block_timeout_s=block_timeout_s, extra_topics=extra_topics)
            self._begin(metadata, now)
        except BaseException:
            stream.close()
            raise
        if register_atexit:
            atexit.register(_close_ref, weakref.ref(self))
        return self

    def _begin(self, metadata: Mapping[str, Any] | None, now: int) -> None:
        self._start_ns = now
        self._mono0 = time.monotonic_ns()
        self._last_flush_mono = self._mono0
        meta = S.metadata_to_strings(dict(metadata or {}))
        meta.setdefault("package_version", package_version())
        meta.setdefault("start_wall_time", _iso(now))
        meta.setdefault("start_wall_time_ns", str(now))
        meta.setdefault("pid", str(os.getpid()))
        meta.setdefault("log_format", S.LOG_FORMAT_VERSION)
        self._session_meta = dict(meta)
        for topic in self._topic_models:
            self._counts[topic] = 0
            self._sequence[topic] = 0
        self._start_part({"part": "1"})
        self._thread = threading.Thread(target=self._run, name="mcap-log-writer", daemon=True)
        self._thread.start()

    def _start_part(self, extra: Mapping[str, str]) -> None:
        """Header, schemas, channels and the ``session`` record of the part ``self._writer`` writes."""
        w = self._writer
        w.start(profile="", library=f"ctm-mcp/{package_version()}; {LIBRARY_IDENTIFIER}")
        schema_bytes = 0
        for topic, model in self._topic_models.items():
            data = S.json_schema_bytes(model)
            schema_bytes += len(data)
            schema_id = w.register_schema(name=S.schema_name(model), encoding=S.SCHEMA_ENCODING, data=data)
            self._channels[topic] = w.register_channel(
                topic=topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_id
            )
            self._part_counts[topic] = 0
        self._summary_reserve = schema_bytes + 16 * 1024  # the summary repeats the schemas
        w.add_metadata(S.METADATA_SESSION, {**self._session_meta, **extra})
        w.flush()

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

    def next_call_id(self) -> int:
        """A fresh call id (1, 2, 3, ...), thread-safe, for callers that do not number calls themselves."""
        with self._locked():
            self._last_call_id += 1
            return self._last_call_id

    def log_time_ns(self) -> int:
        """The log's clock now: the wall time at start plus the monotonic time elapsed since (ns)."""
        return self._start_ns + (time.monotonic_ns() - self._mono0)

    # ------------------------------------------------------------------------------------------------ logging

    def log_call(self, record: S.CallRecord) -> None:
        """One tool call on ``/mcp/calls`` (flushed to the OS as soon as it is written; never decimated or
        stopped by the total cap)."""
        with self._guard():
            try:
                cid = record.call_id if isinstance(record, S.CallRecord) else None
                if isinstance(cid, int) and cid > self._last_call_id:
                    self._last_call_id = cid
            except Exception:
                pass
            self._put(_K_MSG, S.TOPIC_CALLS, record, _F_KEEP | _F_FLUSH)

    def log_gate(self, msg: S.GateMsg) -> None:
        """One gate decision on ``/ctm/gate`` (flushed as soon as written; never decimated or stopped)."""
        self._put(_K_MSG, S.TOPIC_GATE, msg, _F_KEEP | _F_FLUSH)

    def log_joint_state(self, msg: S.JointStateMsg, *, force: bool = False) -> None:
        """One joint state on ``/robot/joint_states``. The caller picks the rate (>= 50 Hz of sim time in motion).

        While the robot is still (every velocity under ``idle_velocity``) the log keeps one every ``1 / idle_hz``
        of sim time. ``force=True``: a full-fidelity sample (the first state and the end of every job) that is
        always written: never decimated, never stopped by the total cap, kept when the queue is full.
        The message is encoded later, on the writer thread: do not change it after the call.
        """
        self._put(_K_MSG, S.TOPIC_JOINT_STATES, msg, (_F_KEEP | _F_FORCE) if force else 0)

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
        approximate size in the queue."""
        if topic not in self._topic_models:
            self._count_error(KeyError(f"{topic}: not a topic of this log"))
            return
        self._put(_K_MSG, topic, msg, _F_KEEP if keep else 0, max(int(cost), 1))

    def add_sink(self, sink: Callable[[str, bytes, int], None]) -> None:
        """Also hand every message written to ``sink(topic, data, log_time_ns)``: the exact bytes that go into the
        file, once written (after decimation and the total cap), on the writer thread, in log-time order. The live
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

    # ------------------------------------------------------------------------------------------------ lifecycle

    def sync(self, timeout_s: float = 5.0) -> bool:
        """Wait until everything logged before this call is written (not necessarily flushed). False on
        timeout, or if the writer thread is gone."""
        if threading.current_thread() is self._thread:
            return True
        with self._guard():
            with self._cv:
                target = self._enqueued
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

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"SessionLog({str(self._path)!r}, {state})"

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
        with self._guard():
            try:
                with self._cv:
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
                    if self._writer_waiting:
                        self._cv.notify()
                    return True
            except Exception as exc:  # pragma: no cover - nothing above raises
                self._count_error(exc)
                return False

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
                closing = False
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
                with cv:
                    self._processed += len(batch)
                    self._room.notify_all()
                if closing:
                    try:
                        self._release_held()
                    except Exception as exc:
                        self._count_error(exc)
                    self._finalise_part(last=True)
                    return
        except BaseException as exc:  # pragma: no cover - a bug in the loop: say so, leave the file readable
            self._count_error(exc)
            _log.exception("session log %s: the writer thread failed", self._path)
        finally:
            self._finished.set()
            with cv:
                self._room.notify_all()

    def _process(self, item: tuple) -> None:
        kind, a, b, log_ns, mono, flags, _cost = item
        if kind == _K_MSG:
            if a == S.TOPIC_JOINT_STATES:
                self._joint_state(b, log_ns, mono, flags)
                return
            if flags & _F_KEEP:
                self._release_held()
            if a in _TELEMETRY_TOPICS and self._telemetry_stopped and not flags & _F_FORCE:
                self._suppressed += 1
                return
            self._write(a, self._encode(b, log_ns), log_ns, mono, flags & _F_FLUSH)
        elif kind == _K_OBJECTS:
            self._write_objects(a, log_ns, mono, flags)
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

    # --- decimation
    #
    # A joint state is skipped when the robot is still and nothing changed: every velocity under idle_velocity, in
    # it and in the last logged one, every position (base included) within IDLE_POSITION_TOLERANCE of the last
    # logged one, and less than 1 / idle_hz of sim time since. So any two consecutive logged samples with skipped
    # ones between them are still by replay's own test (ctm_mcp.server.replay.motion_intervals): the rates measured
    # during motion are the full rate. The latest skipped sample is *held*: it is written after all as soon as
    # anything else is (a moving or drifting sample, a forced one, a call, a gate decision, a flush, metadata,
    # close), so the state just before any event is in the log even when the caller did not force it. Object
    # snapshots follow the same scheme, with IDLE_POSE_TOLERANCE on every frame.

    def _still(self, msg: Any) -> bool:
        v = getattr(msg, "velocity", None)
        if not v:
            return False
        eps = self._idle_velocity
        for x in v:
            if x is None or not -eps < x < eps:  # NaN compares False: moving
                return False
        return True

    @staticmethod
    def _pose_of(msg: Any) -> tuple[float | None, ...]:
        return (*(getattr(msg, "position", None) or ()), getattr(msg, "base_x", None), getattr(msg, "base_y", None),
                getattr(msg, "base_yaw", None))

    def _joint_state(self, msg: Any, log_ns: int, mono: int, flags: int) -> None:
        force = bool(flags & _F_FORCE)
        still = self._still(msg)
        self._robot_still = still
        last = self._last_js
        unchanged = False
        if still and not force and self._idle_period_s > 0 and last is not None and last[2]:
            pose = self._pose_of(msg)
            tol = IDLE_POSITION_TOLERANCE
            unchanged = len(pose) == len(last[1]) and all(
                (p is None and q is None) or (p is not None and q is not None and abs(p - q) <= tol)
                for p, q in zip(pose, last[1]))
        if unchanged:
            t = getattr(msg, "sim_time_s", None)
            if isinstance(t, float) and 0.0 <= t - last[0] < self._idle_period_s - 1e-6:
                self._decimated += 1
                self._held_js = (msg, log_ns, mono)  # the latest skipped one replaces the one before
                return
            self._held_js = None  # the idle rate's periodic sample: the held one stays skipped
        else:
            self._release_held(objects=False)  # something changed: first the last state before the change
        self._emit_joint_state(msg, log_ns, mono, force, still)

    def _emit_joint_state(self, msg: Any, log_ns: int, mono: int, force: bool, still: bool | None = None) -> None:
        if self._telemetry_stopped and not force:
            self._suppressed += 1
            return
        t = getattr(msg, "sim_time_s", None)
        if isinstance(t, float) and math.isfinite(t):
            self._last_js = (t, self._pose_of(msg), self._still(msg) if still is None else still)
        else:
            self._last_js = None
        if not force:
            msg = _rounded_joint_state(msg)
        self._write(S.TOPIC_JOINT_STATES, self._encode(msg, log_ns), log_ns, mono, False)

    def _release_held(self, *, joints: bool = True, objects: bool = True) -> None:
        """Write the held (skipped) samples after all: the stillness they belonged to has ended."""
        if joints and self._held_js is not None:
            msg, log_ns, mono = self._held_js
            self._held_js = None
            self._decimated -= 1
            self._emit_joint_state(msg, log_ns, mono, False, True)
        if objects and self._held_obj is not None:
            tfs, info, log_ns, mono = self._held_obj
            self._held_obj = None
            self._decimated -= 2
            self._emit_objects(tfs, info, log_ns, mono, False)

    def _objects_verdict(self, tfs: S.FrameTransforms, info: Any, flags: int) -> str:
        """"skip", "periodic" (kept: the idle rate's sample) or "keep" (moving, changed, forced, first)."""
        if flags & _F_FORCE or not self._robot_still or self._idle_period_s <= 0:
            return "keep"
        last = self._last_obj
        if last is None:
            return "keep"
        frames = _frames(tfs)
        objects = _objects(info)
        if (objects != last[2] or frames.keys() != last[1].keys()
                or any(abs(p - q) > IDLE_POSE_TOLERANCE for k, v in frames.items() for p, q in zip(v, last[1][k]))):
            return "keep"
        t = getattr(info, "sim_time_s", None)
        if isinstance(t, float) and 0.0 <= t - last[0] < self._idle_period_s - 1e-6:
            return "skip"
        return "periodic"

    def _emit_objects(self, tfs: S.FrameTransforms, info: Any, log_ns: int, mono: int, force: bool) -> None:
        if self._telemetry_stopped and not force:
            self._suppressed += 2
            return
        t = getattr(info, "sim_time_s", None)
        self._last_obj = (t, _frames(tfs), _objects(info)) if isinstance(t, float) and math.isfinite(t) else None
        self._write(S.TOPIC_OBJECTS, self._encode(tfs, log_ns), log_ns, mono, False, pair=True)
        self._write(S.TOPIC_OBJECTS_INFO, self._encode(info, log_ns), log_ns, mono, False)

    # --- building messages (on the writer thread)

    def _write_objects(self, args: tuple, log_ns: int, mono: int, flags: int) -> None:
        poses, sim_time_s, base_pose, info, base_frame = args
        stamp = S.Time.from_ns(log_ns)
        try:
            if isinstance(poses, S.FrameTransforms):
                tfs = poses.model_copy(deep=True)
                for t in tfs.transforms:
                    t.timestamp = stamp
                names = [t.child_frame_id for t in tfs.transforms if t.child_frame_id != base_frame]
            else:
                names = [str(n) for n in poses]
                tfs = S.FrameTransforms(transforms=[pose_transform(S.WORLD_FRAME, str(n), p, stamp)
                                                    for n, p in poses.items()])
            if base_pose is not None:
                tfs.transforms.append(pose_transform(S.WORLD_FRAME, base_frame, base_pose, stamp))
            tfs, bad = tfs.split_finite()
            objects = []
            for n in names:
                extra = (info or {}).get(n) or {}
                if isinstance(extra, S.ObjectInfo):
                    objects.append(extra.model_copy(update={"name": n}))
                    continue
                if not isinstance(extra, Mapping):
                    extra = {k: getattr(extra, k, None) for k in ("kind", "location", "held_by")}
                objects.append(S.ObjectInfo(
                    name=n,
                    **{k: (None if extra.get(k) is None else str(extra.get(k))) for k in ("kind", "location", "held_by")}
                ))
            info_msg = S.ObjectsInfo(timestamp=stamp, sim_time_s=sim_time_s, objects=objects, non_finite_frames=bad)
        except Exception as exc:  # not poses at all: an empty snapshot saying why, both still valid messages
            self._count_error(exc)
            tfs = S.FrameTransforms(transforms=[])
            info_msg = S.ObjectsInfo(timestamp=stamp, sim_time_s=_finite_or_none(sim_time_s),
                                     log_error=f"{type(exc).__name__}: {exc}"[:2000])
        force = bool(flags & _F_FORCE)
        verdict = self._objects_verdict(tfs, info_msg, flags)
        if verdict == "skip":
            self._decimated += 2  # both messages
            self._held_obj = (tfs, info_msg, log_ns, mono)
            return
        if verdict == "periodic":
            self._held_obj = None  # the idle rate's periodic snapshot: the held one stays skipped
        else:
            self._release_held(joints=False)  # something changed (or forced): first the last snapshot before it
        self._emit_objects(tfs, info_msg, log_ns, mono, force)

    def _write_image(self, args: tuple, log_ns: int, mono: int) -> None:
        data, err, width, height, sim_time_s, frame_id = args
        stamp = S.Time.from_ns(log_ns)
        try:
            if data is None:
                self._count_error(ValueError(err))
            raw = data or b""
            fmt = _detect_format(raw)
            img = S.CompressedImage(timestamp=stamp, frame_id=str(frame_id), data=raw, format=fmt)
            meta = S.ImageInfo(timestamp=stamp, sim_time_s=_finite_or_none(sim_time_s), width=_opt_int(width),
                               height=_opt_int(height), format=fmt, frame_id=str(frame_id), size_bytes=len(raw),
                               log_error=err)
        except Exception as exc:
            self._count_error(exc)
            img = S.CompressedImage(timestamp=stamp, frame_id=S.HEAD_CAMERA_FRAME, data=b"", format="png")
            meta = S.ImageInfo(timestamp=stamp, size_bytes=0, log_error=f"{type(exc).__name__}: {exc}"[:2000])
        self._write(S.TOPIC_CAMERA, self._encode(img, log_ns), log_ns, mono, False, pair=True)
        self._write(S.TOPIC_CAMERA_INFO, self._encode(meta, log_ns), log_ns, mono, False)

    def _encode(self, msg: Any, now: int) -> bytes:
        encode_json = getattr(msg, "encode_json", None)  # a message that encodes itself (the 3D scene's link frames)
        if callable(encode_json):
            try:
                return encode_json()
            except Exception as exc:
                self._count_error(exc)
        if type(msg) in _TYPED_MODELS:  # no free-form fields: pydantic's own JSON (NaN/inf -> null) is enough
            try:
                if getattr(msg, "timestamp", 0) is None:
                    msg = msg.model_copy(update={"timestamp": S.Time.from_ns(now)})
                if type(msg) is S.FrameTransforms:
                    msg = msg.split_finite()[0]
                return msg.model_dump_json(warnings=False).encode("utf-8")
            except Exception:
                pass  # e.g. a model_construct()ed message with odd values: the general path below
        try:
            payload = S.to_jsonable(msg)
            if not isinstance(payload, dict):
                payload = {"value": payload}
            # our own messages have a timestamp field left None: fill it; Foxglove messages keep their exact layout
            if payload.get("timestamp", 0) is None or (isinstance(msg, Mapping) and "timestamp" not in payload):
                payload["timestamp"] = {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000}
            return S.dumps(payload).encode("utf-8")
        except Exception as exc:  # to_jsonable does not raise; this is a last resort
            self._count_error(exc)
            return S.dumps({"timestamp": {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000},
                            "_log_error": f"{type(exc).__name__}: {exc}", "_repr": S._safe_repr(msg)}).encode()

    # --- writing, flushing, rotating

    def _write(self, topic: str, data: bytes, log_ns: int, mono: int, flush: Any, *, pair: bool = False) -> None:
        """Write one message. ``pair``: the first of two that go together (objects + info, image + info): the
        size is checked after the second, so both land in the same part."""
        seq = self._sequence[topic] = self._sequence.get(topic, 0) + 1  # continues across parts
        self._writer.add_message(channel_id=self._channels[topic], log_time=log_ns, publish_time=log_ns, data=data,
                                 sequence=seq)
        self._counts[topic] = self._counts.get(topic, 0) + 1
        self._part_counts[topic] = self._part_counts.get(topic, 0) + 1
        for sink in self._sinks:
            try:
                sink(topic, data, log_ns)
            except Exception as exc:  # a broken sink must not break the log (said once per sink)
                if id(sink) not in self._sink_failed:
                    self._sink_failed.add(id(sink))
                    _log.warning("session log: sink %r failed: %s: %s", sink, type(exc).__name__, exc)
        self._pending += 1
        self._pending_bytes += len(data) + 31  # + the record's framing
        if self._oldest_pending_mono is None:
            self._oldest_pending_mono = mono
        if (flush or self._pending >= self._flush_every or self._pending_bytes >= self._chunk_size
                or self._flush_due(time.monotonic_ns())):
            self._flush_part()
        if (self._max_file or self._max_total) and not pair:
            self._check_size()

    def _flush_due(self, now: int) -> bool:
        """The oldest unflushed message was logged most of ``flush_interval_s`` ago (so it reaches the OS within
        the interval: the writer checks 5 times per interval), and the last flush was not just now (a backlog
        still makes chunks of a useful size)."""
        iv = self._flush_interval_ns
        return (iv > 0 and self._oldest_pending_mono is not None and now - self._oldest_pending_mono >= 0.75 * iv
                and now - self._last_flush_mono >= 0.25 * iv)

    def _flush_part(self) -> None:
        before, raw = self._stream.pos, self._pending_bytes
        self._writer.flush()  # closes the chunk in progress (if it has messages) and flushes the stream
        if raw > 4096:
            self._ratio = min(max((self._stream.pos - before) / raw, 0.02), 1.0)
        self._pending = 0
        self._pending_bytes = 0
        self._oldest_pending_mono = None
        self._last_flush_mono = time.monotonic_ns()

    def _part_size(self) -> int:
        """What the current part will weigh once finalised (its chunk in progress estimated)."""
        return self._stream.pos + int(self._pending_bytes * self._ratio) + self._summary_reserve

    def _check_size(self) -> None:
        size = self._part_size()
        if self._max_total and not self._telemetry_stopped and self._bytes_done + size >= self._max_total:
            self._telemetry_stopped = True
            _log.warning("session log: the total cap (%d bytes) is reached: telemetry stops, calls are still logged",
                         self._max_total)
            self._writer.add_metadata("telemetry_stopped", S.metadata_to_strings({
                "reason": "max_total_mb", "max_total_bytes": self._max_total, "bytes": self._bytes_done + size,
                "wall_time": _iso(self.log_time_ns()), "counts": self._counts}))
            self._flush_part()
        if (self._max_file and not self._rotation_failed and size >= self._max_file
                and sum(self._part_counts.values()) > 0):
            self._rotate()

    def _rotate(self) -> None:
        first = self._paths[0]
        try:
            path, raw = _open_part(first, self._part + 1)
        except OSError as exc:  # keep writing the current part, past its cap
            self._rotation_failed = True
            self._count_error(exc)
            _log.error("session log: cannot open part %d (%s); the current part grows past the cap",
                       self._part + 1, exc)
            return
        old_path = self._path
        self._finalise_part(last=False, next_part=path.name)
        self._part += 1
        self._path = path
        self._paths.append(path)
        self._stream = _TrackedStream(raw)
        self._writer = Writer(self._stream, chunk_size=_NO_AUTO_CHUNK, compression=self._compression)
        self._ratio = 1.0
        self._start_part({"part": str(self._part), "first_part": first.name, "previous_part": old_path.name})
        self._last_flush_mono = time.monotonic_ns()

    def _finalise_part(self, *, last: bool, next_part: str | None = None) -> None:
        """``session_end`` metadata, summary and footer of the current part; close its file."""
        stream = self._stream
        try:
            end = self.log_time_ns()
            summary: dict[str, Any] = {
                "end_wall_time": _iso(end),
                "end_wall_time_ns": str(end),
                "duration_s": f"{(end - self._start_ns) / 1e9:.3f}",
                "counts": self._part_counts,
                "errors": str(self._errors),
                "dropped": str(self._dropped),
                "decimated": str(self._decimated),
                "suppressed": str(self._suppressed),
                "part": str(self._part),
            }
            if self._part > 1 or next_part is not None:
                summary["session_counts"] = self._counts
            if next_part is not None:
                summary["next_part"] = next_part
            if self._telemetry_stopped:
                summary["telemetry_stopped"] = "true"
            if self.last_error:
                summary["last_error"] = self.last_error
            self._writer.add_metadata(S.METADATA_SESSION_END, S.metadata_to_strings(summary))
            self._writer.finish()
            stream.flush()
        except Exception as exc:
            self._count_error(exc)
            _log.exception("session log %s: finalising failed", self._path)
        finally:
            self._bytes_done += stream.pos
            stream.pos = 0  # counted in _bytes_done now
            self._pending = 0
            self._pending_bytes = 0
            self._oldest_pending_mono = None
            try:
                stream.close()
            except Exception:
                pass

    def _count_error(self, exc: BaseException) -> None:
        self._errors += 1
        try:
            self.last_error = f"{type(exc).__name__}: {exc}"
        except Exception:
            self.last_error = type(exc).__name__
        _log.warning("session log: %s", self.last_error)


def _frames(tfs: S.FrameTransforms) -> dict[str, tuple[float, ...]]:
    return {t.child_frame_id: (t.translation.x, t.translation.y, t.translation.z, t.rotation.x, t.rotation.y,
                               t.rotation.z, t.rotation.w) for t in tfs.transforms}


def _objects(info: Any) -> list[tuple]:
    return [(o.name, o.kind, o.location, o.held_by) for o in getattr(info, "objects", None) or ()]


def _finite_or_none(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _close_ref(ref: weakref.ref[SessionLog]) -> None:
    log = ref()
    if log is not None:
        log.close()


# ---------------------------------------------------------------------------------------------------------------------
# Signals
# ---------------------------------------------------------------------------------------------------------------------


def install_signal_handlers(
    log: SessionLog,
    signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
    *,
    default_action: Literal["kill", "exit"] = "kill",
) -> Callable[[], None]:
    """Make SIGINT and SIGTERM finalise ``log`` first (everything queued is written), then let the signal do what
    it would have done.

    Call it from the main thread (Python's rule for ``signal.signal``) before starting the event loop; only the CLI
    should (importing this module installs nothing). On a signal the handler closes the log, then:

    * if the signal had a Python handler before (SIGINT's default raises ``KeyboardInterrupt``, which asyncio and
      anyio unwind normally, ``finally`` blocks included), it calls that handler;
    * if it had the OS default (SIGTERM): ``default_action="kill"`` restores the default and re-sends the signal,
      so the process dies by it as it would have (exit status -15 / 143), without running ``finally`` blocks or
      atexit; ``"exit"`` raises ``SystemExit(128 + signum)`` instead (note: raised inside an anyio task group it
      arrives wrapped in a ``BaseExceptionGroup``);
    * signals that were ignored stay ignored (not installed).

    If the signal lands while the main thread is inside a log call (the event loop logging a call), handling waits
    for the end of that call. A server that later installs its own handlers for these signals (uvicorn does)
    replaces these: then close the log in a ``finally`` after the server returns. Returns a function restoring the
    previous handlers.
    """
    if default_action not in ("kill", "exit"):
        raise ValueError("default_action must be 'kill' or 'exit'")
    previous: dict[int, Any] = {}

    def finish(signum: int, frame: Any) -> None:
        log.close()
        prev = previous.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif default_action == "exit":
            raise SystemExit(128 + int(signum))
        else:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)

    def handler(signum: int, frame: Any) -> None:
        if log._depth() > 0:  # the main thread was inside a log call: finish at its end
            log._deferred = lambda: finish(signum, frame)
            return
        finish(signum, frame)

    for sig in signals:
        prev = signal.getsignal(sig)
        if prev == signal.SIG_IGN:
            continue
        previous[sig] = prev
        signal.signal(sig, handler)

    def uninstall() -> None:
        for sig, prev in previous.items():
            try:
                signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
            except (ValueError, OSError, TypeError):
                pass

    return uninstall


__all__ = ["SessionLog", "install_signal_handlers", "pose_transform", "IDLE_VELOCITY", "IDLE_POSITION_TOLERANCE",
           "IDLE_POSE_TOLERANCE"]
