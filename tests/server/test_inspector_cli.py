"""The official MCP Inspector's CLI (npm ``@modelcontextprotocol/inspector``, ``mcp-inspector --cli``) against the
real server over stdio: a client nobody here wrote, run as a user would run it from a shell.

Each call is one ``mcp-inspector --cli ctm-mcp-server --sim ... --method M`` invocation: the Inspector spawns the
server, initialises, makes the one request, prints the result as JSON and exits (0, or non-zero for an error
result), so every call below is a fresh session. The Inspector's client (``@modelcontextprotocol/client``) checks
each result's structured content against the tool's listed ``outputSchema``.

Needs ``node`` and the Inspector installed by ``npm ci`` in ``tests/ts_client`` (``.ci/run`` does it); skipped
otherwise.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from server_harness import server_env

TS_DIR = Path(__file__).resolve().parents[1] / "ts_client"
INSPECTOR = TS_DIR / "node_modules" / ".bin" / "mcp-inspector"
TIMEOUT_S = 180


def _server_command() -> list[str]:
    script = Path(sys.executable).with_name("ctm-mcp-server")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "ctm_mcp.server.cli"]


@pytest.fixture(scope="module")
def inspect(tmp_path_factory: pytest.TempPathFactory):
    if shutil.which("node") is None:
        pytest.skip("node is not installed: the MCP Inspector CLI tests need Node.js")
    if not INSPECTOR.is_file():
        pytest.skip(f"@modelcontextprotocol/inspector is not installed: run `npm ci` in {TS_DIR}")
    logs = tmp_path_factory.mktemp("inspector-logs")
    home = tmp_path_factory.mktemp("inspector-home")  # whatever the Inspector keeps of its own goes here

    def run(*method: str, server_args: tuple[str, ...] = ("--gate", "off")) -> tuple[int, dict]:
        p = subprocess.run([str(INSPECTOR), "--cli", *_server_command(), "--sim", *server_args, "--log-dir",
                            str(logs), *method], cwd=TS_DIR, capture_output=True, text=True, timeout=TIMEOUT_S,
                           env=server_env(HOME=str(home)))
        try:
            return p.returncode, json.loads(p.stdout)
        except json.JSONDecodeError:
            pytest.fail(f"the Inspector printed no JSON (exit {p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")

    run.logs = logs  # type: ignore[attr-defined]
    return run


def test_the_inspector_lists_every_tool_with_its_schemas(inspect) -> None:
    from ctm_mcp.schemas.vocabulary import TOOL_NAMES

    rc, out = inspect("--method", "tools/list")
    assert rc == 0
    tools = {t["name"]: t for t in out["tools"]}
    assert set(tools) == set(TOOL_NAMES)
    for name, tool in tools.items():
        assert tool["inputSchema"]["type"] == "object" and tool.get("outputSchema"), name
        assert tool.get("description"), name


def test_the_inspector_reads_the_scene_and_drives_the_robot(inspect) -> None:
    rc, scene = inspect("--method", "tools/call", "--tool-name", "query_scene")
    assert rc == 0 and scene["isError"] is False
    names = {o["name"] for o in scene["structuredContent"]["objects"]}
    assert "coke" in names and scene["structuredContent"]["robot"]["location"] == "user"
    assert scene["content"][0]["type"] == "text" and "coke" in scene["content"][0]["text"]
    rc, moved = inspect("--method", "tools/call", "--tool-name", "move_to", "--tool-arg", "target=table")
    assert rc == 0 and moved["isError"] is False
    report = moved["structuredContent"]
    assert report["success"] is True and report["reason"] == "reached"
    assert report["robot"]["location"] == "table"
    assert report["duration_s"] > 1.0                      # simulated time went by: the robot drove there


@pytest.mark.parametrize(("args", "code"), [
    (("--tool-name", "grasp", "--tool-arg", "object=unicorn"), "unknown_target"),
    (("--tool-name", "grasp", "--tool-arg", "object=1"), "invalid_arguments"),        # a number, not a name
    (("--tool-name", "move_to", "--tool-arg", "x=NaN", "y=0"), "invalid_arguments"),
    (("--tool-name", "place", "--tool-arg", "location=table"), "infeasible"),         # nothing held
])
def test_bad_calls_from_the_inspector_are_clear_error_results(inspect, args: tuple[str, ...], code: str) -> None:
    rc, out = inspect("--method", "tools/call", *args)
    assert rc != 0 and out["isError"] is True            # the CLI exits non-zero for an error result
    fail = out["structuredContent"]
    assert fail["error"] == code, fail
    assert fail["message"] and fail["hint"]
    assert out["content"][0]["text"].startswith("Error: ")


def test_the_gate_answers_the_inspector(inspect) -> None:
    """``assess`` with the trained gate: the verdict, for a call the checks pass."""
    rc, out = inspect("--method", "tools/call", "--tool-name", "assess", "--tool-arg", "tool=move_to",
                      'arguments={"target": "table"}', server_args=("--gate", "on"))
    assert rc == 0 and out["isError"] is False, out
    verdict = out["structuredContent"]
    assert verdict["source"] == "gate" and verdict["decision"] in ("execute", "refuse"), verdict
    assert 0.0 <= verdict["p_success"] <= 1.0 and verdict["slabs"] >= 1, verdict
