"""The real server, over stdio (the SDK's legacy handshake, as desktop clients use) and over streamable HTTP (the
SDK's default, modern protocol), driven by the SDK's own client: the tool surface, a whole SayCan-style task, bad
calls, the e-stop, busy, cancellation, progress, the resources and the session's MCAP file.

One server per transport serves the whole module; tests that need a known world start with ``reset_scene``.
"""

from __future__ import annotations

import base64
import json
import math
import time
import warnings

import anyio
import anyio.abc
import pytest
from mcp import Client

from ctm_mcp.schemas import tools as T
from ctm_mcp.server.replay import joint_state_rate, motion_intervals, read_session, sampled_rate_during

from server_harness import Remote, http_remote, start_http_server, stdio_remote

LONG_TRIP = {"target": "far counter"}  # about 7 s of sim time from the user


@pytest.fixture(scope="module", params=["stdio", "http"])
def remote(request: pytest.FixtureRequest, module_dir) -> Remote:
    workdir = module_dir / request.param
    if request.param == "stdio":
        with stdio_remote(workdir) as r:
            yield r
    else:
        server = start_http_server(workdir)
        try:
            with http_remote(server.url, stderr=server.stderr) as r:
                yield r
        finally:
            server.stop()


def _ok(result, tool: str = "") -> dict:
    text = " ".join(getattr(c, "text", "") for c in result.content)
    assert not result.is_error, f"{tool} failed: {text}"
    return result.structured_content


def _err(result, code: str) -> dict:
    text = " ".join(getattr(c, "text", "") for c in result.content)
    assert result.is_error, f"expected a {code} error, got: {text}"
    assert result.structured_content["error"] == code, text
    assert result.structured_content["hint"] and text.startswith("Error: ")
    return result.structured_content


def _scene(remote: Remote) -> dict:
    return _ok(remote.call("query_scene"), "query_scene")


def _fresh(remote: Remote) -> dict:
    """The default kitchen, seed 0, the robot at the user."""
    from ctm_mcp.robot.scene import DEFAULT_SCENE

    _ok(remote.call("reset_scene", {"scene": DEFAULT_SCENE, "seed": 0}), "reset_scene")
    return _scene(remote)


async def _ping(client: Client) -> None:
    """``ping`` where the protocol has it (the handshake era; 2026-07-28 dropped it), else a cheap request."""
    from mcp_types.version import HANDSHAKE_PROTOCOL_VERSIONS

    if client.protocol_version in HANDSHAKE_PROTOCOL_VERSIONS:
        with warnings.catch_warnings():  # the SDK flags ping as going away with 2026-07-28
            warnings.simplefilter("ignore")
            await client.send_ping()
    else:
        await client.list_tools()


async def _start(client: Client, tg: anyio.abc.TaskGroup, out: dict, key: str, tool: str, args: dict) -> None:
    """Start a motion in ``tg``; return once it is under way (its first progress notification)."""
    started = anyio.Event()

    async def on_progress(progress: float, total: float | None, message: str | None) -> None:
        started.set()

    async def run() -> None:
        out[key] = await client.call_tool(tool, args, progress_callback=on_progress)
        out[key + "_done"] = time.monotonic()

    tg.start_soon(run)
    with anyio.fail_after(60):
        await started.wait()


# ------------------------------------------------------------------------------------------------------ the surface


