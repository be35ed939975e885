"""The tool contract without a server process: argument models reject what must be rejected, result models carry
what the tools promise, the published output schemas accept both the reports and the failures, the configuration
merges file, environment and flags, and the gate hook's modes; and, in process (a real robot session, the SDK's
in-memory client), a tool that crashes comes back as an ``internal`` error result, not as ``invalid_arguments``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import anyio
import jsonschema
import pytest
from mcp import Client
from mcp.server.mcpserver import MCPServer
from pydantic import TypeAdapter, ValidationError

from ctm_mcp.schemas import tools as T
from ctm_mcp.server.app import failure_sentence
from ctm_mcp.server.config import AUTH_TOKEN_ENV, ConfigError, ServerConfig, is_loopback, load_config
from ctm_mcp.server.gate import GateUnavailableError, MotionGate, NoGate, make_gate

# ------------------------------------------------------------------------------------------------------ arguments


@pytest.mark.parametrize("args", [
    {"x": math.nan, "y": 0.0}, {"x": 0.0, "y": math.inf}, {"x": "nan", "y": 0.0}, {"x": "-inf", "y": 0.0},
    {"x": 1.0, "y": 2.0, "yaw": math.nan}, {"x": 1.0}, {"y": 1.0}, {}, {"yaw": 1.0},
    {"target": "table", "x": 1.0, "y": 2.0}, {"target": "table", "yaw": 0.5}, {"target": ""}, {"target": "   "},
    {"target": 3}, {"target": "table", "extra": 1}, {"target": "table", "wait": "maybe"},
])
def test_move_to_rejects(args):
    with pytest.raises(ValidationError):
        T.MoveToArgs.model_validate(args)


def test_move_to_accepts():
    assert T.MoveToArgs.model_validate({"target": " far   counter "}).target == "far counter"
    pose = T.MoveToArgs.model_validate({"x": 1, "y": -2.5, "yaw": 0.3, "wait": True})
    assert (pose.x, pose.y, pose.yaw, pose.wait, pose.target) == (1.0, -2.5, 0.3, True, None)
    assert T.MoveToArgs.model_validate({"x": "1.5", "y": 0}).x == 1.5  # JSON clients that quote numbers


@pytest.mark.parametrize("model, args", [
    (T.GraspArgs, {"object": "coke", "hand": "both"}), (T.GraspArgs, {"object": "coke", "hand": None}),
    (T.GraspArgs, {"hand": "left"}), (T.GraspArgs, {"object": ""}), (T.PlaceArgs, {"location": "table", "hand": 0}),
    (T.PlaceArgs, {}), (T.LookArgs, {"width": 8}), (T.LookArgs, {"height": 5000}), (T.LookArgs, {"camera": ""}),
    (T.ResetSceneArgs, {"seed": -1}), (T.ResetSceneArgs, {"seed": 1.5}), (T.ResetSceneArgs, {"scene": 7}),
    (T.QuerySceneArgs, {"verbose": True}), (T.StopArgs, {"now": True}),
])
def test_other_tools_reject(model, args):
    with pytest.raises(ValidationError):
        model.model_validate(args)


def test_every_tool_has_models_and_the_schemas_are_generated():
    assert set(T.TOOL_ARGS) == set(T.TOOL_RESULTS) == set(T.TOOL_NAMES)
    assert set(T.MOTION_TOOLS) <= set(T.EXCLUSIVE_TOOLS) <= set(T.TOOL_NAMES)
    for name in T.TOOL_NAMES:
        schema = T.TOOL_ARGS[name].model_json_schema()
        assert schema["type"] == "object" and schema["additionalProperties"] is False, name
        out = T.TOOL_RESULTS[name].model_json_schema(mode="serialization")
        assert out["type"] == "object" and out["properties"], name
    assert T.GraspArgs.model_json_schema()["properties"]["hand"]["default"] == "auto"
    failure = T.ToolFailure.model_json_schema()["properties"]["error"]["enum"]
    assert {"busy", "estop_latched", "unknown_target", "invalid_arguments", "stopped"} <= set(failure)


def _sample_reports() -> dict[str, dict]:
    """One real-looking report per tool, as the server would send it (JSON)."""
    robot = T.RobotSummary(base=T.BasePose(x=0.5, y=0.0, yaw=0.0), location="table", holding=T.Holding(),
                           estop_latched=False)
    motion = T.MotionReport(skill="navigate", success=True, reason="reached", outcome="success", message="at table",
                            duration_s=6.0, final_error=0.01, robot=robot, sim_time_s=6.0)
    reports = {
        T.TOOL_QUERY_SCENE: T.SceneReport(robot=robot, locations=[T.LocationReport(name="table", position=[1, 0, 0.7])],
                                          objects=[T.ObjectReport(name="coke", position=[1.0, 0.0, 0.8])],
                                          scene="coke on table", seed=0, sim_time_s=0.0),
        T.TOOL_ASSESS: T.AssessReport(tool="move_to", arguments={"target": "table"}, decision="execute",
                                      predicted="success", p_success=0.9, certainty=0.8, epsilon=0.1, gamma=0.45,
                                      slabs=1, ticks=6, branches=3, probabilities={"success": 0.9}, latency_ms=5.0,
                                      sense_ms=2.0),
        T.TOOL_MOVE_TO: motion, T.TOOL_GRASP: motion, T.TOOL_PLACE: motion,
        T.TOOL_LOOK: T.LookReport(camera="head", width=320, height=240, size_bytes=100, visible=["coke"],
                                  sim_time_s=0.0),
        T.TOOL_GET_ROBOT_STATE: T.RobotStateReport(sim_time_s=0.0, joint_names=["j"], position=[0.0], velocity=[0.0],
                                                   torque_command=[0.0], torque_filtered=[0.0], pwm=[0.0],
                                                   base=robot.base, hand_contacts={}, estop_latched=False),
        T.TOOL_STOP: T.StopReport(message="latched"),
        T.TOOL_RESUME: T.ResumeReport(was_latched=True, message="released"),
        T.TOOL_RESET_SCENE: T.ResetReport(scene="coke on table", seed=0, sim_time_s=0.0, objects=["coke"], robot=robot),
    }
    return {name: report.model_dump(mode="json") for name, report in reports.items()}


def test_output_schemas_take_the_report_or_the_failure():
    """What the Python SDK's client checks results with (jsonschema, the schema's own draft, refs inside it) accepts
    each tool's report and every failure; the schema is pydantic's, from the two models."""
    motion = _sample_reports()[T.TOOL_MOVE_TO]
    failures = [T.ToolFailure(tool="grasp", error="unknown_target", message="unknown object 'unicorn'",
                              hint="Call query_scene.").model_dump(mode="json"),
                T.ToolFailure(tool="grasp", error="refused_by_gate", message="refused", hint="try",
                              motion=motion, gate={"mode": "on", "decision": "refuse"}).model_dump(mode="json")]
    reports = _sample_reports()
    for name in T.TOOL_NAMES:
        schema = T.output_schema(name)
        assert schema["type"] == "object", name
        assert [b["title"] for b in schema["anyOf"]] == [T.TOOL_RESULTS[name].__name__, "ToolFailure"], name
        assert "$ref" not in json.dumps(schema) and "$defs" not in schema, name          # inlined
        validator = jsonschema.validators.validator_for(schema)(schema)
        validator.check_schema(schema)
        assert not list(validator.iter_errors(reports[name])), name
        for failure in failures:
            assert not list(validator.iter_errors(failure)), name
        assert list(validator.iter_errors({"error": "busy"})), name                 # neither a report nor a failure
        assert list(validator.iter_errors({**failures[0], "error": "nonsense"})), name
        other = reports[T.TOOL_RESUME if name == T.TOOL_STOP else T.TOOL_STOP]           # another tool's report
        assert list(validator.iter_errors(other)), name


def _mutations(doc: dict) -> list[dict]:
    """``doc`` with each field, at the top and one level down, set to each of a few values of other types."""
    out = []
    for key, value in doc.items():
        for other in (None, "x", 1.5, 3, True, [], {}, [1.0, None]):
            out.append({**doc, key: other})
        if isinstance(value, dict):
            for sub in value:
                for other in (None, "x", 1.5, []):
                    out.append({**doc, key: {**value, sub: other}})
    return out


def test_the_listed_output_schemas_accept_exactly_what_pydantics_accept():
    """The listed ``outputSchema`` (references inlined, optional fields as type lists) is the same schema as
    pydantic's: over each report and failure, and every mutation of one field to another type, the two agree."""
    reports = _sample_reports()
    motion = reports[T.TOOL_MOVE_TO]
    failure = T.ToolFailure(tool="grasp", error="refused_by_gate", message="refused", hint="try", motion=motion,
                            gate={"mode": "on", "decision": "refuse", "certainty": 0.5}).model_dump(mode="json")
    for name in T.TOOL_NAMES:
        raw = TypeAdapter(T.TOOL_OUTPUTS[name]).json_schema()
        listed = T.output_schema(name)
        a = jsonschema.validators.validator_for(raw)(raw)
        b = jsonschema.validators.validator_for(listed)(listed)
        b.check_schema(listed)
        docs = [reports[name], failure, *_mutations(reports[name]), *_mutations(failure)]
        verdicts = [(a.is_valid(doc), b.is_valid(doc)) for doc in docs]
        assert all(x == y for x, y in verdicts), (name, [d for d, (x, y) in zip(docs, verdicts) if x != y][:3])
        assert any(x for x, _ in verdicts) and not all(x for x, _ in verdicts), name     # both kinds were seen


