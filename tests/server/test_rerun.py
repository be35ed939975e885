"""``ctm-mcp-replay --rerun`` on a real session: the real server as a subprocess (gate on), driven over stdio by the
SDK's own client through a stop, a cancellation, refusals, a grasp and a reset, then re-run from its MCAP file alone.
The re-run is exact (the sim is deterministic): every re-run call ends with the outcome the log holds and with the
base, every joint and every object within 1e-6 of the log's end-of-call state, and the command exits 0. A copy of
the log with one end-of-call state or one outcome changed (rewritten with the ``mcap`` writer) makes it exit 1 and
name the call."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import anyio
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from server_harness import server_env, stdio_remote

from ctm_mcp.schemas import log as S
from ctm_mcp.server import replay

SCENE = "coke on table at back, pepsi on table"
RESET = {"scene": "sponge on far counter, robot at table", "seed": 3}
REPLAY = [sys.executable, "-m", "ctm_mcp.server.replay"]


async def _until_moving(client: Any, tg: Any, tool: str, args: dict, out: dict) -> None:
    """Start ``tool`` in ``tg`` and return once its progress notifications say the base has driven a fifth of the
    way."""
    started = anyio.Event()

    async def on_progress(progress: float, *_: object) -> None:
        if progress >= 0.2:
            started.set()

    async def run() -> None:
        out[tool] = await client.call_tool(tool, args, progress_callback=on_progress)

    tg.start_soon(run)
    with anyio.fail_after(120):
        await started.wait()


async def _drive(client: Any) -> dict[str, Any]:
    """The session. Returns the structured results by step name."""
    seen: dict[str, Any] = {}

    async def call(name: str, tool: str, args: dict) -> Any:
        result = await client.call_tool(tool, args)
        seen[name] = result.structured_content
        return result.structured_content

    out: dict = {}
    async with anyio.create_task_group() as tg:  # an e-stop halts a move half-way
        await _until_moving(client, tg, "move_to", {"target": "far counter"}, out)
        await client.call_tool("stop", {})
    seen["stopped"] = out.pop("move_to").structured_content
    await call("latched", "grasp", {"object": "coke"})  # refused: the e-stop is latched
    await call("resume", "resume", {})
    async with anyio.create_task_group() as tg:  # a cancelled request halts one too
        await _until_moving(client, tg, "move_to", {"target": "table"}, out)
        tg.cancel_scope.cancel()
    await call("invalid", "move_to", {"x": "nan", "y": 0})
    await call("table", "move_to", {"target": "table", "wait": True})  # waits for the cancelled one to end
    await call("refused", "grasp", {"object": "coke", "hand": "left"})  # far out of reach: the checks refuse it
    await call("grasp", "grasp", {"object": "pepsi"})
    await call("reset", "reset_scene", RESET)
    await call("after_reset", "move_to", {"target": "user"})
    return seen


@pytest.fixture(scope="module")
def recorded(module_dir: Path) -> tuple[Path, dict[str, Any]]:
    """One server session (stdio, gate on), closed (so its log is finalised) before the tests read it."""
    with stdio_remote(module_dir / "server", "--gate", "on", "--gate-deadline-ms", "20000", "--scene", SCENE) as remote:
        path = remote.log_path
        seen = remote.run(_drive)
    return path, seen


def _calls(path: Path) -> list[dict[str, Any]]:
    return replay.read_session(path).calls


def _replay(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*REPLAY, *args], capture_output=True, text=True, env=server_env(), timeout=300)


def test_the_session_did_what_the_rerun_must_reproduce(recorded):
    path, seen = recorded
    assert seen["stopped"]["error"] == "stopped" and seen["latched"]["error"] == "estop_latched"
    assert seen["invalid"]["error"] == "invalid_arguments"
    assert seen["refused"]["error"] == "infeasible", seen["refused"]
    assert seen["refused"]["motion"]["reason"] == "unreachable" and seen["refused"]["motion"]["gate"] is None
    assert seen["table"]["reason"] == "reached" and seen["grasp"]["reason"] == "grasped", (seen["table"], seen["grasp"])
    assert seen["reset"]["seed"] == RESET["seed"] and seen["after_reset"]["reason"] == "reached"
    # The halt time is logged, in the report and in the skill's details: the control step where the stop was
    # noticed, 0.3 s (the settling) before the skill ended.
    rec = replay.read_session(path)
    calls = rec.calls
    halted = [c for c in calls if c["tool"] == "move_to" and replay._motion_report(c)
              and replay._motion_report(c)["reason"] == "stopped"]
    assert len(halted) == 2, [(c["call_id"], c.get("result")) for c in calls]  # the e-stopped and the cancelled one
    base = (rec.joint_states[0]["base_x"], rec.joint_states[0]["base_y"])  # where the robot started
    for c in halted:
        report = replay._motion_report(c)
        assert report["halted_at_s"] == report["details"]["halted_at_s"]
        start = c["sim_time_s"]["start"]
        assert start < report["halted_at_s"] == pytest.approx(start + report["duration_s"] - 0.3, abs=1e-3)
        # halted while driving: the base had covered some of the way
        halted_base = (report["robot"]["base"]["x"], report["robot"]["base"]["y"])
        assert math.dist(base, halted_base) > 0.05, (base, halted_base)
        base = halted_base
    cancelled = halted[1]
    assert cancelled["is_error"] and "cancelled" in cancelled["error"]


def test_rerun_of_the_session_is_exact(recorded):
    path, _ = recorded
    p = _replay(str(path), "--rerun", "--quiet")
    assert p.returncode == 0, p.stdout + p.stderr
    lines = p.stdout.splitlines()
    assert lines[-1].startswith("rerun: exact: every outcome as logged, every state within 1e-06 of the log"), lines
    calls = {c["call_id"]: c for c in _calls(path)}
    rerun = [ln for ln in lines if ln.startswith("  #")]
    # every motion and reset has a line: re-run and exact, or skipped (the refusals and the invalid call)
    motions = [c for c in calls.values() if c["tool"] in ("move_to", "grasp", "place", "reset_scene")]
    assert len(rerun) == len(motions) == 9, lines
    skipped = [ln for ln in rerun if "-> skipped" in ln]
    # The infeasible grasp is re-issued (the checks refuse it again, nothing moves); the latched and invalid calls
    # never reached the robot.
    assert len(skipped) == 2 and all("estop_latched" in ln or "invalid_arguments" in ln for ln in skipped), skipped
    done = [ln for ln in rerun if "-> skipped" not in ln]
    assert len(done) == 7 and all(": exact (largest difference 0.0e+00)" in ln for ln in done), done
    assert sum("-> stopped (failure) at " in ln for ln in done) == 2
    assert "re-issued 7 calls, skipped 2 that never reached the robot; compared the state after 7 of them" in p.stdout, \
        p.stdout


# --- a tampered log ---------------------------------------------------------------------------------------------


def _tampered_copy(src: Path, dst: Path, edit: Callable[[str, int, dict[str, Any]], dict[str, Any] | None]) -> int:
    """Copy an MCAP file record by record with the ``mcap`` writer, passing each message's decoded JSON through
    ``edit(topic, log_time, data)`` (which returns the new data, or None to keep it). Returns how many it changed."""
    changed = 0
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        header, summary = reader.get_header(), reader.get_summary()
        w = Writer(g)
        w.start(profile=header.profile, library=header.library)
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0),
                                               dict(c.metadata)) for cid, c in summary.channels.items()}
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            data = msg.data
            new = edit(channel.topic, msg.log_time, json.loads(data))
            if new is not None:
                data, changed = json.dumps(new).encode(), changed + 1
            w.add_message(channel_ids[channel.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()
    return changed


def _end_sample_time(path: Path, call: dict[str, Any], topic: str) -> int:
    """The log time of the joint state (``topic`` /robot/joint_states) or object snapshot (/scene/objects_info)
    the server logged at the end of ``call`` (a call before any reset): the last one at the sim time the call
    ended, before the call's record."""
    rec = replay.read_session(path)
    record = next(m.log_time_ns for m in rec.messages[S.TOPIC_CALLS] if m.data["call_id"] == call["call_id"])
    end = (replay._motion_report(call) or {})["sim_time_s"]
    return [m.log_time_ns for m in rec.messages[topic] if m.log_time_ns <= record and m.data["sim_time_s"] == end][-1]