def test_tools_are_listed_with_their_schemas(remote: Remote):
    tools = {t.name: t for t in remote.list_tools().tools}
    assert list(tools) == list(T.TOOL_NAMES)
    for name, tool in tools.items():
        assert tool.input_schema == T.TOOL_ARGS[name].model_json_schema(), name
        assert tool.output_schema is not None and tool.output_schema["type"] == "object", name
        assert tool.output_schema == T.output_schema(name), name
        report, failure = tool.output_schema["anyOf"]                      # the report, or a ToolFailure
        assert (report["title"], failure["title"]) == (T.TOOL_RESULTS[name].__name__, "ToolFailure"), name
        assert set(report["properties"]) == set(T.TOOL_RESULTS[name].model_fields), name
        assert tool.description and tool.annotations is not None and tool.annotations.open_world_hint is False
    for name in ("query_scene", "look", "get_robot_state"):
        assert tools[name].annotations.read_only_hint is True, name
    for name in ("move_to", "grasp", "place", "reset_scene"):
        a = tools[name].annotations
        assert a.read_only_hint is False and a.destructive_hint is True, name
    assert tools["stop"].annotations.destructive_hint is False and tools["stop"].annotations.idempotent_hint is True
    assert tools["grasp"].annotations.idempotent_hint is False
    move = tools["move_to"].input_schema
    assert set(move["properties"]) == {"target", "x", "y", "yaw", "wait"} and move["additionalProperties"] is False
    assert tools["grasp"].input_schema["properties"]["hand"]["enum"] == ["left", "right", "auto"]
    assert tools["grasp"].input_schema["required"] == ["object"]


def test_resources(remote: Remote):
    uris = {str(r.uri) for r in remote.portal.call(remote.client.list_resources).resources}
    assert uris >= {"robot://state", "scene://objects", "log://current"}
    state = remote.read_json("robot://state")
    assert len(state["joint_names"]) == len(state["position"]) > 20 and "base" in state
    objects = remote.read_json("scene://objects")
    assert {o["name"] for o in objects["objects"]} >= {"coke"}
    log = remote.read_json("log://current")
    assert log["path"].endswith(".mcap") and log["closed"] is False and log["counts"]["/mcp/calls"] >= 0


# ------------------------------------------------------------------------------------------------------ a whole task


def test_saycan_coke_task(remote: Remote):
    """'Bring me a coke': query, move to the table, grasp the coke, move to the user, place it there."""
    scene = _fresh(remote)
    coke = next(o for o in scene["objects"] if o["name"] == "coke")
    assert coke["location"] == "table" and scene["robot"]["location"] == "user"
    assert scene["robot"]["estop_latched"] is False and scene["robot"]["busy"] is None

    progress: list[tuple[float, float | None, str | None]] = []

    async def on_progress(p: float, total: float | None, message: str | None) -> None:
        progress.append((p, total, message))

    steps = [("move_to", {"target": "table"}, "reached"), ("grasp", {"object": "coke"}, "grasped"),
             ("move_to", {"target": "user"}, "reached"), ("place", {"location": "user"}, "placed")]
    for tool, args, reason in steps:
        report = _ok(remote.call(tool, args, progress_callback=on_progress), tool)
        assert report["success"] is True and report["reason"] == reason and report["outcome"] == "success"
        assert report["duration_s"] > 0.5 and report["robot"]["busy"] is None
    assert len(progress) >= 8
    values = [p for p, _, _ in progress]
    assert all(0.0 <= v <= 1.0 for v in values) and all(t == 1.0 for _, t, _ in progress)

    after = _scene(remote)
    coke = next(o for o in after["objects"] if o["name"] == "coke")
    assert coke["location"] == "user" and coke["held_by"] is None
    assert after["robot"]["holding"] == {"left": None, "right": None} and after["robot"]["location"] == "user"
    assert after["stale"] is False


def test_text_content_says_the_same(remote: Remote):
    result = remote.call("query_scene")
    text = result.content[-1].text
    sentence, payload = text.split("\n", 1)
    assert json.loads(payload) == result.structured_content and "Objects:" in sentence


def test_look_returns_a_png(remote: Remote):
    result = remote.call("look", {"width": 160, "height": 120})
    report = _ok(result, "look")
    image = next(c for c in result.content if c.type == "image")
    png = base64.b64decode(image.data)
    assert image.mime_type == "image/png" and png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (report["width"], report["height"], report["size_bytes"]) == (160, 120, len(png))
    assert isinstance(report["visible"], list)
    _err(remote.call("look", {"camera": "tail"}), "not_available")


