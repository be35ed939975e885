"""The trained thinking layer gating motions, through the MCP protocol: the real server with the weights that ship
in the package, the SDK's own client, the real simulation.

* ``--gate on``: a reachable grasp executes. A grasp of an object far out of reach and a move into the table are
  refused by the robot's precondition checks (``infeasible``) before the gate is asked: nothing moves and no gate
  decision is made. With γ = 1 the gate refuses every feasible call (a certainty never reaches 1), and nothing moves.
* ``--gate shadow``: feasible calls run anyway, and the log holds each verdict beside the real outcome.
"""

from __future__ import annotations

import subprocess
import time

import pytest
from server_harness import SERVER, server_env, stdio_remote

from ctm_mcp.server.replay import read_session

SCENE = "coke on table at back, pepsi on table"
GATE_FIELDS = ("decision", "predicted", "certainty", "epsilon", "gamma", "slabs", "ticks", "branches", "winner",
               "latency_ms")


@pytest.fixture(scope="module")
def gated(module_dir):
    with stdio_remote(module_dir / "on", "--gate", "on", "--scene", SCENE) as remote:
        yield remote


@pytest.fixture(scope="module")
def shadow(module_dir):
    with stdio_remote(module_dir / "shadow", "--gate", "shadow", "--scene", SCENE) as remote:
        yield remote


def _scene(remote) -> dict:
    return remote.call("query_scene").structured_content


def _object(scene: dict, name: str) -> dict:
    return next(o for o in scene["objects"] if o["name"] == name)


def test_assess_is_listed_as_read_only(gated):
    tools = {t.name: t for t in gated.list_tools().tools}
    assert tools["assess"].annotations.read_only_hint is True
    assert "p_success" in tools["assess"].output_schema["anyOf"][0]["properties"]


def test_a_reachable_call_executes_with_its_verdict_in_the_result(gated):
    result = gated.call("move_to", {"target": "table"})
    assert not result.is_error, result.content
    gate = result.structured_content["gate"]
    assert gate["decision"] == "execute" and gate["predicted"] == "success"
    for name in GATE_FIELDS:
        assert gate[name] is not None, name
    assert gate["certainty"] >= gate["gamma"] and 0.0 < gate["epsilon"] < 1.0
    assert 1 <= gate["slabs"] <= 3 and gate["ticks"] == 6 * gate["slabs"] and gate["branches"] == 3

    grasp = gated.call("grasp", {"object": "pepsi"})
    assert not grasp.is_error, grasp.content
    assert grasp.structured_content["reason"] == "grasped"
    assert grasp.structured_content["gate"]["decision"] == "execute"


def test_a_grasp_far_out_of_reach_is_refused_by_the_checks_and_nothing_moves(gated):
    before = _scene(gated)
    assert before["robot"]["location"] == "table"
    result = gated.call("grasp", {"object": "coke", "hand": "left"})
    assert result.is_error
    failure = result.structured_content
    assert failure["error"] == "infeasible" and failure["motion"]["reason"] == "unreachable", failure
    assert failure["motion"]["gate"] is None and failure.get("gate") is None      # the gate was never asked
    after = _scene(gated)
    assert after["sim_time_s"] == before["sim_time_s"]                 # not one physics step ran
    assert _object(after, "coke")["position"] == _object(before, "coke")["position"]
    assert after["robot"]["base"] == before["robot"]["base"]
    assert gated.read_json("ctm://last_trace")["tool"] != "grasp" or \
        gated.read_json("ctm://last_trace")["arguments"].get("object") != "coke"


def test_a_move_into_the_table_is_refused_by_the_checks_and_nothing_moves(gated):
    before = _scene(gated)
    result = gated.call("move_to", {"x": 1.45, "y": 0.0, "yaw": 0.0})
    assert result.is_error
    failure = result.structured_content
    assert failure["error"] == "infeasible" and failure["motion"]["reason"] == "no_path", failure
    assert "furniture" in failure["message"] and failure["motion"]["gate"] is None
    after = _scene(gated)
    assert after["sim_time_s"] == before["sim_time_s"] and after["robot"]["base"] == before["robot"]["base"]