def test_reports_write_no_nan():
    obj = T.ObjectReport(name="coke", position=[1.0, math.nan, math.inf])
    assert obj.position == [1.0, None, None]
    json.dumps(obj.model_dump(mode="json"), allow_nan=False)


# ------------------------------------------------------------------------------------------------------ config


def test_config_precedence(tmp_path: Path):
    toml = tmp_path / "server.toml"
    toml.write_text('http = true\nport = 9000\nlog-dir = "from-file"\nallowed-hosts = ["robot.local"]\n'
                    'seed = 3\nauth_token = "file-token-0123456789"\n')
    config = load_config(toml, {"port": 9100}, env={})
    assert (config.http, config.port, config.log_dir, config.seed) == (True, 9100, Path("from-file"), 3)
    assert config.allowed_hosts == ["robot.local"] and config.token == "file-token-0123456789"
    config = load_config(toml, {}, env={AUTH_TOKEN_ENV: "env-token-0123456789ab"})
    assert config.token == "env-token-0123456789ab"
    config = load_config(toml, {"auth_token": "flag-token-0123456789"}, env={AUTH_TOKEN_ENV: "env-token-0123456789"})
    assert config.token == "flag-token-0123456789"
    assert "flag-token" not in repr(config)  # a SecretStr
    config = load_config(toml, {}, env={"CTM_MCP_ALLOWED_HOSTS": "a.example, b.example"})
    assert config.allowed_hosts == ["a.example", "b.example"]
    assert load_config(toml, {"allowed_hosts": ["c.example"]}, env={"CTM_MCP_ALLOWED_HOSTS": "a"}).allowed_hosts == [
        "c.example"]
    js = tmp_path / "server.json"
    js.write_text(json.dumps({"scene": "coke on table", "gate": "off"}))
    assert load_config(js, {}, env={}).scene == "coke on table"
    defaults = load_config(None, {}, env={})
    assert (defaults.http, defaults.host, defaults.port, defaults.log_dir, defaults.gate) == (
        False, "127.0.0.1", 8765, Path("runs"), "on")


