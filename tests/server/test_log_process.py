"""The session log's writer process (``open_session_log(..., writer="process")``, the server's default): the same
file as the writer thread, the counters and sinks through the pipe, and what happens when either process dies."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.log import CallRecord, GateMsg, SimSpanS, WallSpanNs
from ctm_mcp.server.log_process import ProcessSessionLog
from ctm_mcp.server.mcap_log import SessionLog, open_session_log
from ctm_mcp.server.replay import read_session

NAMES = [f"joint_{i}" for i in range(12)]
PNG_1x1 = bytes.fromhex(
    "89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489"
    "0000000d49444154789c6360f8cfc0f01f0005000201e5273de20000000049454e44ae426082"
)


def _sample(i: int) -> dict:
    """A joint state as the robot hands it over (``KitchenRobot.joint_state_sample()``: float lists)."""
    still = 40 <= i < 80  # a still stretch: idle decimation at work
    j = 40 if still else i
    q = [0.013 * j + 0.001 * k for k in range(len(NAMES))]
    v = [0.0 if still else 0.3] * len(NAMES)
    return {"sim_time_s": 0.01 * i, "names": NAMES, "position": q, "velocity": v,
            "torque_command": [1.25] * len(NAMES), "torque_filtered": [1.2] * len(NAMES), "pwm": [0.05] * len(NAMES),
            "base_x": 0.1 * j, "base_y": -0.2, "base_yaw": 0.3}


def _call(i: int) -> CallRecord:
    t = 1_700_000_000_000_000_000 + i  # fixed: the two files are compared
    return CallRecord(call_id=i, tool="move_to", arguments={"target": "table"}, result={"arrived": True},
                      wall_time_ns=WallSpanNs(start=t, end=t + 1000), sim_time_s=SimSpanS(start=1.0, end=2.5))


def _log_everything(log: SessionLog) -> None:
    log.log_joint_state(_sample(0), force=True)
    for i in range(1, 150):
        log.log_joint_state(_sample(i), force=(i == 149))
        if i % 10 == 0:
            log.log_objects({"coke": [0.5, 0.1 + 0.01 * i, 0.8, 1.0, 0.0, 0.0, 0.0]}, 0.01 * i,
                            base_pose=[0.0, 0.0, 0.79, 1.0, 0.0, 0.0, 0.0],
                            info={"coke": {"kind": "coke", "location": "table", "held_by": None}})
        if i % 50 == 0:
            log.log_call(_call(i // 50))
            log.log_gate(GateMsg(call_id=i // 50, tool="move_to", arguments={"target": "table"},
                                 decision="execute", predicted="success", certainty=0.9, epsilon=0.05, gamma=0.5,
                                 slabs=1, ticks=6, branches=3, winner=0, latency_ms=2.0, mode="on"))
    log.log_image(PNG_1x1, 1, 1, 1.0)
    log.log_image(np.zeros((2, 2)), 2, 2, 1.1)  # not an encoded image: logged without data, and an error record
    log.log_metadata("note", {"what": "a test"})


def _content(path: Path) -> list[tuple[str, int, dict]]:
    """Every message in file order: topic, sequence and its JSON without the stamps (the log times differ)."""
    out = []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            body = json.loads(message.data)
            body.pop("timestamp", None)
            for t in body.get("transforms", ()):
                t.pop("timestamp", None)
            out.append((channel.topic, message.sequence, body))
    return out


def _end_record(path: Path) -> dict:
    with open(path, "rb") as f:
        return {m.name: m.metadata for m in make_reader(f).iter_metadata()}["session_end"]


def test_the_writer_process_writes_what_the_writer_thread_writes(tmp_path: Path):
    results = {}
    for writer in ("thread", "process"):
        got: list[str] = []
        log = open_session_log(tmp_path / writer, {"seed": "3"}, idle_hz=5.0, writer=writer)
        assert isinstance(log, ProcessSessionLog) == (writer == "process")
        log.add_sink(lambda topic, data, ns, got=got: got.append(topic))
        _log_everything(log)
        counts = log.counts()
        stats = log.stats()
        log.close()
        assert log.closed and log.dropped == 0
        results[writer] = (_content(log.path), counts, stats, got, log.errors, log.decimated, _end_record(log.path),
                           log.path)
    thread, process = results["thread"], results["process"]
    assert process[0] == thread[0]  # message for message, in the same order, the same JSON
    assert process[1] == thread[1] and process[1][S.TOPIC_JOINT_STATES] > 0 and process[1][S.TOPIC_CALLS] == 2
    assert process[3] == thread[3] and len(process[3]) == sum(process[1].values())  # the sinks saw every message
    assert process[4] == thread[4] == 1  # the raw pixels, refused
    assert process[5] == thread[5] > 0  # the still stretch, decimated the same way
    for key in ("counts", "errors", "decimated", "dropped", "part"):
        assert process[6][key] == thread[6][key], key
    assert process[2]["parts"] == 1 and process[2]["bytes"] > 0
    rec = read_session(process[7])
    assert rec.finalised and rec.session["seed"] == "3" and rec.session["pid"] == str(os.getpid())


def test_the_file_is_finalised_when_the_server_process_is_killed(tmp_path: Path):
    """SIGKILL of the process that logs: its writer process reads the end of the pipe and finalises the file,
    with everything that had been handed over."""
    code = textwrap.dedent("""
        import sys, time
        from pathlib import Path
        from ctm_mcp.server.mcap_log import SessionLog, open_session_log
        log = open_session_log(Path(sys.argv[1]), {"seed": "11"}, writer="process")
        names = ["a", "b"]
        for i in range(300):
            log.log_joint_state({"sim_time_s": 0.01 * i, "names": names, "position": [0.01 * i, 0.0],
                                 "velocity": [1.0, 0.0], "torque_command": [0.0, 0.0],
                                 "torque_filtered": [0.0, 0.0], "pwm": [0.0, 0.0], "base_x": 0.0, "base_y": 0.0,
                                 "base_yaw": 0.0})
        log.sync(20.0)  # handed over to the writer process
        print("READY", log.writer_pid, flush=True)
        time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("READY"), line
        writer_pid = int(line.split()[1])
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and _alive(writer_pid):
            time.sleep(0.05)
        assert not _alive(writer_pid)
    finally:
        if proc.poll() is None:
            proc.kill()
    path, = tmp_path.glob("session-*.mcap")
    assert path.read_bytes().endswith(b"\x89MCAP0\r\n")  # finalised: summary and footer
    rec = read_session(path)
    assert rec.finalised and len(rec.joint_states) == 300
    assert [m["position"][0] for m in rec.joint_states] == pytest.approx([0.01 * i for i in range(300)])
    assert json.loads(_end_record(path)["counts"])[S.TOPIC_JOINT_STATES] == 300


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (our grandchild, reaped by init eventually) is gone for this purpose
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_a_dead_writer_process_is_counted_and_the_log_calls_go_on(tmp_path: Path):
    log = open_session_log(tmp_path, {}, writer="process")
    assert isinstance(log, ProcessSessionLog)
    log.log_call(_call(1))
    log.flush()
    assert log.counts()[S.TOPIC_CALLS] == 1 and log.errors == 0
    pid = log.writer_pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while log.writer_pid is not None and time.monotonic() < deadline:
        time.sleep(0.02)
    for i in range(2, 6):
        log.log_call(_call(i))  # never raises
    log.sync(5.0)
    log.close()
    assert log.closed and log.errors >= 1 and "writer process" in (log.last_error or "")
    assert log.dropped >= 4  # the calls made after it died: counted, not silently lost
