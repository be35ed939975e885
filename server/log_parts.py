"""The session log's file, in parts: writing each message (and handing it to the sinks), flushing chunks to the OS,
rotating into a new part past ``max_file_mb``, and stopping telemetry once all parts reach ``max_total_mb``.

Runs on the writer thread only (:mod:`~ctm_mcp.server.log_queue`), so nothing here takes a lock.
:class:`PartWriter` is a base of :class:`ctm_mcp.server.log_writer.SessionLog`; the user's guide to the sizes and
the durability is :mod:`ctm_mcp.server.mcap_log`.
"""

from __future__ import annotations

import datetime as _dt
import functools
import io
import logging
import os
import struct
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from ctm_mcp.schemas import log as S
from ctm_mcp.server.log_common import iso_utc, megabytes, package_version

_log = logging.getLogger("ctm_mcp.server.mcap_log")

# The MCAP writer never closes a chunk by itself: _write does, at chunk_size, so the size accounting is exact.
_NO_AUTO_CHUNK = 1 << 62

#: zstd level of the chunks. mcap's writer calls ``zstandard.compress(chunk)`` (level 3) and has no option for it;
#: on the log's JSON (numbers, repeated keys) level 1 is a third faster and compresses as well or better (joint
#: states: 15.0 % of the raw bytes against 16.2 %), so the writer module's ``zstandard`` is given a ``compress``
#: of this level (:func:`_use_zstd_level`). The chunks are standard zstd either way.
ZSTD_LEVEL = 1


class _ZstdAtLevel:
    """``zstandard`` with ``compress`` at :data:`ZSTD_LEVEL` (a new compressor per call, as before: thread-safe)."""

    def __init__(self, module: Any) -> None:
        self._module = module

    def compress(self, data: bytes, level: int = ZSTD_LEVEL) -> bytes:
        return self._module.compress(data, level)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def _use_zstd_level() -> None:
    import mcap.writer as mcap_writer

    module = getattr(mcap_writer, "zstandard", None)
    if module is not None and getattr(module, "__name__", None) == "zstandard" and callable(
            getattr(module, "compress", None)):
        mcap_writer.zstandard = _ZstdAtLevel(module)


_use_zstd_level()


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


def _open_part(first: Path, n: int) -> tuple[Path, BinaryIO]:
    for i in range(1000):
        path = first.with_name(f"{first.stem}-part{n}{'' if i == 0 else f'-{i}'}{first.suffix}")
        try:
            return path, open(path, "xb")
        except FileExistsError:
            continue
    raise FileExistsError(f"could not find a free name for part {n} of {first}")


def _fast_add(writer: Writer) -> Callable[[int, int, bytes, int], None] | None:
    """``writer.add_message(channel_id, log_time, data, sequence)`` (publish time = log time) without the
    ``Message`` object and the half-dozen small writes mcap's Python writer makes per message (7 µs of the
    writer thread's 40 a joint state): the same record bytes, message index entries and statistics, written
    straight into the chunk in progress. It reaches into mcap's private state, so it is used only if
    :func:`_fast_add_is_exact` found it writes byte for byte what ``add_message`` writes; None otherwise."""
    if not _fast_add_is_exact():
        return None
    return _make_fast_add(writer)


def _make_fast_add(writer: Writer) -> Callable[[int, int, bytes, int], None] | None:
    try:
        cb = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        st = writer._Writer__statistics  # type: ignore[attr-defined]
        rw = cb.record_writer
        counts = st.channel_message_counts
        if not (isinstance(rw._buffer, io.BytesIO) and isinstance(cb.message_indices, dict)
                and isinstance(counts, dict) and isinstance(st.message_count, int)):
            return None
    except AttributeError:
        return None
    pack = struct.Struct("<BQHIQQ").pack
    opcode = int(Opcode.MESSAGE)
    indices = cb.message_indices

    def add(channel_id: int, log_time: int, data: bytes, sequence: int) -> None:
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        counts[channel_id] += 1
        st.message_count += 1
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = indices.get(channel_id)
        if not index:
            index = indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buf = rw._buffer  # a new one after each chunk
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(pack(opcode, 22 + len(data), channel_id, sequence, log_time, log_time))
        buf.write(data)

    return add