def test_a_tampered_end_state_fails_the_rerun_naming_the_call(recorded, tmp_path):
    path, _ = recorded
    calls = _calls(path)
    stopped = next(c for c in calls if c["tool"] == "move_to" and c["is_error"] and c["result"]["error"] == "stopped")
    grasp = next(c for c in calls if c["tool"] == "grasp" and not c["is_error"])
    at = _end_sample_time(path, stopped, S.TOPIC_JOINT_STATES)
    obj_time = _end_sample_time(path, grasp, S.TOPIC_OBJECTS_INFO)  # /scene/objects has the same log time

    def edit(topic: str, log_time: int, data: dict[str, Any]) -> dict[str, Any] | None:
        if topic == S.TOPIC_JOINT_STATES and log_time == at:  # the stopped move's last joint state: one knee
            i = data["names"].index("left_knee_joint")
            data["position"][i] += 5e-6
            return data
        if topic == S.TOPIC_OBJECTS and log_time == obj_time:  # where the grasped pepsi was, 2 um higher
            tf = next(t for t in data["transforms"] if t["child_frame_id"] == "pepsi")
            tf["translation"]["z"] += 2e-6
            return data
        return None

    bad = tmp_path / "tampered.mcap"
    assert _tampered_copy(path, bad, edit) == 2
    p = _replay(str(bad), "--rerun", "--quiet")
    assert p.returncode == 1, p.stdout + p.stderr
    verdict = p.stdout[p.stdout.index("rerun: NOT EXACT"):]
    differing = [ln for ln in verdict.splitlines()[1:] if ln.startswith("  #")]
    assert len(differing) == 2, verdict
    assert differing[0].startswith(f'  #{stopped["call_id"]} move_to {{"target":"far counter"}}: ')
    assert "joint left_knee_joint off by 5.000e-06 rad" in differing[0]
    assert differing[1].startswith(f'  #{grasp["call_id"]} grasp {{"object":"pepsi"}}: ')
    assert "object pepsi off by 2.000e-06 m" in differing[1]


