"""Valid but hostile input, through the real MCP client and server in one process: every size, count and length a
client controls is bounded. Many ``look`` sizes keep memory flat, huge scene specs are refused at once and change
nothing, a rebuild can be cancelled, and a skill that raises leaves the robot holding still."""

from __future__ import annotations

import base64
import io
import json
import random
import time
from pathlib import Path

import anyio
import numpy as np
import pytest
from mcap.reader import make_reader
from mcp import Client
from PIL import Image

from ctm_mcp.server.app import build_server
from ctm_mcp.server.dispatch import JobToken
from ctm_mcp.server.session import RobotSession

SCENE = "coke on table, sponge on far counter"


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    s = RobotSession.open(scene=SCENE, log_dir=tmp_path_factory.mktemp("hostile"))
    yield s
    s.close()


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS")


def _run(session: RobotSession, scenario) -> object:
    async def go():
        async with Client(build_server(session.dispatcher)) as client:
            return await scenario(client)

    return anyio.run(go)


def _calls(session, *calls: tuple[str, dict]) -> list:
    async def scenario(client):
        return [await client.call_tool(tool, args) for tool, args in calls]

    return _run(session, scenario)


def _scene(session) -> dict:
    return _calls(session, ("query_scene", {}))[0].structured_content


# ------------------------------------------------------------------------------------------------------------- look


def test_many_look_sizes_keep_memory_bounded(session):
    rng = random.Random(7)
    sizes = [(1280, 960), (16, 16)] + [(rng.randint(16, 1280), rng.randint(16, 960)) for _ in range(40)]

    async def scenario(client):
        first = await client.call_tool("look", {"width": 320, "height": 240})
        rss0 = _rss_mb()
        out = []
        for w, h in sizes:
            r = await client.call_tool("look", {"width": w, "height": h})
            out.append((w, h, r))
        return first, rss0, out, _rss_mb()

    first, rss0, out, rss1 = _run(session, scenario)
    assert not first.is_error
    for w, h, r in out:
        assert not r.is_error, r.content[-1].text
        assert (r.structured_content["width"], r.structured_content["height"]) == (w, h)
        image = next(c for c in r.content if c.type == "image")
        assert Image.open(io.BytesIO(base64.b64decode(image.data))).size == (w, h)
    # One render context with a framebuffer of the largest size, whatever sizes come: growth is buffers and noise.
    assert rss1 - rss0 < 100.0, f"RSS grew {rss1 - rss0:.0f} MB over {len(sizes)} look sizes"


def test_look_outside_the_schema_is_refused_before_rendering(session):
    for args in ({"width": 1281}, {"height": 961}, {"width": 15}, {"width": 10**12}, {"camera": "x" * 101}):
        r = _calls(session, ("look", args))[0]
        assert r.is_error and r.structured_content["error"] == "invalid_arguments", args


