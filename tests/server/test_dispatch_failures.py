"""What dispatch makes of a robot that goes wrong: a diverged simulation (raised, or reported by the skill), a robot
error, a bug; each is an error result, and the server stays consistent and keeps serving."""

from __future__ import annotations

import anyio
import pytest
from mcp import Client

from ctm_mcp.robot import Reason, RobotError, SimulationDivergedError, SkillOutcome
from ctm_mcp.server.app import build_server
from ctm_mcp.server.session import RobotSession


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    s = RobotSession.open(log_dir=tmp_path_factory.mktemp("failures"))
    yield s
    s.close()


def _call(session: RobotSession, tool: str, args: dict) -> dict:
    async def go() -> dict:
        async with Client(build_server(session.dispatcher)) as c:
            r = await c.call_tool(tool, args)
            after = await c.call_tool("query_scene", {})
            return {"result": r, "after": after.structured_content}

    return anyio.run(go)


@pytest.mark.parametrize("behaviour, code, needle", [
    (SimulationDivergedError("NaN in qacc at t=3.2 s"), "diverged", "restored"),
    (SkillOutcome("navigate", False, Reason.DIVERGED, "the physics diverged; restored to t=2.0 s"), "diverged",
     "restored"),
    (RobotError("the scene lost its floor"), "failed", "floor"),
    (ZeroDivisionError("a bug"), "internal", "ZeroDivisionError"),
    (SkillOutcome("navigate", False, Reason.COLLISION, "stopped on contact: left knee with the table"), "unsafe",
     "contact"),
])
def test_robot_failures_become_error_results(session, monkeypatch, behaviour, code, needle):
    def run(call, **kwargs):      # the robot running the bound move_to
        if isinstance(behaviour, BaseException):
            raise behaviour
        return behaviour

    monkeypatch.setattr(session.robot, "run", run)
    monkeypatch.setattr(session.robot, "stop", lambda: SkillOutcome("stop", True, Reason.OK, "stopped"))
    out = _call(session, "move_to", {"target": "table"})
    result = out["result"]
    assert result.is_error and result.structured_content["error"] == code, result.content[-1].text
    assert needle in result.structured_content["message"] and result.structured_content["hint"]
    assert out["after"]["robot"]["busy"] is None and out["after"]["robot"]["estop_latched"] is False
    monkeypatch.undo()
    assert not _call(session, "move_to", {"target": "user"})["result"].is_error


def test_a_failing_observer_never_breaks_a_motion(session, monkeypatch):
    calls = {"n": 0}

    def broken_sample(*args, **kwargs):
        calls["n"] += 1
        raise RuntimeError("sensor unplugged")

    monkeypatch.setattr(session.robot, "joint_state_sample", broken_sample)
    out = _call(session, "move_to", {"target": "table"})
    assert not out["result"].is_error and out["result"].structured_content["reason"] == "reached"
    assert calls["n"] > 10