def test_robot_state(remote: Remote):
    state = _ok(remote.call("get_robot_state"), "get_robot_state")
    n = len(state["joint_names"])
    assert n > 20 and all(len(state[k]) == n for k in ("position", "velocity", "torque_command", "torque_filtered",
                                                          "pwm"))
    assert set(state["base"]) == {"x", "y", "yaw"} and isinstance(state["hand_contacts"], dict)


# ------------------------------------------------------------------------------------------------------ bad calls


@pytest.mark.parametrize("tool, args", [
    ("move_to", {"x": "nan", "y": 0.0}),
    ("move_to", {"x": 1.0, "y": "inf"}),
    ("move_to", {"x": 1e999, "y": 0.0}),           # JSON overflow: infinity
    ("move_to", {"x": float("nan"), "y": 0.0}),    # the SDK client sends NaN as null: x is then missing
    ("move_to", {"x": 1.0}),                       # y missing
    ("move_to", {"target": "table", "x": 1.0, "y": 0.0}),
    ("move_to", {}),
    ("move_to", {"target": 5}),
    ("move_to", {"target": "table", "speed": 2.0}),  # unknown field
    ("grasp", {"object": "coke", "hand": "both"}),
    ("grasp", {"hand": "left"}),
    ("grasp", {"object": ["coke"]}),
    ("place", {"location": "table", "hand": 1}),
    ("look", {"width": 100000}),
    ("reset_scene", {"seed": -1}),
    ("reset_scene", {"seed": "abc"}),
])
def test_invalid_arguments_are_rejected_before_anything_moves(remote: Remote, tool, args):
    before = remote.read_json("robot://state")
    failure = _err(remote.call(tool, args), "invalid_arguments")
    assert failure["tool"] == tool and "Nothing moved" in failure["message"]
    after = remote.read_json("robot://state")
    assert after["sim_time_s"] == before["sim_time_s"] and after["position"] == before["position"]


def test_unknown_names(remote: Remote):
    for tool, args in [("grasp", {"object": "banana"}), ("move_to", {"target": "kitchen sink"}),
                       ("place", {"location": "floor"}), ("grasp", {"object": "cokee"})]:
        failure = _err(remote.call(tool, args), "unknown_target")
        assert "query_scene" in failure["hint"]
    assert "did you mean 'coke'" in remote.call("grasp", {"object": "cokee"}).structured_content["message"]


def test_infeasible_calls_say_what_to_try(remote: Remote):
    _fresh(remote)
    failure = _err(remote.call("grasp", {"object": "coke"}), "infeasible")  # the robot is at the user
    assert failure["motion"]["reason"] == "not_at_location" and "move_to" in failure["hint"]
    failure = _err(remote.call("place", {"location": "user"}), "infeasible")
    assert failure["motion"]["reason"] == "hand_empty"


def test_an_unknown_tool_is_an_error_result_not_a_crash(remote: Remote):
    result = remote.call("fly", {})
    assert result.is_error
    assert _scene(remote)["robot"]["busy"] is None


def test_reset_with_a_bad_scene_leaves_the_world(remote: Remote):
    before = _scene(remote)
    failure = _err(remote.call("reset_scene", {"scene": "three bananas on the moon"}), "invalid_arguments")
    assert "scene" in failure["message"]
    after = _scene(remote)
    assert after["objects"] == before["objects"] and after["scene"] == before["scene"]


def test_reset_scene_builds_the_spec(remote: Remote):
    report = _ok(remote.call("reset_scene", {"scene": "two cokes on table, water bottle on close counter", "seed": 4}))
    assert report["seed"] == 4 and set(report["objects"]) == {"coke", "coke_2", "water_bottle"}
    scene = _scene(remote)
    assert scene["seed"] == 4 and "water bottle on close counter" in scene["scene"]
    again = _ok(remote.call("reset_scene", {}))  # no arguments: the same scene and seed again
    assert again["scene"] == report["scene"] and again["seed"] == 4 and again["objects"] == report["objects"]


# ------------------------------------------------------------------------------------------------------ e-stop, busy


