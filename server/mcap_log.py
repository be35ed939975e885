"""The session log: every tool call, gate decision, joint state, object pose and camera frame, in one MCAP file.

Usage (the CLI)::

    log = SessionLog.open(Path("runs/logs"), SessionMetadata(seed=0, scene=spec, gate_mode="gate",
                                                             model_hashes=hashes).to_mcap())
    install_signal_handlers(log)          # main thread, before anyio.run / uvicorn
    try:
        anyio.run(serve, log)
    finally:
        log.close()                       # idempotent; also registered with atexit

The message models and topics are the contract in :mod:`ctm_mcp.schemas.log`.

Durability
----------
Messages are written into MCAP *chunks* (lz4 or zstd compressed when available). A chunk is closed and handed to
the OS when it reaches ``chunk_size`` bytes, every ``flush_every`` messages, ``flush_interval_s`` (0.5 s) of wall
time after the oldest unflushed message (a background thread sees to this even when nothing else is logged), and
right after every ``/mcp/calls`` and ``/ctm/gate`` message. Data handed to the OS survives the process being killed
(SIGKILL), so a kill loses at most the last ~0.5 s. Nothing is fsync'ed: a power cut can lose more.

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
error record on its topic, and a log call after ``close()`` is dropped (and counted).
"""

from __future__ import annotations

import atexit
import datetime as _dt
import logging
import os
import signal
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Literal

from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from ctm_mcp.schemas import log as S

_log = logging.getLogger(__name__)

try:
    import zstandard as _zstd  # noqa: F401
except ImportError:
    _zstd = None
try:
    import lz4.frame as _lz4  # noqa: F401
except ImportError:
    _lz4 = None


def _package_version() -> str:
    try:
        from ctm_mcp import __version__

        return str(__version__)
    except Exception:  # pragma: no cover
        return "unknown"


def best_compression() -> CompressionType:
    """zstd if ``zstandard`` is installed, else lz4 if ``lz4`` is, else none."""
    if _zstd is not None:
        return CompressionType.ZSTD
    if _lz4 is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


def _compression(name: str | CompressionType | None) -> CompressionType:
    if isinstance(name, CompressionType):
        return name
    if name in (None, "", "none"):
        return CompressionType.NONE
    if name == "auto":
        return best_compression()
    if name == "zstd":
        return CompressionType.ZSTD if _zstd is not None else best_compression()
    if name == "lz4":
        return CompressionType.LZ4 if _lz4 is not None else best_compression()
    raise ValueError(f"unknown compression {name!r}: use 'auto', 'zstd', 'lz4' or 'none'")


def _utc_stamp(ns: int) -> str:
    t = _dt.datetime.fromtimestamp(ns / 1e9, tz=_dt.timezone.utc)
    return t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond:06d}Z"


def _open_unique(log_dir: Path, now_ns: int) -> tuple[Path, BinaryIO]:
    base = f"session-{_utc_stamp(now_ns)}-{os.getpid()}"
    for i in range(1000):
        path = log_dir / (f"{base}.mcap" if i == 0 else f"{base}-{i}.mcap")
        try:
            return path, open(path, "xb")  # 'x': never overwrite, even if two logs open in the same microsecond
        except FileExistsError:
            continue
    raise FileExistsError(f"could not find a free session file name in {log_dir}")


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
    Missing or malformed numbers become NaN (``null`` in the log).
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