def test_the_gate_refuses_when_its_certainty_falls_short_and_nothing_moves(module_dir):
    with stdio_remote(module_dir / "strict", "--gate", "on", "--gamma", "1.0", "--scene", SCENE) as remote:
        before = _scene(remote)
        result = remote.call("move_to", {"target": "table"})
        assert result.is_error
        failure = result.structured_content
        assert failure["error"] == "refused_by_gate" and "predicts" in failure["message"], failure
        assert failure["gate"]["decision"] == "refuse" and failure["gate"]["gamma"] == 1.0
        assert failure["gate"]["slabs"] >= 1 and failure["gate"]["certainty"] < 1.0
        after = _scene(remote)
        assert after["sim_time_s"] == before["sim_time_s"] and after["robot"]["base"] == before["robot"]["base"]


def test_assess_judges_without_moving_or_thinking_on(gated):
    before = _scene(gated)
    far = gated.call("assess", {"tool": "grasp", "arguments": {"object": "coke"}})
    assert not far.is_error, far.content
    report = far.structured_content
    # Infeasible: answered by the checks, with their reason; the thinking layer is not asked.
    assert report["source"] == "checks" and report["reason"] == "unreachable" and report["decision"] == "refuse"
    assert report["p_success"] == 0.0 and report["predicted"] == "infeasible" and report["slabs"] == 0
    # the sentence says who refuses, and passes on the checks' advice
    assert far.content[0].text.startswith("The precondition checks would refuse grasp (unreachable): ")
    assert report["message"] in far.content[0].text
    home = gated.call("assess", {"tool": "move_to", "arguments": {"target": "user"}})
    judged = home.structured_content
    assert home.content[0].text.startswith(f"The gate would {judged['decision']} move_to: it predicts ")
    assert judged["source"] == "gate" and judged["slabs"] >= 1 and 0.0 <= judged["p_success"] <= 1.0
    assert abs(sum(judged["probabilities"].values()) - 1.0) < 1e-3
    assert _scene(gated)["sim_time_s"] == before["sim_time_s"]
    bad = gated.call("assess", {"tool": "grasp", "arguments": {"object": "cokee"}})
    assert bad.is_error and bad.structured_content["error"] == "unknown_target"


def test_unknown_names_are_rejected_before_the_gate(gated):
    result = gated.call("grasp", {"object": "unicorn"})
    assert result.is_error and result.structured_content["error"] == "unknown_target"
    assert result.structured_content.get("gate") is None


def test_last_trace_resource_shows_the_slabs(gated):
    gated.call("move_to", {"target": "table"})
    trace = gated.read_json("ctm://last_trace")
    assert trace["tool"] == "move_to" and trace["outcome"] is not None
    assert len(trace["trace"]) == trace["slabs"]
    for slab in trace["trace"]:
        assert {"consensus_certainty", "epsilon", "affect_norm", "branch_certainty"} <= set(slab)
        assert len(slab["branch_certainty"]) == trace["branches"]


def test_shadow_mode_runs_feasible_calls_and_logs_verdict_against_outcome(shadow):
    assert not shadow.call("move_to", {"target": "table"}).is_error
    result = shadow.call("grasp", {"object": "coke"})
    # Refused by the checks, in shadow mode too: the coke is out of reach, and no gate decision is logged.
    assert result.is_error and result.structured_content["error"] == "infeasible"
    assert result.structured_content["motion"]["reason"] == "unreachable"
    assert result.structured_content["motion"]["gate"] is None
    grasp = shadow.call("grasp", {"object": "pepsi"})           # feasible: decided, logged, and run whatever it said
    assert grasp.structured_content.get("gate") or grasp.structured_content["motion"]["gate"]
    deadline = time.monotonic() + 5.0           # gate records reach the file on the log writer's flush timer
    while len(gates := read_session(shadow.log_path).gates) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(gates) == 2
    for g in gates:
        assert g["mode"] == "shadow" and g["predicted"] in ("success", "infeasible", "unsafe", "fail")
        assert g["outcome"] in ("success", "unsafe", "fail")
        assert g["agrees"] == (g["predicted"] == g["outcome"])
        assert g["trace"] and all("epsilon" in slab for slab in g["trace"])
    assert [g["tool"] for g in gates] == ["move_to", "grasp"]


