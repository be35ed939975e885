"""The official MCP TypeScript SDK's client against the real server, over stdio and over streamable HTTP.

``tests/ts_client/drive.mjs`` connects with the SDK's ``Client`` (``StdioClientTransport`` spawning
``ctm-mcp-server --sim``, or ``StreamableHTTPClientTransport`` to a running ``--http`` server), lists the tools and
runs the coke task and a set of failing calls; this module runs it once per transport and asserts on what it printed.
``Client.callTool`` checks the structured content of every result, error results included, against the tool's
``outputSchema`` and throws ``MCP error -32602`` when it does not match: so each failure below must arrive as an
``isError`` result, with our message and hint, and must not have thrown.

Needs ``node`` and the SDK installed by ``npm ci`` in ``tests/ts_client`` (``.ci/run`` does it); skipped otherwise.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ctm_mcp.server.app import failure_sentence
from server_harness import server_env, start_http_server

TS_DIR = Path(__file__).resolve().parents[1] / "ts_client"
DRIVER = TS_DIR / "drive.mjs"
SDK = TS_DIR / "node_modules" / "@modelcontextprotocol" / "sdk" / "package.json"
RUN_TIMEOUT_S = 240
# The gate decides on every motion (as in examples/coke_task.py) with a deadline no loaded test machine reaches, so
# it never refuses a step of the coke task for want of time.
GATE = ("--gate", "on", "--gate-deadline-ms", "60000")

#: step name -> the failure code it must come back with
FAILURES = {
    "unknown_object": "unknown_target",     # grasp object=unicorn
    "nan_number": "invalid_arguments",      # x: NaN, which JSON.stringify sends as null
    "nan_string": "invalid_arguments",      # x: "NaN"
    "infinity_string": "invalid_arguments",  # y: "-Infinity"
    "checks_refusal": "infeasible",         # grasp of a coke out of reach: the precondition checks refuse it
    "estop_latched": "estop_latched",       # move_to after stop
}


def _node() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the TypeScript SDK client tests need Node.js 18 or newer")
    if not SDK.is_file():
        pytest.skip(f"@modelcontextprotocol/sdk is not installed: run `npm ci` in {TS_DIR}")
    return node


def _server_command() -> list[str]:
    """``ctm-mcp-server`` from the running interpreter's environment (the venv's console script)."""
    script = Path(sys.executable).with_name("ctm-mcp-server")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "ctm_mcp.server.cli"]


def _drive(node: str, *args: str) -> dict:
    p = subprocess.run([node, str(DRIVER), *args], cwd=TS_DIR, capture_output=True, text=True,
                       timeout=RUN_TIMEOUT_S, env=server_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 0, f"drive.mjs exited with {p.returncode}:\n{p.stderr[-4000:]}"
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module", params=["stdio", "http"])
def run(request: pytest.FixtureRequest, module_dir: Path) -> dict:
    node = _node()
    workdir = module_dir / request.param
    if request.param == "stdio":
        out = _drive(node, "stdio", *_server_command(), "--sim", "--log-dir", str(workdir / "runs"), *GATE)
    else:
        server = start_http_server(workdir, *GATE)
        try:
            out = _drive(node, "http", server.url)
        finally:
            server.stop()
    out["by_name"] = {s["name"]: s for s in out["steps"]}
    return out


def _accepted(step: dict) -> dict:
    """The step came back as a result the TS client accepted (no -32602, nothing thrown)."""
    assert step["threw"] is None, f"{step['name']}: the TS client threw: {step['threw']}"
    return step


def test_every_tool_publishes_report_or_failure(run):
    from ctm_mcp.schemas import tools as T

    tools = {t["name"]: t for t in run["tools"]}
    assert list(tools) == list(T.TOOL_NAMES)
    for name, tool in tools.items():
        assert tool["outputType"] == "object", name
        assert tool["outputAnyOf"] == [T.TOOL_RESULTS[name].__name__, "ToolFailure"], name


def test_the_coke_task_succeeds(run):
    steps = run["by_name"]
    for name, reason in (("task_move_table", "reached"), ("task_grasp_coke", "grasped"),
                         ("task_move_user", "reached"), ("task_place_user", "placed")):
        step = _accepted(steps[name])
        assert step["isError"] is False, f"{name}: {step['text']}"
        report = step["structuredContent"]
        assert report["success"] is True and report["reason"] == reason, name
        assert report["gate"]["decision"] in ("execute", "safe_pass"), name
        assert step["progress"] > 0, f"{name}: no progress notifications reached the TS client"
    assert steps["task_place_user"]["structuredContent"]["robot"]["holding"] == {"left": None, "right": None}
    after = _accepted(steps["scene_after"])["structuredContent"]
    coke = next(o for o in after["objects"] if o["name"] == "coke")
    assert coke["location"] == "user" and coke["held_by"] is None


@pytest.mark.parametrize("name", list(FAILURES))
def test_failures_are_error_results_the_ts_client_accepts(run, name):
    step = _accepted(run["by_name"][name])
    failure = step["structuredContent"]
    assert step["isError"] is True, step["text"]
    assert failure["error"] == FAILURES[name] and failure["tool"] == step["tool"]
    assert failure["message"] and failure["hint"]
    # The text block, for clients that read only text: the sentence with our message and hint, then the same JSON.
    sentence, _, body = step["text"].partition("\n")
    assert sentence == failure_sentence(failure["message"], failure["hint"])
    assert json.loads(body) == failure
    assert step["contentTypes"] == ["text"]


def test_the_failure_messages_say_what_went_wrong(run):
    steps = run["by_name"]
    assert "unicorn" in steps["unknown_object"]["structuredContent"]["message"]
    # The TS client sends NaN as null: x is then missing, and the pose needs both x and y.
    assert steps["nan_number"]["args"] == {"x": None, "y": 0}
    assert "both 'x' and 'y'" in steps["nan_number"]["structuredContent"]["message"]
    assert "x: Input should be a finite number" in steps["nan_string"]["structuredContent"]["message"]
    assert "y: Input should be a finite number" in steps["infinity_string"]["structuredContent"]["message"]
    refusal = steps["checks_refusal"]["structuredContent"]
    assert refusal["motion"]["reason"] == "unreachable" and refusal["motion"]["gate"] is None
    assert "reach" in refusal["message"] and refusal["hint"]
    assert "emergency stop is latched" in steps["estop_latched"]["structuredContent"]["message"]
    assert "resume" in steps["estop_latched"]["structuredContent"]["hint"]


def test_the_server_carries_on_after_the_failures(run):
    steps = run["by_name"]
    assert _accepted(steps["gate_move_table"])["isError"] is False
    assert _accepted(steps["estop_stop"])["structuredContent"]["estop_latched"] is True
    assert _accepted(steps["estop_resume"])["structuredContent"]["was_latched"] is True
    scene = _accepted(steps["after_resume"])["structuredContent"]
    assert scene["robot"]["estop_latched"] is False and scene["robot"]["location"] == "table"
    coke = next(o for o in scene["objects"] if o["name"] == "coke")
    assert coke["location"] == "table" and coke["held_by"] is None   # the refused grasp moved nothing


def test_a_json_number_beyond_a_double_is_invalid_arguments(run):
    """1e400 (no JavaScript value: sent as raw JSON text over HTTP) is read as infinity and refused; the result
    passes the TS SDK's own validator against the listed outputSchema."""
    if run["transport"] != "http":
        pytest.skip("raw JSON-RPC text is sent over HTTP only (the stdio transport serialises JavaScript values)")
    step = _accepted(run["by_name"]["huge_number_raw"])
    assert step["httpStatus"] == 200 and step["schemaValid"] is True, step.get("schemaError")
    assert step["isError"] is True and step["structuredContent"]["error"] == "invalid_arguments"
    assert "x: Input should be a finite number" in step["structuredContent"]["message"]