def test_a_tampered_outcome_fails_the_rerun_naming_the_call(recorded, tmp_path):
    path, _ = recorded
    table = next(c for c in _calls(path) if c["tool"] == "move_to" and c["arguments"].get("wait"))

    def edit(topic: str, log_time: int, data: dict[str, Any]) -> dict[str, Any] | None:
        if topic == S.TOPIC_CALLS and data["call_id"] == table["call_id"]:
            data["result"]["reason"], data["result"]["success"] = "missed", False
            return data
        return None

    bad = tmp_path / "tampered.mcap"
    assert _tampered_copy(path, bad, edit) == 1
    report = replay.rerun_session(replay.read_session(bad))
    assert not report.exact and [c.call_id for c in report.mismatches] == [table["call_id"]]
    assert report.mismatches[0].differences == ["outcome reached (success), logged missed (failure)"]
    assert report.mismatches[0].state is not None and report.mismatches[0].state.largest == 0.0


def test_a_log_from_before_halted_at_s_still_reruns_exactly(recorded, tmp_path):
    # Such a log has only duration_s, which also counts the 0.3 s settle after the halt: the re-run halts 0.3 s
    # before the skill's end.
    path, _ = recorded

    def edit(topic: str, log_time: int, data: dict[str, Any]) -> dict[str, Any] | None:
        if topic != S.TOPIC_CALLS or not isinstance(data.get("result"), dict):
            return None
        report = replay._motion_report(data)
        if report is None or "halted_at_s" not in report["details"]:
            return None
        report.pop("halted_at_s", None)
        report["details"].pop("halted_at_s")
        return data

    old = tmp_path / "old.mcap"
    assert _tampered_copy(path, old, edit) == 2
    report = replay.rerun_session(replay.read_session(old))
    assert report.exact, [(c.call_id, c.differences) for c in report.mismatches]
    halted = [c for c in report.checks if c.halted_at_s is not None]
    logged = [replay._motion_report(c)["halted_at_s"] for c in _calls(path) if replay._halt_time(c) is not None]
    assert [c.halted_at_s for c in halted] == logged and len(logged) == 2