def test_a_render_fault_is_not_available_and_the_next_look_works(session, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("GL_OUT_OF_MEMORY")

    monkeypatch.setattr(session.robot.cameras, "render", broken)
    r = _calls(session, ("look", {}))[0]
    assert r.is_error and r.structured_content["error"] == "not_available"
    assert "GL_OUT_OF_MEMORY" in r.structured_content["message"]
    monkeypatch.undo()
    assert not _calls(session, ("look", {}))[0].is_error


# ------------------------------------------------------------------------------------------------------ scene specs


@pytest.mark.parametrize("spec, code, needle", [
    ("100000000 cokes on table", "invalid_arguments", "MAX_COUNT"),
    ("9" * 3000 + " cokes on table", "invalid_arguments", "MAX_COUNT"),
    (", ".join(["two cokes on table"] * 16), "invalid_arguments", "MAX_OBJECTS"),
    ("coke on table, " * 300, "invalid_arguments", "4000"),        # past the schema's max_length
    ("² cokes on table", "invalid_arguments", "unknown object kind"),
    ("ten cokes on table", "invalid_arguments", "does not fit"),
])
def test_hostile_specs_are_refused_at_once_and_change_nothing(session, spec, code, needle):
    before = _scene(session)
    t0 = time.perf_counter()
    r, after, move = _calls(session, ("reset_scene", {"scene": spec}), ("query_scene", {}),
                            ("move_to", {"target": "table"}))
    elapsed = time.perf_counter() - t0
    assert r.is_error and r.structured_content["error"] == code, r.content[-1].text
    assert needle in r.structured_content["message"]
    assert len(r.structured_content["message"]) < 1500
    after = after.structured_content
    assert [o["name"] for o in after["objects"]] == [o["name"] for o in before["objects"]]
    assert after["scene"] == before["scene"] and after["robot"]["busy"] is None
    assert not move.is_error, move.content[-1].text     # the robot is not left busy
    assert elapsed < 30.0


def test_long_strings_are_bounded(session):
    for tool, args in (("grasp", {"object": "u" * 10_000}), ("move_to", {"target": "t" * 10_000}),
                       ("place", {"location": "p" * 10_000}),
                       ("assess", {"tool": "grasp", "arguments": {f"k{i}": i for i in range(10_000)}})):
        r = _calls(session, (tool, args))[0]
        assert r.is_error and r.structured_content["error"] == "invalid_arguments", (tool, r.content[-1].text)
        assert len(r.content[-1].text) < 5000


# ----------------------------------------------------------------------------------------------------------- resets


def test_a_reset_can_be_cancelled_and_the_old_world_stays(session):
    before = _scene(session)
    out: dict = {}

    async def scenario(client):
        async with anyio.create_task_group() as tg:
            async def reset():
                out["result"] = await client.call_tool(
                    "reset_scene", {"scene": "water bottle in right hand, sponge in left hand"})
            tg.start_soon(reset)
            await anyio.sleep(0.5)
            out["t_cancel"] = time.perf_counter()
            tg.cancel_scope.cancel()
        out["t_done"] = time.perf_counter()
        out["after"] = (await client.call_tool("query_scene", {})).structured_content
        out["move"] = await client.call_tool("move_to", {"target": "table"})

    _run(session, scenario)
    assert "result" not in out
    assert out["t_done"] - out["t_cancel"] < 2.0
    after = out["after"]
    assert [o["name"] for o in after["objects"]] == [o["name"] for o in before["objects"]]
    assert after["robot"]["holding"] == {"left": None, "right": None} and after["robot"]["busy"] is None
    assert not out["move"].is_error, out["move"].content[-1].text


def test_a_reset_over_its_budget_is_refused(session, monkeypatch):
    monkeypatch.setattr(session.dispatcher, "_reset_budget", 0.3)   # the server's budget is 10 s
    before = _scene(session)
    t0 = time.perf_counter()
    r = _calls(session, ("reset_scene", {"scene": "water bottle in right hand"}))[0]
    assert time.perf_counter() - t0 < 2.0
    assert r.is_error and r.structured_content["error"] == "failed"
    assert "budget" in r.structured_content["message"]
    assert [o["name"] for o in _scene(session)["objects"]] == [o["name"] for o in before["objects"]]


# -------------------------------------------------------------------------------------------- dispatcher defects


def test_a_skill_that_raises_leaves_the_robot_holding_still(session, monkeypatch):
    robot = session.robot
    real = robot.run

    def run_then_crash(call, **kwargs):     # the robot running the bound move_to, with a progress hook that fails
        steps = {"n": 0}

        def progress(fraction, message=""):
            steps["n"] += 1
            if steps["n"] > 5:
                raise ZeroDivisionError("a bug in the middle of a motion")

        return real(call, **{**kwargs, "progress": progress})

    _calls(session, ("reset_scene", {"scene": SCENE}))
    monkeypatch.setattr(robot, "run", run_then_crash)
    r = _calls(session, ("move_to", {"target": "far counter"}))[0]
    assert r.is_error and r.structured_content["error"] == "internal", r.content[-1].text
    monkeypatch.undo()

    def drift() -> float:
        x0 = robot.sim.base_pose().copy()
        robot.sim.settle(1.0, monitor=False)    # a second of sim time with no new command
        return float(np.linalg.norm(robot.sim.base_pose()[:2] - x0[:2]))

    first, second = session.thread.call(drift), session.thread.call(drift)
    assert second < 1e-4 and first < 2e-2, "the controller kept driving toward the old goal"
    assert not _calls(session, ("move_to", {"target": "table"}))[0].is_error


def test_a_cancel_before_the_job_arms_is_not_lost(session):
    d = session.dispatcher
    cancelled, fresh = JobToken(), JobToken()

    def arm(token):
        ok = d._arm_on_robot(token)
        return ok, session.robot.sim.stop_requested

    d._cancel(cancelled)                           # the cancel lands before the job reaches its arming
    assert session.thread.call(arm, cancelled) == (True, True)
    assert session.thread.call(arm, fresh) == (True, False)   # and does not leak into the next job


def test_the_pelvis_frame_is_logged_at_its_height(tmp_path):
    own = RobotSession.open(scene=SCENE, log_dir=tmp_path)
    try:
        _calls(own, ("move_to", {"target": "table"}))
        path = own.dispatcher.log.path
    finally:
        own.close()
    z = []
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/scene/objects"]):
            for t in json.loads(message.data)["transforms"]:
                if t["child_frame_id"] == "pelvis":
                    z.append(t["translation"]["z"])
    assert len(z) > 10 and min(z) > 0.5, z[:5]