@pytest.mark.parametrize("text, needle", [("port = 70000", "port"), ("gate = 'maybe'", "gate"),
                                           ("nonsense = 1", "nonsense"), ("port = ", "TOML")])
def test_bad_config_files(tmp_path: Path, text: str, needle: str):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=needle):
        load_config(f, {}, env={})


def test_auth_rules():
    for host in ("127.0.0.1", "localhost", "::1", "127.0.0.2"):
        assert is_loopback(host)
        ServerConfig(http=True, host=host).check()
    for host in ("0.0.0.0", "::", "192.168.1.5", "robot.local"):
        assert not is_loopback(host)
        with pytest.raises(ConfigError, match="bearer token"):
            ServerConfig(http=True, host=host).check()
        ServerConfig(http=True, host=host, auth_token="x" * 16).check()
    with pytest.raises(ConfigError, match="bearer token"):
        ServerConfig(http=True, require_auth=True).check()
    with pytest.raises(ConfigError, match="too short"):
        ServerConfig(http=True, auth_token="short").check()
    ServerConfig(host="0.0.0.0").check()  # stdio ignores the HTTP settings


def test_transport_hosts():
    hosts, origins = ServerConfig(host="0.0.0.0", allowed_hosts=["robot.local", "10.0.0.5:9000", "fe80::1"]
                                  ).transport_hosts()
    assert {"127.0.0.1:*", "localhost:*", "[::1]:*", "robot.local", "robot.local:*", "10.0.0.5:9000",
            "[fe80::1]:*"} <= set(hosts)
    assert "0.0.0.0:*" not in hosts and "10.0.0.5:*" not in hosts
    assert {"http://robot.local:*", "https://robot.local", "http://10.0.0.5:9000"} <= set(origins)
    hosts, _ = ServerConfig(host="192.168.1.5").transport_hosts()
    assert "192.168.1.5:*" in hosts
    for host in ("127.0.0.2", "127.10.20.30"):         # loopback, but not one of the loopback names: its own address
        hosts, origins = ServerConfig(host=host).transport_hosts()
        assert {host, f"{host}:*", "127.0.0.1:*", "localhost:*", "[::1]:*"} <= set(hosts)
        assert f"http://{host}:*" in origins and "127.0.0.3:*" not in hosts
    for host in ("0.0.0.0", "::", "[::]"):              # a wildcard is no Host a client sends
        hosts, _ = ServerConfig(host=host).transport_hosts()
        assert not any(h.startswith(("0.0.0.0", "::", "[::]")) for h in hosts), host


