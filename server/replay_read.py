"""Reading a session log back as decoded messages: :func:`read_session` and :class:`SessionRecording`, the reading
API the tests and other tools use (re-exported by :mod:`ctm_mcp.server.replay`).

Files left by a killed server (no summary, no footer) are read up to the torn tail (``finalised`` is then False).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ctm_mcp.schemas import log as S
from ctm_mcp.server.mcap_log import read_raw


@dataclass
class LoggedMessage:
    topic: str
    log_time_ns: int
    schema_name: str
    data: dict[str, Any]


@dataclass
class SessionRecording:
    """One session log, decoded. ``messages`` maps each topic to its messages in log-time order."""

    path: Path
    finalised: bool
    error: str | None  # why reading stopped early when not finalised
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # record name -> map (later records win)
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    library: str = ""

    @property
    def session(self) -> dict[str, str]:
        """The ``session`` metadata record (empty if missing)."""
        return self.metadata.get(S.METADATA_SESSION, {})

    def topic(self, name: str) -> list[dict[str, Any]]:
        """The decoded messages of one topic, in log-time order."""
        return [m.data for m in self.messages.get(name, [])]

    def counts(self) -> dict[str, int]:
        """Messages per topic (every topic with a channel, zero included)."""
        return {t: len(self.messages.get(t, [])) for t in sorted(set(self.schemas) | set(self.messages))}

    @property
    def calls(self) -> list[dict[str, Any]]:
        """The ``/mcp/calls`` records, ordered by call id (then log time)."""
        msgs = self.topic(S.TOPIC_CALLS)
        return sorted(msgs, key=lambda d: (d.get("call_id") if isinstance(d.get("call_id"), int) else 1 << 62))

    @property
    def joint_states(self) -> list[dict[str, Any]]:
        return self.topic(S.TOPIC_JOINT_STATES)

    @property
    def gates(self) -> list[dict[str, Any]]:
        return self.topic(S.TOPIC_GATE)

    def gate_by_call(self) -> dict[int, dict[str, Any]]:
        """The gate decision of each call id (the later message wins when one was logged twice)."""
        out: dict[int, dict[str, Any]] = {}
        for g in self.gates:
            cid = g.get("call_id")
            if isinstance(cid, int):
                out[cid] = g
        return out

    @property
    def wall_span_ns(self) -> tuple[int, int] | None:
        times = [m.log_time_ns for msgs in self.messages.values() for m in msgs]
        return (min(times), max(times)) if times else None

    @property
    def sim_span_s(self) -> tuple[float, float] | None:
        times: list[float] = []
        for msgs in self.messages.values():
            for m in msgs:
                t = m.data.get("sim_time_s")
                if isinstance(t, dict):
                    times.extend(v for v in (t.get("start"), t.get("end")) if _num(v))
                elif _num(t):
                    times.append(float(t))
        return (min(times), max(times)) if times else None


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def read_session(path: Path | str) -> SessionRecording:
    """Decode a session log, finalised or left truncated by a killed process (then ``finalised`` is False)."""
    path = Path(path)
    raw = read_raw(path)
    rec = SessionRecording(path=path, finalised=raw.finalised, error=raw.error)
    rec.library = raw.header.library if raw.header else ""
    for m in raw.metadata:
        rec.metadata[m.name] = dict(m.metadata)
    for ch in raw.channels.values():
        schema = raw.schemas.get(ch.schema_id)
        rec.schemas[ch.topic] = schema.name if schema else ""
        rec.messages.setdefault(ch.topic, [])
    for ch, msg in raw.messages:
        try:
            data = json.loads(msg.data)
            if not isinstance(data, dict):
                data = {"value": data}
        except (ValueError, UnicodeDecodeError) as exc:
            data = {"_undecodable": f"{type(exc).__name__}: {exc}", "_size": len(msg.data)}
        rec.messages[ch.topic].append(LoggedMessage(ch.topic, msg.log_time, rec.schemas.get(ch.topic, ""), data))
    for msgs in rec.messages.values():
        msgs.sort(key=lambda m: m.log_time_ns)  # stable: file order within equal times
    return rec


__all__ = ["LoggedMessage", "SessionRecording", "read_session"]