def test_estop_latches_until_resume(remote: Remote):
    _fresh(remote)
    stop = _ok(remote.call("stop"), "stop")
    assert stop["estop_latched"] is True and stop["halted"] is None
    for tool, args in [("move_to", {"target": "table"}), ("grasp", {"object": "coke"}),
                       ("place", {"location": "user"}), ("reset_scene", {}), ("move_to", {"target": "table",
                                                                                           "wait": True})]:
        _err(remote.call(tool, args), "estop_latched")
    scene = _scene(remote)  # queries still answer
    assert scene["robot"]["estop_latched"] is True and scene["robot"]["location"] == "user"
    assert _ok(remote.call("stop"))["estop_latched"] is True  # idempotent
    resumed = _ok(remote.call("resume"), "resume")
    assert resumed == {"estop_latched": False, "was_latched": True, "message": resumed["message"]}
    assert _ok(remote.call("resume"))["was_latched"] is False
    assert _ok(remote.call("move_to", {"target": "table"}))["reason"] == "reached"


def test_stop_halts_a_running_motion(remote: Remote):
    _fresh(remote)
    out: dict = {}

    async def scenario(client: Client) -> None:
        async with anyio.create_task_group() as tg:
            await _start(client, tg, out, "move", "move_to", LONG_TRIP)
            t0 = time.monotonic()
            out["stop"] = await client.call_tool("stop", {})
            out["stop_wall_s"] = time.monotonic() - t0

    remote.run(scenario)
    assert out["stop_wall_s"] < 2.0, "stop waited for the motion"
    stop = out["stop"].structured_content
    assert stop["halted"] == "move_to"
    failure = out["move"].structured_content
    assert out["move"].is_error and failure["error"] == "stopped" and failure["motion"]["reason"] == "stopped"
    _err(remote.call("move_to", {"target": "user"}), "estop_latched")
    _ok(remote.call("resume"))
    assert _ok(remote.call("move_to", {"target": "user"}))["reason"] == "reached"


def test_busy_and_wait(remote: Remote):
    _fresh(remote)
    out: dict = {}

    async def scenario(client: Client) -> None:
        async def queued() -> None:
            out["queued"] = await client.call_tool("move_to", {"target": "user", "wait": True})
            out["queued_done"] = time.monotonic()

        async with anyio.create_task_group() as tg:
            await _start(client, tg, out, "first", "move_to", LONG_TRIP)
            out["busy"] = await client.call_tool("grasp", {"object": "coke"})
            out["busy_look"] = await client.call_tool("look", {})
            t0 = time.monotonic()
            await _ping(client)
            out["query"] = await client.call_tool("query_scene", {})
            out["state"] = await client.call_tool("get_robot_state", {})
            out["query_wall_s"] = time.monotonic() - t0
            tg.start_soon(queued)

    remote.run(scenario)
    for key in ("busy", "busy_look"):
        failure = out[key].structured_content
        assert out[key].is_error and failure["error"] == "busy" and "move_to" in failure["message"], key
        assert "wait=true" in failure["hint"]
    assert out["query_wall_s"] < 2.0, "queries waited for the motion"
    query = out["query"].structured_content
    assert query["stale"] is True and query["robot"]["busy"] == "move_to"
    assert out["state"].structured_content["stale"] is True
    assert out["first"].structured_content["reason"] == "reached"
    assert out["queued"].structured_content["reason"] == "reached"
    assert out["queued_done"] > out["first_done"]
    assert _scene(remote)["robot"]["location"] == "user"