def test_the_token_from_a_file(tmp_path: Path):
    token = tmp_path / "token"
    token.write_text("  file-token-0123456789abcdef \nnot this line\n")
    toml = tmp_path / "server.toml"
    toml.write_text(f'http = true\nauth-token-file = "{token}"\n')
    assert load_config(toml, {}, env={}).token == "file-token-0123456789abcdef"
    assert load_config(None, {"auth_token_file": token}, env={}).token == "file-token-0123456789abcdef"
    # The higher source wins, whichever of the two forms each gives.
    assert load_config(toml, {}, env={AUTH_TOKEN_ENV: "env-token-0123456789ab"}).token == "env-token-0123456789ab"
    assert load_config(None, {"auth_token_file": token}, env={AUTH_TOKEN_ENV: "env-token-0123456789ab"}
                       ).token == "file-token-0123456789abcdef"
    assert load_config(toml, {"auth_token": "flag-token-0123456789"}, env={}).token == "flag-token-0123456789"
    with pytest.raises(ConfigError, match="not both"):
        load_config(None, {"auth_token": "flag-token-0123456789", "auth_token_file": token}, env={})
    for bad, needle in ((tmp_path / "missing", "No such file"), (tmp_path, "Is a directory")):
        with pytest.raises(ConfigError, match=f"cannot read the auth token file .*{needle}"):
            load_config(None, {"auth_token_file": bad}, env={})
    empty = tmp_path / "empty"
    empty.write_text("\n\n")
    with pytest.raises(ConfigError, match="is empty"):
        load_config(None, {"auth_token_file": empty}, env={})
    short = tmp_path / "short"
    short.write_text("short\n")
    with pytest.raises(ConfigError, match="too short"):
        load_config(None, {"auth_token_file": short, "http": True}, env={}).check()
    assert "file-token" not in repr(load_config(toml, {}, env={}))


# ------------------------------------------------------------------------------------------------------ gate


def test_gate_modes():
    gate = make_gate("off")
    assert isinstance(gate, NoGate) and isinstance(gate, MotionGate) and gate.mode == "off"
    assert gate.decide(1, None, robot=None) is None
    assert gate.after_motion(None, None, False) is None
    assert gate.reset() is None and gate.last_trace() is None
    with pytest.raises(GateUnavailableError, match="--gate off"):
        gate.assess(None, None)
    for mode in ("on", "shadow"):
        gate = make_gate(mode)                      # the trained CTM with the weights in the package
        assert isinstance(gate, MotionGate) and gate.mode == mode and 0.0 < gate.gamma < 1.0
        assert gate.last_trace() is None
        with pytest.raises(GateUnavailableError, match="weights"):
            make_gate(mode, weights=Path("/nonexistent/gate.pt"))
    with pytest.raises(GateUnavailableError, match="unknown gate mode"):
        make_gate("sometimes")


