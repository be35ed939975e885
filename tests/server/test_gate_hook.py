"""The gate hook in dispatch: what a gate gets before a motion (call id, tool, validated arguments, the robot, on the
robot thread), what a refusal does in mode ``on`` and in mode ``shadow``, and what reaches ``/ctm/gate``."""

from __future__ import annotations

import threading

import anyio
import pytest
from mcp import Client

from ctm_mcp.schemas import log as L
from ctm_mcp.schemas import tools as T
from ctm_mcp.server.app import build_server
from ctm_mcp.server.gate import GateVerdict
from ctm_mcp.server.replay import read_session
from ctm_mcp.server.session import RobotSession


class RecordingGate:
    """Refuses every grasp; records what it was given."""

    def __init__(self, mode: str) -> None:
        self.mode = mode
        self.before: list[tuple] = []
        self.after: list[tuple] = []

    def before_motion(self, call_id, tool, arguments, robot):
        self.before.append((call_id, tool, arguments, type(robot).__name__, threading.current_thread().name,
                            robot.scene_state()["robot"]["location"]))
        if tool == T.TOOL_GRASP:
            return GateVerdict("refuse", "predicted infeasible: the coke is out of reach", predicted="infeasible",
                               certainty=0.9, probabilities={"success": 0.05, "infeasible": 0.9, "unsafe": 0.03,
                                                             "fail": 0.02}, latency_ms=1.5, details={"slabs": 2})
        return GateVerdict("execute", predicted="success", certainty=0.8)

    def after_motion(self, call_id, tool, arguments, verdict, outcome, is_error):
        self.after.append((call_id, tool, verdict.decision if verdict else None,
                           outcome.reason.value if outcome is not None else None, is_error))
        return L.GateMsg(call_id=call_id, tool=tool, arguments=arguments.model_dump(), decision=verdict.decision,
                         predicted=verdict.predicted, certainty=verdict.certainty, mode=self.mode,
                         outcome=outcome.outcome_class if outcome is not None else None, outcome_is_error=is_error)


@pytest.mark.parametrize("mode", ["on", "shadow"])
def test_gate_hook(tmp_path, mode):
    gate = RecordingGate(mode)
    session = RobotSession.open(log_dir=tmp_path, gate=gate)
    server = build_server(session.dispatcher)
    results: dict = {}

    async def drive() -> None:
        async with Client(server) as c:
            results["move"] = await c.call_tool("move_to", {"target": "table"})
            results["grasp"] = await c.call_tool("grasp", {"object": "coke", "hand": "right"})
            results["query"] = await c.call_tool("query_scene", {})  # not a motion: not gated
            results["bad"] = await c.call_tool("grasp", {"object": "coke", "hand": "both"})  # rejected first

    try:
        anyio.run(drive)
    finally:
        session.close()

    assert [b[1] for b in gate.before] == ["move_to", "grasp"]
    call_id, _, args, robot_type, thread, location = gate.before[1]
    assert isinstance(args, T.GraspArgs) and (args.object, args.hand) == ("coke", "right")
    assert robot_type == "KitchenRobot" and thread.startswith("robot") and location == "table"
    move = results["move"].structured_content
    assert move["gate"]["mode"] == mode and move["gate"]["decision"] == "execute"
    grasp = results["grasp"]
    holding = results["query"].structured_content["robot"]["holding"]
    if mode == "on":
        assert grasp.is_error and grasp.structured_content["error"] == "refused_by_gate"
        assert "out of reach" in grasp.structured_content["message"]
        assert grasp.structured_content["gate"]["predicted"] == "infeasible"
        assert holding["right"] is None, "a refused motion must not move"
        assert gate.after[1] == (call_id, "grasp", "refuse", None, True)
    else:
        assert not grasp.is_error and grasp.structured_content["gate"]["decision"] == "refuse"
        assert grasp.structured_content["gate"]["details"] == {"slabs": 2}
        assert holding["right"] == "coke", "shadow mode never refuses"
        assert gate.after[1] == (call_id, "grasp", "refuse", "grasped", False)

    rec = read_session(next(tmp_path.glob("session-*.mcap")))
    assert rec.session["gate_mode"] == mode
    gates = rec.gate_by_call()
    calls = {c["call_id"]: c for c in rec.calls}
    gated = {c for c, v in calls.items()
             if v["tool"] in ("move_to", "grasp") and (v.get("result") or {}).get("error") != "invalid_arguments"}
    assert set(gates) == gated
    assert gates[call_id]["decision"] == "refuse" and calls[call_id]["tool"] == "grasp"
