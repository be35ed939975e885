"""``ctm-mcp-server --base floating``: the free-floating G1 behind the same tools, driven over stdio by the SDK's own
client, the gate in shadow mode (it judges and logs every motion and refuses none: the shipped weights were trained on
the planar body and refuse good floating-body calls, see docs/eval/floating-oracle-shadow.md): a grasp where it
stands, a walk e-stopped half-way, a walk carrying the can, a place, a look; an infeasible call refused by the
floating checks. The MCAP log says which body it was, its joint states carry the pelvis's six coordinates, and
``ctm-mcp-replay --rerun`` reproduces the session exactly from the log alone."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import anyio
import pytest
from server_harness import server_env, stdio_remote

from ctm_mcp.robot.floating_kitchen import FLOATING_BASE_JOINTS
from ctm_mcp.server import replay

SCENE = "coke on table, robot at table"


async def _drive(client: Any) -> dict[str, Any]:
    seen: dict[str, Any] = {}

    async def call(name: str, tool: str, args: dict) -> Any:
        seen[name] = (await client.call_tool(tool, args)).structured_content
        return seen[name]

    await call("scene", "query_scene", {})
    await call("refused", "place", {"location": "table"})           # nothing held: the checks refuse it
    await call("assessed", "assess", {"tool": "grasp", "arguments": {"object": "coke"}})
    await call("grasp", "grasp", {"object": "coke"})
    await call("state", "get_robot_state", {})
    started = anyio.Event()
    out: dict = {}

    async def on_progress(progress: float, *_: object) -> None:
        if progress >= 0.2:
            started.set()

    async def walk() -> None:
        out["walk"] = (await client.call_tool("move_to", {"target": "user"},
                                              progress_callback=on_progress)).structured_content

    async with anyio.create_task_group() as tg:
        tg.start_soon(walk)
        with anyio.fail_after(120):
            await started.wait()
        await client.call_tool("stop", {})
    seen["stopped"] = out["walk"]
    await call("resume", "resume", {})
    await call("user", "move_to", {"target": "user"})
    await call("place", "place", {"location": "user"})
    await call("look", "look", {"width": 64, "height": 48})
    return seen


@pytest.fixture(scope="module")
def recorded(module_dir: Path) -> tuple[Path, dict[str, Any]]:
    with stdio_remote(module_dir / "server", "--base", "floating", "--gate", "shadow", "--gate-deadline-ms", "20000",
                      "--scene", SCENE) as remote:
        path = remote.log_path
        seen = remote.run(_drive)
    return path, seen


def test_the_floating_body_serves_the_tools(recorded):
    _, seen = recorded
    assert seen["scene"]["robot"]["location"] == "table"
    assert seen["refused"]["error"] == "infeasible" and seen["refused"]["motion"]["reason"] == "hand_empty"
    assessed = seen["assessed"]                                      # feasible: the gate's verdict, nothing moved
    assert assessed["source"] == "gate" and 0.0 <= assessed["p_success"] <= 1.0, assessed
    assert seen["grasp"]["reason"] == "grasped", seen["grasp"]
    state = seen["state"]
    assert state["joint_names"][:6] == list(FLOATING_BASE_JOINTS)
    assert 0.7 < state["position"][2] < 0.85                    # the pelvis stands at its height, on its own feet
    balance = state["balance"]
    assert balance["imu_gravity"][2] < -0.99 and min(balance["foot_forces_n"]) > 50.0, balance
    assert seen["stopped"]["error"] == "stopped", seen["stopped"]
    assert seen["user"]["reason"] == "reached" and seen["place"]["reason"] == "placed", (seen["user"], seen["place"])
    verdict = seen["user"]["gate"]                                  # judged and logged, not refused
    assert verdict["mode"] == "shadow" and 0.0 <= verdict["probabilities"]["success"] <= 1.0, verdict
    assert seen["look"]["width"] == 64


def test_the_log_carries_the_floating_body(recorded):
    path, _ = recorded
    rec = replay.read_session(path)
    assert rec.metadata["session"]["base"] == "floating"
    js = rec.joint_states[-1]
    assert js["names"][:6] == list(FLOATING_BASE_JOINTS) and 0.7 < js["position"][2] < 0.85
    assert abs(js["base_x"] - js["position"][0]) < 1e-6


def test_rerun_of_the_floating_session_is_exact(recorded):
    path, _ = recorded
    p = subprocess.run([sys.executable, "-m", "ctm_mcp.server.replay", str(path), "--rerun", "--quiet"],
                       capture_output=True, text=True, env=server_env(), timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.splitlines()[-1].startswith("rerun: exact"), p.stdout
