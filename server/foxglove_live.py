"""Live Foxglove: the session log's messages streamed over the Foxglove WebSocket protocol (``--foxglove-port``).

:class:`FoxgloveLive` runs the ``foxglove-sdk`` WebSocket server (``foxglove.start_server``) and advertises one
channel per topic of the session log, with the log's own schemas (JSON Schema) and encoding (JSON). It is a sink of
the :class:`~ctm_mcp.server.mcap_log.SessionLog` (:meth:`SessionLog.add_sink`): every message the log writes, the
same bytes with the same log time, goes out on its channel right after it goes into the MCAP file, on the log's
writer thread, so the stream costs the control loop nothing and shows what the file holds (after idle decimation
and the total cap, which stops telemetry live too). Open it in Foxglove with *Open connection -> Foxglove
WebSocket*, ``ws://HOST:PORT``.

Late subscribers: the latest message of each topic is kept and sent to a client when it subscribes, so one that
connects while the robot is still (nothing is logged then) sees the kitchen, the robot's meshes and where
everything is, and one that connects after a ``reset_scene`` gets the new scene.

The SDK speaks the ``foxglove.sdk.v1`` subprotocol (the same protocol as ``foxglove.websocket.v1`` under its current
name; Foxglove's app speaks both). The server has no authentication and takes nothing from clients (no client
publishing, parameters or services are advertised): it binds ``127.0.0.1`` unless told otherwise.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import Any

from ctm_mcp.schemas import log as S

_log = logging.getLogger(__name__)

DEFAULT_FOXGLOVE_HOST = "127.0.0.1"


class FoxgloveStartError(RuntimeError):
    """The WebSocket server could not start (port in use, bad address); the message is one line for the user."""


class FoxgloveLive:
    """The WebSocket server and its channels. :meth:`start`, then hand :meth:`on_message` to the session log as a
    sink; :meth:`close` at the end (idempotent)."""

    def __init__(self, server: Any, context: Any, channels: dict[str, Any], host: str) -> None:
        self._server = server
        self._context = context
        self._channels = channels
        self._host = host
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.sent = 0

    @classmethod
    def start(cls, host: str = DEFAULT_FOXGLOVE_HOST, port: int = 0,
              topics: Mapping[str, type] | None = None, name: str = "ctm-mcp") -> FoxgloveLive:
        """Bind ``host:port`` (0: a free port) and advertise a channel for each of ``topics`` (topic -> message
        model; default: every topic of the server's session log). Raises :class:`FoxgloveStartError`."""
        try:
            import foxglove
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise FoxgloveStartError(f"the foxglove-sdk package is not installed ({exc})") from None
        topics = dict(topics) if topics is not None else {**S.TOPIC_MODELS, **S.SCENE_TOPIC_MODELS}
        context = foxglove.Context()
        channels = {
            topic: foxglove.Channel(topic, message_encoding=S.MESSAGE_ENCODING, context=context,
                                    schema=foxglove.Schema(name=S.schema_name(model), encoding=S.SCHEMA_ENCODING,
                                                           data=S.json_schema_bytes(model)))
            for topic, model in topics.items()
        }
        holder: list[FoxgloveLive] = []

        class Listener(foxglove.ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                if holder:
                    holder[0]._on_subscribe(client, channel)

        try:
            server = foxglove.start_server(name=name, host=host, port=int(port), server_listener=Listener(),
                                           context=context)
        except Exception as exc:
            text = str(exc).removeprefix("FoxgloveError: ")
            raise FoxgloveStartError(f"cannot start the Foxglove WebSocket server on {host}:{port}: {text}") from None
        live = cls(server, context, channels, host)
        holder.append(live)
        return live

    @property
    def port(self) -> int:
        return int(self._server.port)

    @property
    def url(self) -> str:
        host = f"[{self._host}]" if ":" in self._host else self._host
        return f"ws://{host}:{self.port}"

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._channels)

    def on_message(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """The session log's sink (writer thread): send the message to every subscribed client, keep it for the
        ones that subscribe later. Never raises."""
        channel = self._channels.get(topic)
        if channel is None or self._closed:
            return
        with self._lock:
            self._latest[topic] = (data, log_time_ns)
        try:
            channel.log(data, log_time=log_time_ns)
            self.sent += 1
        except Exception:
            _log.debug("foxglove: logging on %s failed", topic, exc_info=True)

    def _on_subscribe(self, client: Any, channel: Any) -> None:
        """A client subscribed (the SDK's thread): send it the latest message of that topic, if any."""
        try:
            topic = channel.topic
            with self._lock:
                latest = self._latest.get(topic)
            if latest is not None:
                self._channels[topic].log(latest[0], log_time=latest[1], sink_id=client.id)
        except Exception:
            _log.debug("foxglove: the latest message for a new subscriber could not be sent", exc_info=True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._server.stop()
        except Exception:
            _log.debug("foxglove: stopping the server failed", exc_info=True)


__all__ = ["DEFAULT_FOXGLOVE_HOST", "FoxgloveLive", "FoxgloveStartError"]