def test_cancelled_call_halts_the_motion_and_the_server_carries_on(remote: Remote):
    _fresh(remote)
    out: dict = {}

    async def scenario(client: Client) -> None:
        async with anyio.create_task_group() as tg:
            await _start(client, tg, out, "move", "move_to", LONG_TRIP)
            tg.cancel_scope.cancel()  # the client cancels the call: notifications/cancelled
        out["cancelled"] = "move" not in out
        t0 = time.monotonic()
        await _ping(client)
        out["ping_s"] = time.monotonic() - t0
        # the motion ends (halted, then damped to rest) right after the cancellation
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            scene = (await client.call_tool("query_scene", {})).structured_content
            if scene["robot"]["busy"] is None:
                break
            await anyio.sleep(0.05)
        out["scene"] = scene

    remote.run(scenario)
    assert out["cancelled"] and out["ping_s"] < 2.0
    scene = out["scene"]
    assert scene["robot"]["busy"] is None and scene["robot"]["estop_latched"] is False
    assert scene["robot"]["location"] != "far counter", "the trip should have been cut short"
    a = _ok(remote.call("get_robot_state"))
    time.sleep(0.3)
    b = _ok(remote.call("get_robot_state"))
    assert a["base"] == b["base"] and a["position"] == b["position"], "the robot must hold still"
    speed = max(abs(v) for v in a["velocity"][3:] if v is not None)
    assert speed < 0.05, f"damped to rest, largest joint speed {speed}"
    assert _ok(remote.call("move_to", {"target": "user"}))["reason"] == "reached"


# ------------------------------------------------------------------------------------------------------ the log


def test_session_log(remote: Remote):
    _fresh(remote)
    for tool, args in [("move_to", {"target": "table"}), ("grasp", {"object": "coke"}), ("look", {})]:
        _ok(remote.call(tool, args), tool)
    status = remote.read_json("log://current")
    assert status["counts"]["/mcp/calls"] > 10 and status["counts"]["/camera/head/rgb"] >= 1
    time.sleep(1.0)  # the log hands a chunk to the OS at least every 0.5 s
    rec = read_session(remote.log_path)  # the server still runs: read as far as written
    counts = rec.counts()
    for topic in ("/mcp/calls", "/robot/joint_states", "/scene/objects", "/scene/objects_info", "/camera/head/rgb",
                  "/camera/head/info", "/ctm/gate"):
        assert topic in counts, topic
    assert counts["/robot/joint_states"] > 500 and counts["/scene/objects"] > 50 and counts["/camera/head/rgb"] >= 2
    assert rec.schemas["/camera/head/rgb"] == "foxglove.CompressedImage"
    meta = rec.session
    assert meta["seed"] == "0" and meta["gate_mode"] == "off" and meta["package_version"]
    assert "coke on table" in meta["scene"] and meta["model_hashes"].startswith("{")
    rate = joint_state_rate(rec.joint_states)
    assert rate.median_hz >= 50.0 and rate.min_hz >= 50.0, rate.describe()
    windows = [(t0, t1) for _, t0, t1 in motion_intervals(rec.joint_states)]
    orate = sampled_rate_during([m.get("sim_time_s") for m in rec.topic("/scene/objects_info")], windows)
    assert orate.median_hz >= 10.0, orate.describe()
    calls = rec.calls
    tools = [c["tool"] for c in calls]
    assert {"query_scene", "move_to", "grasp", "place", "stop", "resume", "reset_scene", "look"} <= set(tools)
    assert [c["call_id"] for c in calls] == sorted(c["call_id"] for c in calls)
    grasp = [c for c in calls if c["tool"] == "grasp" and not c["is_error"]][-1]
    assert grasp["arguments"] == {"object": "coke"} and grasp["result"]["reason"] == "grasped"
    assert grasp["sim_time_s"]["end"] - grasp["sim_time_s"]["start"] == pytest.approx(
        grasp["result"]["duration_s"], abs=0.05)
    bad = [c for c in calls if c["is_error"] and (c.get("result") or {}).get("error") == "invalid_arguments"]
    assert bad and all(c["error"] for c in bad)
    assert any(c["arguments"].get("x") == "nan" for c in bad), "rejected calls are logged as sent"
    cancelled = [c for c in calls if c["is_error"] and "cancelled" in (c.get("error") or "")]
    assert cancelled and cancelled[-1]["result"]["motion"]["reason"] == "stopped"
    objects = rec.topic("/scene/objects")[-1]["transforms"]
    assert {t["child_frame_id"] for t in objects} >= {"coke", "pelvis"}
    assert not any(math.isnan(t["translation"]["x"]) for t in objects)
