"""Harness for the server's integration tests: the real ``ctm-mcp-server`` as a subprocess, the SDK's own client on
the other end (stdio or streamable HTTP), driven from synchronous tests through an anyio blocking portal so that
one server (and one sim build) serves a whole test module."""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import anyio
import anyio.from_thread
import httpx2
from mcp import Client
from mcp.client.stdio import StdioServerParameters, stdio_client
from mcp.client.streamable_http import streamable_http_client
from mcp.shared._httpx_utils import create_mcp_http_client

SERVER = [sys.executable, "-m", "ctm_mcp.server.cli"]


def _gate_args(args: tuple[str, ...]) -> list[str]:
    """The tests of the server's own rules run without the thinking layer unless they ask for it (``--gate on`` is
    the server's default; the gate's own tests pass it explicitly)."""
    return [] if "--gate" in args else ["--gate", "off"]
TOKEN = "test-token-0123456789abcdef"
START_TIMEOUT_S = 90.0


def server_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CTM_MCP_AUTH_TOKEN"}
    env.setdefault("MUJOCO_GL", "egl")
    env.update(extra)
    return env


@dataclass
class HttpServer:
    """A ``ctm-mcp-server --http`` subprocess."""

    proc: subprocess.Popen
    url: str
    stderr_path: Path
    log_dir: Path

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def start_http_server(workdir: Path, *args: str, env: dict[str, str] | None = None) -> HttpServer:
    """Start the server on a free loopback port and wait until it says where it listens."""
    workdir.mkdir(parents=True, exist_ok=True)
    log_dir = workdir / "runs"
    err_path = workdir / "server.stderr"
    err = open(err_path, "wb")
    argv = [*SERVER, "--sim", "--http", "--port", "0", "--log-dir", str(log_dir), *_gate_args(args), *args]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                            env=env or server_env())
    err.close()
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        m = re.search(r"serving (http://\S+/mcp)", err_path.read_text(errors="replace"))
        if m:
            return HttpServer(proc, m.group(1), err_path, log_dir)
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with {proc.returncode}: {err_path.read_text(errors='replace')}")
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"the server did not start in {START_TIMEOUT_S} s: {err_path.read_text(errors='replace')}")


@dataclass
class Remote:
    """A connected SDK ``Client``, callable from synchronous test code."""

    portal: anyio.from_thread.BlockingPortal
    client: Client
    transport: str
    stderr: Callable[[], str]
    extra: dict[str, Any] = field(default_factory=dict)

    def call(self, tool: str, arguments: dict[str, Any] | None = None, **kw: Any) -> Any:
        return self.portal.call(partial(self.client.call_tool, tool, arguments or {}, **kw))

    def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``await fn(client, *args)`` on the client's event loop."""
        return self.portal.call(fn, self.client, *args)

    def list_tools(self) -> Any:
        return self.portal.call(self.client.list_tools)

    def read_json(self, uri: str) -> Any:
        result = self.portal.call(self.client.read_resource, uri)
        return json.loads(result.contents[0].text)

    def ping(self) -> Any:
        return self.portal.call(self.client.send_ping)

    @property
    def log_path(self) -> Path:
        return Path(self.read_json("log://current")["path"])


@contextlib.contextmanager
def portal() -> Iterator[anyio.from_thread.BlockingPortal]:
    with anyio.from_thread.start_blocking_portal() as p:
        yield p


@contextlib.contextmanager
def stdio_remote(workdir: Path, *args: str, mode: str = "legacy") -> Iterator[Remote]:
    """The server launched by the SDK's ``stdio_client``; ``mode='legacy'`` is the initialize handshake desktop
    clients use today."""
    workdir.mkdir(parents=True, exist_ok=True)
    err_path = workdir / "server.stderr"
    params = StdioServerParameters(command=SERVER[0], args=[*SERVER[1:], "--sim", "--log-dir", str(workdir / "runs"),
                                                             *_gate_args(args), *args], env=server_env())
    with portal() as p, open(err_path, "w") as err:
        client = Client(stdio_client(params, errlog=err), mode=mode, read_timeout_seconds=120)
        with p.wrap_async_context_manager(client) as connected:
            yield Remote(p, connected, "stdio", lambda: err_path.read_text(errors="replace"))


@contextlib.contextmanager
def http_remote(url: str, *, token: str | None = None, stderr: Callable[[], str] = lambda: "") -> Iterator[Remote]:
    headers = {"Authorization": f"Bearer {token}"} if token else None
    with portal() as p:
        http = create_mcp_http_client(headers=headers)
        client = Client(streamable_http_client(url, http_client=http), read_timeout_seconds=120)
        with p.wrap_async_context_manager(client) as connected:
            yield Remote(p, connected, "http", stderr)
        p.call(http.aclose)


def http_post(url: str, body: Any, headers: dict[str, str] | None = None) -> httpx2.Response:
    """One raw POST (no MCP client), for the security checks."""
    base = {"content-type": "application/json", "accept": "application/json, text/event-stream"}
    return httpx2.post(url, json=body, headers={**base, **(headers or {})}, timeout=30)


INITIALIZE = {"jsonrpc": "2.0", "id": 1, "method": "initialize",
              "params": {"protocolVersion": "2025-06-18", "capabilities": {},
                         "clientInfo": {"name": "pytest", "version": "0"}}}

