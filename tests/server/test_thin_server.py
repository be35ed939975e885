"""The thin server (issue 11): an idle query answers from the dispatcher's snapshot when the sim has not stepped since
it was taken (no hop onto the robot thread) and reads the robot afresh when it has; the ``/mcp/calls`` record is
encoded by pydantic, the same JSON as the general path writes, and flushed on the writer's timer; our results are not re-validated by the SDK, and
their text block carries the same JSON as their structured content."""

from __future__ import annotations

import json
from typing import Any

import anyio
import numpy as np
import pytest
from mcp import Client
from mcp_types import CallToolResult

from ctm_mcp.schemas import log as S
from ctm_mcp.server.app import build_server
from ctm_mcp.server.log_encoding import encode
from ctm_mcp.server.mcap_log import SessionLog
from ctm_mcp.server.replay import read_session
from ctm_mcp.server.session import RobotSession

NOW = 1_700_000_000_123_456_789


def _general(msg: Any, now: int = NOW) -> bytes:
    """What the general path (to_jsonable + dumps) writes for ``msg``."""
    payload = S.to_jsonable(msg)
    if payload.get("timestamp", 0) is None:
        payload["timestamp"] = {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000}
    return S.dumps(payload).encode("utf-8")


def _errors(exc: BaseException) -> None:
    raise AssertionError(f"encode reported {exc!r}")


# ------------------------------------------------------------------------------------------------- the call record


def test_call_record_encoded_by_pydantic_says_what_the_general_path_says():
    # The same JSON values (pydantic writes a small float as 0.00001 where json.dumps writes 1e-05).
    result = {"robot": {"base": {"x": 1.25, "y": -0.5, "yaw": 3.1}, "location": None, "holding": {"left": "coke"}},
              "objects": [{"name": f"o{i}", "position": [0.1234, 1e-05, 1e16], "held_by": None} for i in range(5)],
              "scene": "coke on table, é", "nan": float("nan"), "inf": float("-inf"), "big": 2 ** 70}
    rec = S.CallRecord(call_id=3, tool="query_scene", arguments={"wait": True, "x": float("nan")}, result=result,
                       wall_time_ns=S.WallSpanNs(start=1, end=2), sim_time_s=S.SimSpanS(start=0.5, end=0.75))
    assert json.loads(encode(rec, NOW, _errors)) == json.loads(_general(rec))
    err = S.CallRecord(call_id=4, tool="grasp", arguments={"object": 1}, result=None, is_error=True, error="bad",
                       wall_time_ns=S.WallSpanNs(start=1))
    assert encode(err, NOW, _errors) == _general(err)      # no float to write differently: the same bytes
    gate = S.GateMsg(tool="move_to", decision="execute", arguments={"target": "table"},
                     probabilities={"success": 0.75, "fail": float("nan")})
    assert json.loads(encode(gate, NOW, _errors)) == json.loads(_general(gate))


def test_call_record_with_values_that_are_not_plain_json_takes_the_general_path():
    # bytes (standard base64, not pydantic's), numpy values and non-str keys: to_jsonable's rules
    rec = S.CallRecord(call_id=1, tool="x", arguments={"b": b"\xfb\xff\x00", "n": np.float64(2.5), 7: "seven"},
                       result={"arr": np.arange(3), "t": (1, 2)}, wall_time_ns=S.WallSpanNs(start=1, end=2))
    out = encode(rec, NOW, _errors)
    assert out == _general(rec)
    assert json.loads(out)["arguments"]["b"] == "+/8A"


def test_a_call_record_is_not_flushed_per_call_but_is_on_disk_after_close(tmp_path):
    log = SessionLog.open(tmp_path, register_atexit=False, flush_interval_s=60.0)
    flushes = []
    flush = log._flush_part
    log._flush_part = lambda: (flushes.append(1), flush())[1]
    try:
        for i in range(1, 4):
            log.log_call(S.CallRecord(call_id=i, tool="query_scene", wall_time_ns=S.WallSpanNs(start=i, end=i + 1)))
        assert log.sync(5.0)
        assert flushes == []      # three records written, none flushed on its own
    finally:
        log.close()
    rec = read_session(log.path)
    assert rec.finalised and [c["call_id"] for c in rec.calls] == [1, 2, 3]


# ------------------------------------------------------------------------------------------------- idle queries


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    s = RobotSession.open(log_dir=tmp_path_factory.mktemp("thin"))
    yield s
    s.close()