# ------------------------------------------------------------------------------------------------------ crashes


@pytest.fixture
def session(tmp_path: Path):
    """A real robot session (the sim built in process, its MCAP log in tmp_path)."""
    from ctm_mcp.server.session import RobotSession

    s = RobotSession.open(scene="coke on table", seed=0, log_dir=tmp_path / "runs")
    yield s
    s.close()


def _call(server: MCPServer, *calls: tuple[str, dict]) -> list:
    async def run() -> list:
        async with Client(server) as client:
            await client.list_tools()  # the client checks results against the listed output schemas
            return [await client.call_tool(tool, args) for tool, args in calls]
    return anyio.run(run)


def _failure(result, code: str) -> dict:
    text = result.content[-1].text
    assert result.is_error and result.structured_content["error"] == code, text
    assert text == (failure_sentence(result.structured_content["message"], result.structured_content["hint"]) + "\n"
                    + json.dumps(result.structured_content, separators=(",", ":")))
    return result.structured_content


def test_a_tool_that_raises_a_validation_error_of_its_own_is_internal_not_invalid_arguments(session):
    """The SDK wraps whatever a tool body raises in ``UnexpectedToolError``, a ``ToolError``; one whose cause is a
    pydantic ``ValidationError`` (a report that does not validate: a bug) must not read as the caller's mistake."""
    from ctm_mcp.server.app import _make_tool

    async def broken_query_scene(args: T.QuerySceneArgs, ctx) -> None:
        T.SceneReport.model_validate({"seed": "not a number"})

    server = MCPServer("crash-test", tools=[_make_tool(session.dispatcher, T.TOOL_QUERY_SCENE, broken_query_scene)])
    crashed, bad_args, again = _call(server, (T.TOOL_QUERY_SCENE, {}), (T.TOOL_QUERY_SCENE, {"verbose": True}),
                                     (T.TOOL_QUERY_SCENE, {}))
    failure = _failure(crashed, "internal")
    assert failure["tool"] == "query_scene" and "internal error (ValidationError)" in failure["message"]
    assert "invalid arguments" not in failure["message"] and "Nothing moved" not in failure["message"]
    assert "not a number" not in crashed.content[-1].text          # the exception's own text stays on the server
    assert "verbose: Extra inputs are not permitted" in _failure(bad_args, "invalid_arguments")["message"]
    assert _failure(again, "internal") == failure


def test_a_crash_in_the_real_dispatcher_is_an_internal_error_and_the_server_carries_on(session):
    """The real server's tools on a real session whose robot thread has stopped (as at shutdown): the read fails in
    the dispatcher, and the result is a structured ``internal`` failure, logged on /mcp/calls; stop still answers."""
    from ctm_mcp.server.app import build_server
    from ctm_mcp.server.replay import read_session

    server = build_server(session.dispatcher)
    before, = _call(server, (T.TOOL_QUERY_SCENE, {}))
    assert not before.is_error and before.structured_content["robot"]["location"] == "user"
    session.thread.shutdown()
    crashed, bad_args, stopped = _call(server, (T.TOOL_QUERY_SCENE, {}), (T.TOOL_MOVE_TO, {"x": "nan", "y": 0}),
                                       (T.TOOL_STOP, {}))
    failure = _failure(crashed, "internal")
    assert "internal error (RuntimeError)" in failure["message"] and failure["hint"]
    assert "x: Input should be a finite number" in _failure(bad_args, "invalid_arguments")["message"]
    assert not stopped.is_error and stopped.structured_content["estop_latched"] is True
    path = session.log.path
    session.close()
    calls = read_session(path).calls
    logged = [c for c in calls if c["tool"] == "query_scene" and c["is_error"]]
    assert logged and logged[-1]["result"]["error"] == "internal"