def test_the_server_refuses_to_start_without_its_weights(tmp_path):
    p = subprocess.run([*SERVER, "--sim", "--gate", "on", "--gate-weights", str(tmp_path / "none.pt"),
                        "--log-dir", str(tmp_path)], capture_output=True, text=True, timeout=120, env=server_env(),
                       stdin=subprocess.DEVNULL)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert "weights" in line and "--gate off" in line


def test_assess_needs_the_gate(module_dir):
    with stdio_remote(module_dir / "off", "--gate", "off", "--scene", "coke on table") as remote:
        result = remote.call("assess", {"tool": "move_to", "arguments": {"target": "table"}})
        assert result.is_error and result.structured_content["error"] == "not_available"


def test_a_deadline_before_the_first_slab_refuses_and_nothing_moves(module_dir):
    with stdio_remote(module_dir / "deadline", "--gate", "on", "--scene", "coke on table",
                      "--gate-deadline-ms", "0.001") as remote:
        before = remote.call("query_scene", {}).structured_content["robot"]["base"]
        result = remote.call("move_to", {"target": "table"})
        assert result.is_error and result.structured_content["error"] == "refused_by_gate"
        gate = result.structured_content["gate"]
        assert gate["decision"] == "refuse" and gate["slabs"] == 0
        assert gate["details"]["timed_out"] is True and gate["details"]["reason"] == "timeout"
        assert "deadline expired" in result.structured_content["message"]
        assert gate["latency_ms"] < 300.0                  # it did not think on past the deadline
        after = remote.call("query_scene", {}).structured_content["robot"]["base"]
        assert after == before                             # the robot held still
        trace = remote.read_json("ctm://last_trace")
        assert trace["timed_out"] is True and trace["decision"] == "refuse" and trace["reason"] == "timeout"


def test_the_server_takes_the_weights_own_gamma_and_epsilon0_unless_asked_for_others(tmp_path) -> None:
    """ctm-mcp-train chooses γ and the halting threshold ε0 on the file's validation split and saves them in the
    file's config; the server's gate runs with the paper's constants for everything else and with those, or the
    ones --gamma and a config override ask for."""
    from ctm_mcp.ctm import ContinuousThoughtMachine, CTMConfig, load_weights, save_weights
    from ctm_mcp.robot.sensors import GATE_INPUT_SIZES
    from ctm_mcp.server.gate.thinking import ThinkingGate

    gate_config = CTMConfig.preset("paper", **GATE_INPUT_SIZES).with_overrides({"gamma": 0.61, "epsilon0": 0.55})
    save_weights(ContinuousThoughtMachine(gate_config), tmp_path / "g.pt")
    own = ThinkingGate("shadow", weights=tmp_path / "g.pt")
    assert own.gamma == 0.61
    assert own.gate.config.epsilon0 == own.gate.modulator.epsilon0 == 0.55
    assert ThinkingGate("on", weights=tmp_path / "g.pt", gamma=0.3).gamma == 0.3
    assert ThinkingGate("on", weights=tmp_path / "g.pt", config_overrides={"epsilon0": 0.7}).gate.config.epsilon0 \
        == 0.7
    assert load_weights(tmp_path / "g.pt", config=gate_config.with_overrides({"gamma": 0.2})).trained_config.gamma \
        == 0.61