class SessionLog:
    """One session's MCAP log. Thread-safe: every write takes one lock; encoding happens outside it.

    Create with :meth:`open`. Every ``log_*`` method returns ``None`` and never raises.
    """

    def __init__(
        self,
        path: Path,
        stream: BinaryIO,
        *,
        chunk_size: int,
        compression: CompressionType,
        flush_interval_s: float,
        flush_every: int,
    ) -> None:
        self._path = path
        self._stream = stream
        self._writer = Writer(stream, chunk_size=chunk_size, compression=compression)
        self._compression = compression
        self._flush_interval_ns = int(max(flush_interval_s, 0.0) * 1e9)
        self._flush_every = max(int(flush_every), 1)
        self._lock = threading.Lock()
        self._tls = threading.local()  # .depth: this thread is inside a log call (see _guard)
        self._deferred: Callable[[], None] | None = None  # a signal that arrived inside a main-thread log call
        self._closed = False
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._pending = 0
        self._oldest_pending_ns: int | None = None
        self._last_call_id = 0
        self._errors = 0
        self._dropped = 0
        self.last_error: str | None = None
        self._start_ns = time.time_ns()
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None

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
    ) -> SessionLog:
        """Create ``log_dir/session-<UTC timestamp>-<pid>.mcap`` and write the header, every topic's schema and
        channel, and the ``session`` metadata record.

        ``metadata`` is the ``session`` record (str -> str; other values are serialised as JSON, e.g. the dict of
        model file hashes). ``package_version``, ``start_wall_time`` (ISO UTC), ``start_wall_time_ns``, ``pid`` and
        ``log_format`` are added unless given.
        """
        log_dir = Path(log_dir)
        log_dir.mkdir(parents=True, exist_ok=True)
        now = time.time_ns()
        path, stream = _open_unique(log_dir, now)
        self = cls(
            path,
            stream,
            chunk_size=chunk_size,
            compression=_compression(compression),
            flush_interval_s=flush_interval_s,
            flush_every=flush_every,
        )
        self._start_ns = now
        w = self._writer
        w.start(profile="", library=f"ctm-mcp/{_package_version()}; {LIBRARY_IDENTIFIER}")
        for topic, model in S.TOPIC_MODELS.items():
            schema_id = w.register_schema(
                name=S.schema_name(model), encoding=S.SCHEMA_ENCODING, data=S.json_schema_bytes(model)
            )
            self._channels[topic] = w.register_channel(
                topic=topic, message_encoding=S.MESSAGE_ENCODING, schema_id=schema_id
            )
            self._counts[topic] = 0
            self._sequence[topic] = 0
        meta = S.metadata_to_strings(dict(metadata or {}))
        meta.setdefault("package_version", _package_version())
        meta.setdefault("start_wall_time", _dt.datetime.fromtimestamp(now / 1e9, tz=_dt.timezone.utc).isoformat())
        meta.setdefault("start_wall_time_ns", str(now))
        meta.setdefault("pid", str(os.getpid()))
        meta.setdefault("log_format", S.LOG_FORMAT_VERSION)
        w.add_metadata(S.METADATA_SESSION, meta)
        w.flush()
        if register_atexit:
            ref = weakref.ref(self)
            atexit.register(_close_ref, ref)
        if self._flush_interval_ns > 0:
            self._flusher = threading.Thread(target=_flush_loop, args=(weakref.ref(self),), name="mcap-log-flush",
                                             daemon=True)
            self._flusher.start()
        return self

    # ------------------------------------------------------------------------------------------------ properties

    @property
    def path(self) -> Path:
        return self._path

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def errors(self) -> int:
        """Messages that could not be encoded (logged as error records) or written."""
        return self._errors

    @property
    def dropped(self) -> int:
        """Log calls made after :meth:`close` (not written)."""
        return self._dropped

    @property
    def compression(self) -> str:
        return {CompressionType.ZSTD: "zstd", CompressionType.LZ4: "lz4"}.get(self._compression, "none")

    def counts(self) -> dict[str, int]:
        """Messages written per topic (every topic, zero included)."""
        with self._locked():
            return dict(self._counts)

    def next_call_id(self) -> int:
        """A fresh call id (1, 2, 3, ...), thread-safe, for callers that do not number calls themselves."""
        with self._locked():
            self._last_call_id += 1
            return self._last_call_id

    # ------------------------------------------------------------------------------------------------ logging

    def log_call(self, record: S.CallRecord) -> None:
        """One tool call on ``/mcp/calls`` (flushed to the OS at once)."""
        try:
            if isinstance(record, S.CallRecord) and record.call_id > self._last_call_id:
                self._last_call_id = record.call_id
        except Exception:
            pass
        self._write(S.TOPIC_CALLS, record, flush=True)

    def log_joint_state(self, msg: S.JointStateMsg) -> None:
        """One joint state on ``/robot/joint_states``. The caller picks the rate (>= 50 Hz of sim time in motion)."""
        self._write(S.TOPIC_JOINT_STATES, msg)

    def log_gate(self, msg: S.GateMsg) -> None:
        """One gate decision on ``/ctm/gate`` (flushed to the OS at once)."""
        self._write(S.TOPIC_GATE, msg, flush=True)

    def log_objects(
        self,
        poses: Mapping[str, Any] | S.FrameTransforms,
        sim_time_s: float | None,
        *,
        base_pose: Any = None,
        info: Mapping[str, Mapping[str, Any] | S.ObjectInfo] | None = None,
        base_frame: str = S.ROBOT_BASE_FRAME,
    ) -> None:
        """Object poses as ``foxglove.FrameTransforms`` on ``/scene/objects`` (parent ``world``, child = object
        name, plus ``base_frame`` for the robot base when ``base_pose`` is given), and an ``/scene/objects_info``
        message with the same log time carrying ``sim_time_s`` and each object's kind / location / held_by
        (from ``info``: name -> {kind, location, held_by}; absent fields are null).

        Each pose is MuJoCo-style: ``[x, y, z, qw, qx, qy, qz]`` (or ``[x, y, z]``, or {pos, quat}); see
        :func:`pose_transform`. The caller picks the rate (>= 10 Hz of sim time while anything moves).
        """
        with self._guard():  # both messages before any signal is handled
            now = time.time_ns()
            stamp = S.Time.from_ns(now)
            try:
                if isinstance(poses, S.FrameTransforms):
                    tfs = poses.model_copy(deep=True)
                    for t in tfs.transforms:
                        t.timestamp = stamp
                    names = [t.child_frame_id for t in tfs.transforms if t.child_frame_id != base_frame]
                else:
                    names = [str(n) for n in poses]
                    transforms = [pose_transform(S.WORLD_FRAME, str(n), p, stamp) for n, p in poses.items()]
                    tfs = S.FrameTransforms(transforms=transforms)
                if base_pose is not None:
                    tfs.transforms.append(pose_transform(S.WORLD_FRAME, base_frame, base_pose, stamp))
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
                info_msg: Any = S.ObjectsInfo(timestamp=stamp, sim_time_s=sim_time_s, objects=objects)
            except Exception as exc:
                self._count_error(exc)
                tfs = {"_log_error": f"{type(exc).__name__}: {exc}", "_repr": S.to_jsonable(poses)}
                info_msg = {"timestamp": stamp, "sim_time_s": S.to_jsonable(sim_time_s), "_log_error": str(exc)}
            self._write(S.TOPIC_OBJECTS, tfs, log_time_ns=now)
            self._write(S.TOPIC_OBJECTS_INFO, info_msg, log_time_ns=now)

    def log_image(
        self,
        png_bytes: bytes,
        width: int | None,
        height: int | None,
        sim_time_s: float | None,
        *,
        frame_id: str = S.HEAD_CAMERA_FRAME,
    ) -> None:
        """One camera frame as ``foxglove.CompressedImage`` on ``/camera/head/rgb`` (format from the bytes' magic:
        png, else jpeg/webp), and its size and sim time on ``/camera/head/info`` with the same log time."""
        with self._guard():  # both messages before any signal is handled
            now = time.time_ns()
            stamp = S.Time.from_ns(now)
            try:
                data = bytes(png_bytes) if png_bytes is not None else b""
                fmt = _detect_format(data)
                img: Any = S.CompressedImage(timestamp=stamp, frame_id=str(frame_id), data=data, format=fmt)
                meta: Any = S.ImageInfo(
                    timestamp=stamp, sim_time_s=sim_time_s, width=_opt_int(width), height=_opt_int(height),
                    format=fmt, frame_id=str(frame_id),
                    size_bytes=len(data),
                )
            except Exception as exc:
                self._count_error(exc)
                img = {"timestamp": stamp, "_log_error": f"{type(exc).__name__}: {exc}"}
                meta = {"timestamp": stamp, "sim_time_s": S.to_jsonable(sim_time_s), "width": S.to_jsonable(width),
                        "height": S.to_jsonable(height), "_log_error": str(exc)}
            self._write(S.TOPIC_CAMERA, img, log_time_ns=now)
            self._write(S.TOPIC_CAMERA_INFO, meta, log_time_ns=now)

    def log_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """An extra MCAP Metadata record (values serialised to strings like the ``session`` record)."""
        try:
            strings = S.metadata_to_strings(dict(data or {}))
            with self._locked():
                if self._closed:
                    self._dropped += 1
                    return
                self._writer.add_metadata(str(name), strings)
                self._flush_locked()
        except Exception as exc:
            self._count_error(exc)

    # ------------------------------------------------------------------------------------------------ lifecycle

    def flush(self) -> None:
        """Close the chunk in progress and hand everything written so far to the OS."""
        try:
            with self._locked():
                if not self._closed:
                    self._flush_locked()
        except Exception as exc:
            self._count_error(exc)

    def close(self, timeout_s: float = 5.0) -> None:
        """Finalise the file (last chunk, ``session_end`` metadata, summary, footer) and close it. Idempotent.

        Waits up to ``timeout_s`` for a write in progress in another thread; gives up (leaving the file readable
        but not finalised) if that thread is stuck.
        """
        if self._closed:
            return
        if self._depth() > 0 and threading.current_thread() is threading.main_thread():
            # called from a signal handler that interrupted this thread's own log call: finish at its end
            self._deferred = self._deferred or self.close
            return
        with self._guard():
            if not self._lock.acquire(timeout=timeout_s):
                _log.error("session log %s: a writer holds the lock; not finalised", self._path)
                return
            try:
                self._finalise_locked()
            finally:
                self._lock.release()
        self._stop.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=1.0)

    def _finalise_locked(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            end = time.time_ns()
            summary: dict[str, Any] = {
                "end_wall_time": _dt.datetime.fromtimestamp(end / 1e9, tz=_dt.timezone.utc).isoformat(),
                "end_wall_time_ns": str(end),
                "duration_s": f"{(end - self._start_ns) / 1e9:.3f}",
                "counts": self._counts,
                "errors": str(self._errors),
                "dropped": str(self._dropped),
            }
            if self.last_error:
                summary["last_error"] = self.last_error
            self._writer.add_metadata(S.METADATA_SESSION_END, S.metadata_to_strings(summary))
            self._writer.finish()
            self._stream.flush()
        except Exception as exc:
            self._count_error(exc)
            _log.exception("session log %s: finalising failed", self._path)
        finally:
            try:
                self._stream.close()
            except Exception:
                pass

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"SessionLog({str(self._path)!r}, {state})"

    # ------------------------------------------------------------------------------------------------ internals

    # Every log call runs inside _guard. Its per-thread depth counter tells the signal handler (which Python runs in
    # the main thread, between two bytecodes) whether it interrupted a log call of the main thread; if so the
    # handler defers its work to the end of that call, a safe point, instead of deadlocking on the lock or raising
    # in the middle of a write. So a log call never raises, not even for a signal.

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
            with self._lock:
                yield

    def _count_error(self, exc: BaseException) -> None:
        self._errors += 1
        try:
            self.last_error = f"{type(exc).__name__}: {exc}"
        except Exception:
            self.last_error = type(exc).__name__
        _log.warning("session log: %s", self.last_error)

    def _encode(self, msg: Any, now: int) -> bytes:
        if type(msg) in _TYPED_MODELS:  # no free-form fields: pydantic's own JSON (NaN/inf -> null) is enough
            try:
                if getattr(msg, "timestamp", 0) is None:
                    msg = msg.model_copy(update={"timestamp": S.Time.from_ns(now)})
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

    def _write(self, topic: str, msg: Any, *, log_time_ns: int | None = None, flush: bool = False) -> None:
        with self._guard():
            try:
                if self._closed:
                    self._dropped += 1
                    return
                now = time.time_ns() if log_time_ns is None else int(log_time_ns)
                data = self._encode(msg, now)
                with self._lock:
                    if self._closed:
                        self._dropped += 1
                        return
                    seq = self._sequence[topic] = self._sequence.get(topic, 0) + 1
                    self._writer.add_message(
                        channel_id=self._channels[topic], log_time=now, publish_time=now, data=data, sequence=seq
                    )
                    self._counts[topic] = self._counts.get(topic, 0) + 1
                    self._pending += 1
                    if self._oldest_pending_ns is None:
                        self._oldest_pending_ns = time.monotonic_ns()
                    if flush or self._pending >= self._flush_every or self._flush_due():
                        self._flush_locked()
            except Exception as exc:  # disk full, closed stream, ...: never out of a log call
                self._count_error(exc)

    def _flush_due(self) -> bool:
        return (
            self._oldest_pending_ns is not None
            and time.monotonic_ns() - self._oldest_pending_ns >= self._flush_interval_ns
        )

    def _flush_locked(self) -> None:
        self._writer.flush()  # closes the chunk in progress (if it has messages) and flushes the stream
        self._pending = 0
        self._oldest_pending_ns = None


# Models whose fields are all typed (no dict[str, Any]), so model_dump_json() already follows the encoding rules.
_TYPED_MODELS: frozenset[type] = frozenset({S.JointStateMsg, S.ObjectsInfo, S.ImageInfo, S.FrameTransforms,
                                            S.CompressedImage})


def _close_ref(ref: weakref.ref[SessionLog]) -> None:
    log = ref()
    if log is not None:
        log.close()


def _flush_loop(ref: weakref.ref[SessionLog]) -> None:
    while True:
        log = ref()
        if log is None or log._closed:
            return
        stop, interval = log._stop, max(log._flush_interval_ns / 4e9, 0.02)
        del log
        if stop.wait(interval):
            return
        log = ref()
        if log is None:
            return
        try:
            if log._pending and log._flush_due():
                log.flush()
        except Exception:  # pragma: no cover - flush() does not raise
            pass
        del log


# ---------------------------------------------------------------------------------------------------------------------
# Signals
# ---------------------------------------------------------------------------------------------------------------------


def install_signal_handlers(
    log: SessionLog,
    signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
    *,
    default_action: Literal["kill", "exit"] = "kill",
) -> Callable[[], None]:
    """Make SIGINT and SIGTERM finalise ``log`` first, then let the signal do what it would have done.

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


# ---------------------------------------------------------------------------------------------------------------------
# Reading, also of files a killed process left behind
# ---------------------------------------------------------------------------------------------------------------------


@dataclass
class RawSession:
    """The records of one MCAP file, read front to back."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[Channel, Message]] = field(default_factory=list)  # in file order
    metadata: list[Metadata] = field(default_factory=list)
    finalised: bool = False  # the footer and closing magic were read
    error: str | None = None  # why reading stopped early (the torn tail of a killed writer)


def read_raw(path: Path | str) -> RawSession:
    """Read every schema, channel, message and metadata record of an MCAP file in file order, tolerating a file
    whose writer was killed: reading stops at the first torn record (chunks are CRC-checked), keeping everything
    before it."""
    out = RawSession()
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    out.header = record
                elif isinstance(record, Schema):
                    out.schemas.setdefault(record.id, record)
                elif isinstance(record, Channel):
                    out.channels.setdefault(record.id, record)
                elif isinstance(record, Message):
                    channel = out.channels.get(record.channel_id)
                    if channel is not None:
                        out.messages.append((channel, record))
                elif isinstance(record, Metadata):
                    out.metadata.append(record)
                elif isinstance(record, Footer):
                    out.finalised = True
        except Exception as exc:  # EndOfFile, McapError, CRC, lz4/zstd errors, struct errors
            out.finalised = False
            out.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            if out.header is None:  # not even a header: not an MCAP file (or an empty one)
                raise ValueError(f"{path}: not a readable MCAP file ({out.error})") from exc
    return out


def recover(src: Path | str, dst: Path | str) -> int:
    """Rewrite the readable part of ``src`` (e.g. left by a killed server) as a finalised MCAP file ``dst``.

    Returns the number of messages written.
    """
    raw = read_raw(src)
    n = 0
    with open(dst, "wb") as f:
        w = Writer(f, compression=best_compression())
        w.start(profile=raw.header.profile if raw.header else "", library=f"ctm-mcp/{_package_version()} recover")
        schema_ids: dict[int, int] = {}
        for sid, s in raw.schemas.items():
            schema_ids[sid] = w.register_schema(name=s.name, encoding=s.encoding, data=s.data)
        channel_ids: dict[int, int] = {}
        for cid, c in raw.channels.items():
            channel_ids[cid] = w.register_channel(
                topic=c.topic, message_encoding=c.message_encoding, schema_id=schema_ids.get(c.schema_id, 0),
                metadata=dict(c.metadata),
            )
        for m in raw.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        for channel, msg in raw.messages:
            w.add_message(channel_id=channel_ids[channel.id], log_time=msg.log_time, publish_time=msg.publish_time,
                          data=msg.data, sequence=msg.sequence)
            n += 1
        w.finish()
    return n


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


__all__ = ["SessionLog", "install_signal_handlers", "pose_transform", "best_compression", "RawSession", "read_raw",
           "recover"]

if __name__ == "__main__":
    raise SystemExit(_main())
