"""``ctm-mcp-replay --rerun`` on a real session: a task with a halted motion, a cancelled one, renders, refused and
invalid calls and a reset, re-run from the log alone, lands every object where the log says (the sim is
deterministic)."""

from __future__ import annotations

import anyio
import pytest
from mcp import Client

from ctm_mcp.server import replay
from ctm_mcp.server.app import build_server
from ctm_mcp.server.session import RobotSession


async def _until_moving(client: Client, tg, tool: str, args: dict, out: dict) -> None:
    started = anyio.Event()

    async def on_progress(*_: object) -> None:
        started.set()

    async def run() -> None:
        out[tool] = await client.call_tool(tool, args, progress_callback=on_progress)

    tg.start_soon(run)
    with anyio.fail_after(60):
        await started.wait()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A session driven through the server in-process (the SDK's in-memory client), then closed."""
    log_dir = tmp_path_factory.mktemp("rerun")
    session = RobotSession.open(log_dir=log_dir)
    server = build_server(session.dispatcher)

    async def drive() -> None:
        async with Client(server) as c:
            out: dict = {}
            await c.call_tool("look", {})
            async with anyio.create_task_group() as tg:  # an e-stop halts a motion half-way
                await _until_moving(c, tg, "move_to", {"target": "far counter"}, out)
                await c.call_tool("stop", {})
            assert out["move_to"].structured_content["error"] == "stopped"
            assert (await c.call_tool("grasp", {"object": "coke"})).structured_content["error"] == "estop_latched"
            await c.call_tool("resume", {})
            async with anyio.create_task_group() as tg:  # a cancelled call halts one too
                await _until_moving(c, tg, "move_to", {"target": "close counter"}, out)
                tg.cancel_scope.cancel()
            await c.call_tool("move_to", {"x": "nan", "y": 0})
            for tool, args in [("move_to", {"target": "table"}), ("grasp", {"object": "coke"}), ("look", {}),
                               ("move_to", {"target": "user"}), ("place", {"location": "user"}),
                               ("reset_scene", {"scene": "two cokes on table, sponge on far counter", "seed": 5}),
                               ("move_to", {"target": "coke_2"}), ("grasp", {"object": "coke_2", "hand": "left"}),
                               ("move_to", {"target": "trash can"}), ("place", {"location": "trash can"})]:
                result = await c.call_tool(tool, args)
                assert not result.is_error or tool == "place", result.content[-1].text

    try:
        anyio.run(drive)
    finally:
        session.close()
    (path,) = log_dir.glob("session-*.mcap")
    return path


def test_rerun_reproduces_the_final_object_positions(recorded):
    report = replay.rerun_session(replay.read_session(recorded))
    assert report.missing == [] and set(report.differences_m) == {"coke", "coke_2", "sponge"}
    assert report.max_difference_m < 1e-6, report.differences_m
    # re-issued: the 2 halted moves, 8 motions and the reset; skipped: the refused grasp and the invalid move
    assert report.calls == 11 and report.skipped == 2


def test_rerun_from_the_command_line(recorded, capsys):
    assert replay.main([str(recorded), "--rerun", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "#2 move_to" in out and "-> stopped" in out and "re-issued 11 calls" in out
    assert out.rstrip().endswith("rerun: largest difference in final object positions: 0.000e+00 m")
