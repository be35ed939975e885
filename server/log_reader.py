"""Reading session logs back, also files a killed process left behind, and sessions that rotated into parts.

The public names are re-exported by :mod:`ctm_mcp.server.mcap_log`; import them from there.
"""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from ctm_mcp.server.log_common import best_compression, package_version


@dataclass
class RawSession:
    """The records of one MCAP file (or of every part of a rotated session), read front to back."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[Channel, Message]] = field(default_factory=list)  # in file order
    metadata: list[Metadata] = field(default_factory=list)
    finalised: bool = False  # the footer and closing magic were read (of the last part, for several parts)
    error: str | None = None  # why reading stopped early (the torn tail of a killed writer)
    paths: list[Path] = field(default_factory=list)  # the files read, in order


def read_raw(path: Path | str) -> RawSession:
    """Read every schema, channel, message and metadata record of an MCAP file in file order, tolerating a file
    whose writer was killed: reading stops at the first torn record (chunks are CRC-checked), keeping everything
    before it."""
    out = RawSession(paths=[Path(path)])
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


_PART = re.compile(r"^(?P<base>.+?)-part(?P<n>\d+)$")


def session_parts(path: Path | str) -> list[Path]:
    """Every part of the session that ``path`` (any of its parts) belongs to, in order: ``session-…-<pid>.mcap``,
    then ``…-part2.mcap``, ``…-part3.mcap``, ... (the parts that still exist; a session that never rotated is one
    file)."""
    path = Path(path)
    m = _PART.match(path.stem)
    base = m.group("base") if m else path.stem
    parts: list[tuple[int, Path]] = []
    first = path.with_name(f"{base}{path.suffix}")
    if first.exists():
        parts.append((1, first))
    for p in path.parent.glob(f"{glob.escape(base)}-part*{path.suffix}"):
        pm = _PART.match(p.stem)
        if pm and pm.group("base") == base:
            parts.append((int(pm.group("n")), p))
    if not parts:
        return [path]
    return [p for _, p in sorted(parts)]


def read_raw_parts(path: Path | str) -> RawSession:
    """:func:`read_raw` over every part of the session ``path`` belongs to (:func:`session_parts`), as one session:
    the messages of all parts in order on the first part's channels (matched by topic), every metadata record
    (each part repeats ``session``, with its ``part`` number). ``finalised`` and ``error`` are the last part's."""
    paths = session_parts(path)
    out = RawSession(paths=list(paths))
    by_topic: dict[str, Channel] = {}
    for k, p in enumerate(paths):
        raw = read_raw(p)
        if k == 0:
            out.header, out.schemas, out.channels = raw.header, dict(raw.schemas), dict(raw.channels)
            by_topic = {c.topic: c for c in raw.channels.values()}
        for c in raw.channels.values():
            if c.topic in by_topic:
                continue
            s = raw.schemas.get(c.schema_id)  # a topic the first part did not have (not one of ours)
            sid = 0
            if s is not None:
                sid = max(out.schemas, default=0) + 1
                out.schemas[sid] = Schema(id=sid, name=s.name, encoding=s.encoding, data=s.data)
            cid = max(out.channels, default=0) + 1
            by_topic[c.topic] = out.channels[cid] = Channel(id=cid, topic=c.topic, schema_id=sid,
                                                            message_encoding=c.message_encoding,
                                                            metadata=dict(c.metadata))
        out.messages.extend((by_topic[c.topic], m) for c, m in raw.messages)
        out.metadata.extend(raw.metadata)
        out.finalised, out.error = raw.finalised, raw.error
    return out


def recover(src: Path | str, dst: Path | str) -> int:
    """Rewrite the readable part of ``src`` (e.g. left by a killed server) as a finalised MCAP file ``dst``.

    Returns the number of messages written.
    """
    raw = read_raw(src)
    n = 0
    with open(dst, "wb") as f:
        w = Writer(f, compression=best_compression())
        w.start(profile=raw.header.profile if raw.header else "", library=f"ctm-mcp/{package_version()} recover")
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


__all__ = ["RawSession", "read_raw", "read_raw_parts", "recover", "session_parts"]
