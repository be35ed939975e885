"""Streamable HTTP: the ASGI app at ``/mcp``, its bearer-token check and DNS-rebinding protection, and uvicorn.

Security, as the SDK provides it:

* a bearer token (``--auth-token-file``, ``--auth-token`` or ``CTM_MCP_AUTH_TOKEN``) is required to bind anything
  but a loopback address;
  with a token set, a request without ``Authorization: Bearer <token>`` (or with a wrong one) gets ``401`` and
  nothing else (the SDK's ``RequireAuthMiddleware`` with a :class:`StaticTokenVerifier`);
* Host and Origin headers are always checked (the SDK's ``TransportSecuritySettings``): the loopback names
  (127.0.0.1, localhost, [::1]) and the bind address itself (e.g. 127.0.0.2) are accepted, plus each
  ``--allowed-host`` (needed when binding ``0.0.0.0``: list the names and addresses clients use to reach the
  machine). A wrong Host gets ``421``, a wrong Origin ``403``.
"""

from __future__ import annotations

import errno
import hmac
import logging
import socket
from mcp.server.auth.provider import AccessToken
from mcp.server.auth.settings import AuthSettings
from mcp.server.mcpserver import MCPServer
from mcp.server.transport_security import TransportSecuritySettings
from starlette.applications import Starlette

from ctm_mcp.server.config import ENDPOINT, ServerConfig

_log = logging.getLogger(__name__)


class StartupError(RuntimeError):
    """The server cannot start; the message is one line for the user."""


class StaticTokenVerifier:
    """Accepts exactly one bearer token (compared in constant time)."""

    def __init__(self, token: str) -> None:
        self._token = token.encode("utf-8")

    async def verify_token(self, token: str) -> AccessToken | None:
        if hmac.compare_digest(token.encode("utf-8"), self._token):
            return AccessToken(token="(static)", client_id="ctm-mcp-client", scopes=[])
        return None


def auth_for(config: ServerConfig) -> tuple[StaticTokenVerifier | None, AuthSettings | None]:
    """The token verifier and auth settings for ``MCPServer`` (both None when no token is configured)."""
    token = config.token
    if not config.http or token is None:
        return None, None
    issuer = f"http://{'localhost' if config.loopback else config.host}:{config.port or 80}"
    return StaticTokenVerifier(token), AuthSettings(issuer_url=issuer, resource_server_url=None)


def http_app(server: MCPServer, config: ServerConfig) -> Starlette:
    """The ASGI app serving MCP at ``/mcp`` with the Host/Origin checks on."""
    hosts, origins = config.transport_hosts()
    security = TransportSecuritySettings(enable_dns_rebinding_protection=True, allowed_hosts=hosts,
                                         allowed_origins=origins)
    return server.streamable_http_app(streamable_http_path=ENDPOINT, transport_security=security, host=config.host)


def bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port``, or :class:`StartupError` saying why not (port in use, bad address)."""
    try:
        infos = socket.getaddrinfo(host.strip("[]"), port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise StartupError(f"cannot listen on {host}:{port}: unknown address ({exc.strerror})") from None
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
        sock.bind(addr)
        sock.listen(128)
        sock.set_inheritable(True)
    except OSError as exc:
        sock.close()
        why = "the port is already in use" if exc.errno == errno.EADDRINUSE else (exc.strerror or str(exc))
        raise StartupError(f"cannot listen on {host}:{port}: {why}") from None
    return sock


async def serve(app: Starlette, sock: socket.socket, log_level: str = "warning") -> None:
    """Run uvicorn on an already bound socket until it is told to stop (SIGINT / SIGTERM)."""
    import uvicorn

    config = uvicorn.Config(app, log_level=log_level.lower(), access_log=False, lifespan="on",
                            timeout_graceful_shutdown=3)
    server = uvicorn.Server(config)
    await server.serve(sockets=[sock])


__all__ = ["StartupError", "StaticTokenVerifier", "auth_for", "bind", "http_app", "serve"]
