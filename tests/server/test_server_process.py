"""The server as a process: start-up errors (one line, non-zero exit, no traceback), a stdout that carries nothing
but the protocol, malformed requests, and what SIGINT, SIGTERM and SIGKILL leave in the session log."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest

from ctm_mcp.server.replay import read_session
from server_harness import INITIALIZE, SERVER, server_env


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*SERVER, *args], capture_output=True, text=True, timeout=timeout, env=server_env(),
                          stdin=subprocess.DEVNULL)


def _one_line_error(p: subprocess.CompletedProcess, status: int, *needles: str) -> str:
    assert p.returncode == status, (p.returncode, p.stderr)
    assert p.stdout == "" and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ctm-mcp-server: error: "), p.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------------------------------------------ start-up


def test_help_explains_every_flag():
    p = _run("--help")
    assert p.returncode == 0
    for flag in ("--sim", "--http", "--host", "--port", "--scene", "--seed", "--log-dir", "--config", "--gate",
                 "--auth-token", "--allowed-host", "CTM_MCP_AUTH_TOKEN", "8765", "127.0.0.1", "./runs"):
        assert flag in p.stdout, flag


def test_startup_errors_are_one_clear_line(tmp_path: Path):
    _one_line_error(_run("--sim", "--scene", "three bananas on the moon", "--log-dir", str(tmp_path)), 2,
                    "bad --scene", "bananas")
    _one_line_error(_run("--gate", "on", "--gate-weights", str(tmp_path / "missing.pt"), "--log-dir", str(tmp_path)),
                    2, "weights")
    _one_line_error(_run("--gate", "shadow", "--gate-weights", str(tmp_path / "missing.pt"), "--log-dir",
                         str(tmp_path)), 2, "weights")
    _one_line_error(_run("--config", str(tmp_path / "missing.toml")), 2, "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text('port = "eighty"\n')
    _one_line_error(_run("--config", str(bad)), 2, "port")
    bad.write_text("colour = 'blue'\n")
    _one_line_error(_run("--config", str(bad)), 2, "colour")
    _one_line_error(_run("--http", "--auth-token", "short"), 2, "too short")
    assert not (tmp_path / "runs").exists()
    p = _run("--sim", "--no-such-flag")
    assert p.returncode == 2 and "Traceback" not in p.stderr


def test_port_in_use_is_one_clear_line(tmp_path: Path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        line = _one_line_error(_run("--sim", "--http", "--port", str(port), "--log-dir", str(tmp_path)), 1,
                               "already in use")
        assert str(port) in line
    assert not list(tmp_path.glob("*.mcap")), "the port is checked before the sim is built"


def test_an_unwritable_log_dir_is_one_clear_line(tmp_path: Path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    _one_line_error(_run("--sim", "--log-dir", str(blocker / "runs")), 1, "cannot start")


def test_a_missing_model_is_one_clear_line(tmp_path: Path):
    # the robot layer looks for the G1 files of example-robot-data in site-packages: look nowhere
    code = ("import sys; from ctm_mcp.robot import assets; assets._candidate_roots = lambda: []; "
            "from ctm_mcp.server.cli import main; raise SystemExit(main(sys.argv[1:]))")
    p = subprocess.run([SERVER[0], "-c", code, "--sim", "--log-dir", str(tmp_path)], capture_output=True, text=True,
                       timeout=120, env=server_env(), stdin=subprocess.DEVNULL)
    _one_line_error(p, 1, "model files not found", "example-robot-data")


# ------------------------------------------------------------------------------------------------------ raw stdio


class RawStdio:
    """The server over stdio with hand-written JSON-RPC lines (no SDK client), to see exactly what it writes."""

    def __init__(self, log_dir: Path, *args: str) -> None:
        self.log_dir = log_dir
        self.stderr_path = log_dir.parent / f"{log_dir.name}.stderr"
        log_dir.parent.mkdir(parents=True, exist_ok=True)
        self._err = open(self.stderr_path, "wb")
        self.proc = subprocess.Popen([*SERVER, "--sim", "--log-dir", str(log_dir), *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self._err, env=server_env(), bufsize=0)
        self.lines: list[str] = []
        self._next_id = 100

    def send(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text.encode() + b"\n")
        self.proc.stdin.flush()

    def read(self) -> dict:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().decode()
        assert line, f"the server closed stdout; stderr: {self.stderr_path.read_text(errors='replace')}"
        self.lines.append(line)
        return json.loads(line)  # every line on stdout is one JSON-RPC message

    def request(self, method: str, params: dict | None = None) -> dict:
        self._next_id += 1
        rid = self._next_id
        self.send(json.dumps({"jsonrpc": "2.0", "id": rid, "method": method, "params": params or {}}))
        while True:
            msg = self.read()
            if msg.get("id") == rid:
                return msg

    def handshake(self) -> None:
        self.send(json.dumps(INITIALIZE))
        assert self.read()["result"]["serverInfo"]["name"] == "ctm-mcp"
        self.send(json.dumps({"jsonrpc": "2.0", "method": "notifications/initialized"}))

    def call(self, tool: str, arguments: dict | None = None) -> dict:
        return self.request("tools/call", {"name": tool, "arguments": arguments or {}})["result"]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._err.close()

    def log_file(self) -> Path:
        files = list(self.log_dir.glob("session-*.mcap"))
        assert len(files) == 1, files
        return files[0]


@pytest.fixture
def raw(tmp_path: Path):
    server = RawStdio(tmp_path / "runs")
    yield server
    server.close()


def test_stdout_carries_only_the_protocol_and_bad_requests_do_not_crash(raw: RawStdio):
    raw.handshake()
    raw.send("this is not json")
    raw.send('{"jsonrpc": "2.0", "id": 7, "method": "no/such/method", "params": {}}')
    raw.send('{"jsonrpc": "2.0", "id": 8, "method": "tools/call", "params": "not an object"}')
    raw.send('{"jsonrpc": "2.0", "id": 9, "method": "tools/call", "params": {"name": "move_to", "arguments": '
             '{"x": NaN, "y": 0}}}')
    raw.send('{"jsonrpc": "2.0", "id": 10, "method": "tools/call", "params": {"name": "move_to", "arguments": '
             '{"x": 1e999, "y": 0}}}')
    raw.send('{"jsonrpc": "2.0", "id": 11, "method": "tools/call", "params": {"name": "grasp", "arguments": '
             '{"object": "coke", "hand": "both"}}}')
    answers: dict[int, dict] = {}
    while len(answers) < 4:  # 8 is not a request the SDK can parse (params must be an object): it is dropped
        msg = raw.read()
        if isinstance(msg.get("id"), int):
            answers[msg["id"]] = msg
    assert answers[7]["error"]["code"] == -32601  # a protocol fault: a JSON-RPC error
    for rid in (9, 10, 11):  # bad arguments: an error *result*, nothing moved
        result = answers[rid]["result"]
        assert result["isError"] is True and result["structuredContent"]["error"] == "invalid_arguments", result
    scene = raw.call("query_scene")
    assert scene["isError"] is False and scene["structuredContent"]["robot"]["location"] == "user"
    moved = raw.call("move_to", {"target": "table"})
    assert moved["isError"] is False and moved["structuredContent"]["reason"] == "reached"
    assert all(json.loads(line)["jsonrpc"] == "2.0" for line in raw.lines)
    raw.proc.stdin.close()  # the client goes away: the server ends cleanly and finalises its log
    assert raw.proc.wait(timeout=30) == 0
    rec = read_session(raw.log_file())
    assert rec.finalised and "session_end" in rec.metadata
    assert [c["tool"] for c in rec.calls][-2:] == ["query_scene", "move_to"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_sigint_and_sigterm_finalise_the_log(raw: RawStdio, sig: int):
    raw.handshake()
    assert raw.call("move_to", {"target": "table"})["isError"] is False
    raw.proc.send_signal(sig)
    status = raw.proc.wait(timeout=30)
    assert status in (130, -signal.SIGINT) if sig == signal.SIGINT else status == -signal.SIGTERM
    rec = read_session(raw.log_file())
    assert rec.finalised and "session_end" in rec.metadata
    assert len(rec.joint_states) > 100 and rec.calls[-1]["tool"] == "move_to"
    assert "Traceback" not in raw.stderr_path.read_text(errors="replace")


@pytest.mark.parametrize("writer", ["process", "thread"])
def test_a_killed_server_leaves_a_readable_log(tmp_path: Path, writer: str):
    """SIGKILL of the server: with the writer process (the default) the log is finalised by it, with every call;
    with ``--log-writer thread`` the file is read up to its torn tail."""
    raw = RawStdio(tmp_path / "runs", "--log-writer", writer)
    try:
        raw.handshake()
        assert raw.call("move_to", {"target": "table"})["isError"] is False
        assert raw.call("look")["isError"] is False
        time.sleep(0.8)  # let the flusher hand the last chunk to the OS (at most every 0.5 s)
        os.kill(raw.proc.pid, signal.SIGKILL)
        assert raw.proc.wait(timeout=30) == -signal.SIGKILL
        if writer == "process":  # the writer process reads the end of its pipe, writes what it has, finalises
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not raw.log_file().read_bytes().endswith(b"\x89MCAP0\r\n"):
                time.sleep(0.05)
        rec = read_session(raw.log_file())
        assert rec.finalised == (writer == "process")
        assert [c["tool"] for c in rec.calls] == ["move_to", "look"]
        assert len(rec.joint_states) > 100 and rec.topic("/scene/objects") and rec.topic("/camera/head/rgb")
        assert rec.session["seed"] == "0"
    finally:
        raw.close()


def test_the_floating_body_with_the_shipped_gate_on_warns():
    from ctm_mcp.server.cli import body_gate_warning

    warning = body_gate_warning("floating", "on", None)     # the shipped weights, trained on the planar body
    assert warning is not None and "planar body" in warning and "--gate shadow" in warning
    assert body_gate_warning("floating", None, None) == warning  # the gate is on by default
    assert body_gate_warning("planar", "on", None) is None
    assert body_gate_warning("floating", "shadow", None) is None
    assert body_gate_warning("floating", "on", Path("floating_gate.pt")) is None