@functools.cache
def _fast_add_is_exact() -> bool:
    """Write a small file both ways (two channels, a log time out of order, a chunk flushed in between, metadata)
    and compare the bytes: True only if they are identical (once per process)."""
    def build(fast: bool) -> bytes:
        out = io.BytesIO()
        w = Writer(out, chunk_size=_NO_AUTO_CHUNK, compression=CompressionType.NONE)
        w.start(profile="", library="probe")
        sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
        chans = [w.register_channel(topic=f"/t{i}", message_encoding="json", schema_id=sid) for i in range(2)]
        add = _make_fast_add(w) if fast else None
        if fast and add is None:
            raise RuntimeError("no fast path")
        msgs = [(chans[0], 50, b'{"a":1}', 1), (chans[1], 40, b'{"b":2}', 1), (chans[0], 60, b"{}", 2),
                (chans[1], 70, b'{"c":[1,2]}', 2), (chans[0], 65, b'{"d":null}', 3)]
        for i, (c, t, d, seq) in enumerate(msgs):
            if add is not None:
                add(c, t, d, seq)
            else:
                w.add_message(channel_id=c, log_time=t, publish_time=t, data=d, sequence=seq)
            if i == 2:
                w.flush()
        w.add_metadata("m", {"k": "v"})
        w.finish()
        return out.getvalue()

    try:
        return build(True) == build(False)
    except Exception:
        return False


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


class PartWriter:
    """The MCAP writer of the current part, the counts of the session and of the part, and the two size caps."""

    def _init_parts(self, path: Path, stream: BinaryIO, *, chunk_size: int, compression: CompressionType,
                    flush_interval_s: float, flush_every: int, max_file_mb: float | None,
                    max_total_mb: float | None, extra_topics: Mapping[str, Any] | None) -> None:
        self._path = path
        self._paths = [path]
        self._stream = _TrackedStream(stream)
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._writer = Writer(self._stream, chunk_size=_NO_AUTO_CHUNK, compression=compression)
        self._add = _fast_add(self._writer)
        self._flush_interval_ns = int(max(flush_interval_s, 0.0) * 1e9)
        self._flush_every = max(int(flush_every), 1)
        self._max_file = megabytes(max_file_mb)
        self._max_total = megabytes(max_total_mb)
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
        self._suppressed = 0
        self._telemetry_stopped = False
        self._rotation_failed = False
        self._topic_models: dict[str, Any] = {**S.TOPIC_MODELS, **dict(extra_topics or {})}
        self._sinks: list[Callable[[str, bytes, int], None]] = []  # see add_sink
        self._sink_failed: set[int] = set()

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

    # --- writing, flushing, rotating

    def _write(self, topic: str, data: bytes, log_ns: int, mono: int, flush: Any, *, pair: bool = False) -> None:
        """Write one message. ``pair``: the first of two that go together (objects + info, image + info): the
        size is checked after the second, so both land in the same part."""
        seq = self._sequence[topic] = self._sequence.get(topic, 0) + 1  # continues across parts
        if self._add is not None:
            self._add(self._channels[topic], log_ns, data, seq)
        else:
            self._writer.add_message(channel_id=self._channels[topic], log_time=log_ns, publish_time=log_ns,
                                     data=data, sequence=seq)
        self._counts[topic] = self._counts.get(topic, 0) + 1
        self._part_counts[topic] = self._part_counts.get(topic, 0) + 1
        if self._sinks:
            self._to_sinks(topic, data, log_ns)
        self._pending += 1
        self._pending_bytes += len(data) + 31  # + the record's framing
        if self._oldest_pending_mono is None:
            self._oldest_pending_mono = mono
        if (flush or self._pending >= self._flush_every or self._pending_bytes >= self._chunk_size
                or self._flush_due(time.monotonic_ns())):
            self._flush_part()
        if (self._max_file or self._max_total) and not pair:
            self._check_size()

    def _to_sinks(self, topic: str, data: bytes, log_ns: int) -> None:
        for sink in self._sinks:
            try:
                sink(topic, data, log_ns)
            except Exception as exc:  # a broken sink must not break the log (said once per sink)
                if id(sink) not in self._sink_failed:
                    self._sink_failed.add(id(sink))
                    _log.warning("session log: sink %r failed: %s: %s", sink, type(exc).__name__, exc)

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
                "wall_time": iso_utc(self.log_time_ns()), "counts": self._counts}))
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
        self._add = _fast_add(self._writer)
        self._ratio = 1.0
        self._start_part({"part": str(self._part), "first_part": first.name, "previous_part": old_path.name})
        self._last_flush_mono = time.monotonic_ns()

    def _finalise_part(self, *, last: bool, next_part: str | None = None) -> None:
        """``session_end`` metadata, summary and footer of the current part; close its file."""
        stream = self._stream
        try:
            end = self.log_time_ns()
            summary: dict[str, Any] = {
                "end_wall_time": iso_utc(end),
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


__all__ = ["PartWriter"]