class _Hops:
    """Counts what the dispatcher runs on the robot thread."""

    def __init__(self, thread: Any) -> None:
        self.thread, self.run, self.names = thread, thread.run, []

    async def __call__(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        self.names.append(getattr(fn, "__name__", repr(fn)))
        return await self.run(fn, *args, **kwargs)


def test_idle_queries_answer_from_the_snapshot_while_the_sim_has_not_stepped(session, monkeypatch):
    d = session.dispatcher
    hops = _Hops(d.thread)
    monkeypatch.setattr(d.thread, "run", hops)

    async def go() -> dict[str, Any]:
        out: dict[str, Any] = {}
        async with Client(build_server(d)) as c:
            out["scene1"] = (await c.call_tool("query_scene", {})).structured_content
            out["state1"] = (await c.call_tool("get_robot_state", {})).structured_content
            out["scene2"] = (await c.call_tool("query_scene", {})).structured_content
            out["state2"] = (await c.call_tool("get_robot_state", {})).structured_content
            out["hops_idle"] = list(hops.names)
            # The sim steps outside any job (3 control steps, 6 ms): the cache is old, unless the control loop's
            # own snapshot (every 50 ms of sim time) fell on the last of them.
            d.thread.call(d.robot.sim.step, 3)
            out["snapshot_now"] = d._scene_cache.sim_time_s == d.robot.sim_time_s
            out["scene3"] = (await c.call_tool("query_scene", {})).structured_content
            out["state3"] = (await c.call_tool("get_robot_state", {})).structured_content
            out["hops_stepped"] = list(hops.names)
            out["fresh_scene"] = d.thread.call(d.robot.scene_state)
            out["fresh_state"] = d.thread.call(d.robot.robot_state)
            out["scene4"] = (await c.call_tool("query_scene", {})).structured_content
            out["hops_after"] = list(hops.names)
        return out

    out = anyio.run(go)
    assert out["hops_idle"] == []                          # nothing ran on the robot thread
    assert out["scene1"] == out["scene2"] and out["state1"] == out["state2"]
    assert not out["scene1"]["stale"] and not out["state1"]["stale"]
    assert out["hops_stepped"] == ([] if out["snapshot_now"] else ["_read_scene", "_read_robot_state"])
    assert out["scene3"]["sim_time_s"] > out["scene1"]["sim_time_s"]
    assert out["state3"]["sim_time_s"] == pytest.approx(out["fresh_state"].sim_time_s)
    assert out["state3"]["position"] == pytest.approx(list(out["fresh_state"].position))
    assert out["scene3"]["sim_time_s"] == pytest.approx(out["fresh_scene"].sim_time_s)
    assert out["scene4"] == out["scene3"] and out["hops_after"] == out["hops_stepped"]


def test_after_a_job_the_first_query_reads_afresh_and_the_e_stop_is_read_live(session, monkeypatch):
    d = session.dispatcher
    hops = _Hops(d.thread)
    monkeypatch.setattr(d.thread, "run", hops)

    async def go() -> dict[str, Any]:
        out: dict[str, Any] = {}
        async with Client(build_server(d)) as c:
            await c.call_tool("query_scene", {})
            hops.names.clear()
            await c.call_tool("look", {})                 # a job: the caches taken before it are not current
            out["after_job"] = (await c.call_tool("query_scene", {})).structured_content
            out["hops"] = list(hops.names)
            await c.call_tool("stop", {})
            out["latched"] = (await c.call_tool("query_scene", {})).structured_content
            out["latched_state"] = (await c.call_tool("get_robot_state", {})).structured_content
            await c.call_tool("resume", {})
            out["released"] = (await c.call_tool("query_scene", {})).structured_content
            out["hops_end"] = list(hops.names)
        return out

    out = anyio.run(go)
    assert out["hops"][-1] == "_read_scene"
    assert out["latched"]["robot"]["estop_latched"] is True and out["latched_state"]["estop_latched"] is True
    assert out["released"]["robot"]["estop_latched"] is False
    assert out["hops_end"].count("_read_scene") == 1       # stop and resume do not step the sim


def test_a_query_during_a_motion_still_answers_stale(session):
    d = session.dispatcher

    async def go() -> dict[str, Any]:
        async with Client(build_server(d)) as c:
            async with anyio.create_task_group() as tg:
                res: dict[str, Any] = {}

                async def motion() -> None:
                    res["move"] = await c.call_tool("move_to", {"target": "far counter"})

                tg.start_soon(motion)
                with anyio.fail_after(30):
                    while d.busy is None:
                        await anyio.sleep(0.01)
                res["query"] = (await c.call_tool("query_scene", {})).structured_content
                res["state"] = (await c.call_tool("get_robot_state", {})).structured_content
                d.stop()
            await c.call_tool("resume", {})
            res["after"] = (await c.call_tool("query_scene", {})).structured_content
            return res

    res = anyio.run(go)
    assert res["query"]["stale"] is True and res["query"]["robot"]["busy"] == "move_to"
    assert res["state"]["stale"] is True
    assert res["after"]["stale"] is False and res["after"]["robot"]["busy"] is None


# ------------------------------------------------------------------------------------------------- results


def test_results_are_not_revalidated_and_the_text_carries_the_structured_json(session, monkeypatch):
    from mcp.server.mcpserver.utilities.func_metadata import FuncMetadata

    server = build_server(session.dispatcher)  # built first: building derives the schemas through the adapter
    validated = []
    adapter = FuncMetadata._output_adapter

    def spy(self: Any, model: Any) -> Any:
        validated.append(model)
        return adapter(self, model)

    monkeypatch.setattr(FuncMetadata, "_output_adapter", spy)

    async def go() -> CallToolResult:
        async with Client(server) as c:
            return await c.call_tool("query_scene", {})

    r = anyio.run(go)
    assert validated == []
    sentence, _, body = r.content[-1].text.partition("\n")
    assert sentence.startswith("Robot at") and json.loads(body) == r.structured_content


def test_a_query_asked_again_with_nothing_changed_answers_with_a_copy_of_its_last_result(session, monkeypatch):
    """An idle robot polled: the report, its JSON and its text are built once per snapshot and state (the e-stop,
    the running tool, a stale answer's time), and every answer is a result object of its own."""
    d = session.dispatcher
    built: list[str] = []
    for name in ("scene_report", "robot_state_report"):
        real = getattr(d, name)
        monkeypatch.setattr(d, name, lambda *a, _real=real, _n=name: (built.append(_n), _real(*a))[1])

    async def go() -> dict[str, Any]:
        out: dict[str, Any] = {}
        async with Client(build_server(d)) as c:
            first = await c.call_tool("query_scene", {})
            again = await c.call_tool("query_scene", {})
            state1 = await c.call_tool("get_robot_state", {})
            state2 = await c.call_tool("get_robot_state", {})
            out["idle_builds"] = list(built)
            out["same"] = (first.structured_content == again.structured_content
                           and first.content[0].text == again.content[0].text
                           and state1.structured_content == state2.structured_content)
            await c.call_tool("stop", {})                 # the e-stop is in the report: built again
            out["latched"] = (await c.call_tool("query_scene", {})).structured_content["robot"]["estop_latched"]
            await c.call_tool("resume", {})
            out["released"] = (await c.call_tool("query_scene", {})).structured_content["robot"]["estop_latched"]
            d.thread.call(d.robot.sim.step, 3)            # the sim stepped: a new snapshot, a new report
            out["stepped"] = (await c.call_tool("query_scene", {})).structured_content["sim_time_s"]
            out["first_time"] = first.structured_content["sim_time_s"]
            out["builds"] = list(built)
        return out

    out = anyio.run(go)
    assert out["idle_builds"] == ["scene_report", "robot_state_report"] and out["same"]
    assert out["latched"] is True and out["released"] is False
    assert out["stepped"] > out["first_time"]
    assert out["builds"].count("scene_report") == 4      # first, latched, released, stepped


def test_each_answer_from_the_last_result_is_an_object_of_its_own():
    from ctm_mcp.server.app import _LastAnswer
    from mcp_types import TextContent

    memo, state = _LastAnswer(), object()
    result = CallToolResult(content=[TextContent(type="text", text="x")], structured_content={"a": 1})
    key = (state, False, False, None, None, "scene", 0)
    first = memo.put(key, result)
    again = memo.get((state, False, False, None, None, "scene", 0))
    assert again is not None and again is not first and again.structured_content == {"a": 1}
    assert memo.get((object(), False, False, None, None, "scene", 0)) is None   # another snapshot, equal or not
    assert memo.get((state, False, True, None, None, "scene", 0)) is None       # the e-stop latched since
