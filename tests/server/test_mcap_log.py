"""The session log: schemas, round trips through the real mcap reader, bad input, threads, kills and signals."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.log import (
    CallRecord,
    GateMsg,
    JointStateMsg,
    SessionMetadata,
    SimSpanS,
    SlabTrace,
    WallSpanNs,
)
from ctm_mcp.server.mcap_log import SessionLog, install_signal_handlers, open_session_log, read_raw, recover
from ctm_mcp.server.replay import read_session

PNG_1x1 = bytes.fromhex(
    "89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489"
    "0000000d49444154789c6360f8cfc0f01f0005000201e5273de20000000049454e44ae426082"
)
NAMES = [f"joint_{i}" for i in range(29)]


def _js(i: int, **kw) -> JointStateMsg:
    q = [0.01 * i + 0.001 * k for k in range(len(NAMES))]
    return JointStateMsg(
        sim_time_s=0.02 * i, names=NAMES, position=q, velocity=[0.5] * len(NAMES),
        torque_command=np.full(len(NAMES), 1.5), torque_filtered=[1.4] * len(NAMES), pwm=[0.1] * len(NAMES),
        base_x=0.1, base_y=-0.2, base_yaw=0.3, **kw,
    )


def _call(i: int, **kw) -> CallRecord:
    t = time.time_ns()
    base = dict(call_id=i, tool="move_to", arguments={"target": "counter"}, result={"arrived": True},
                wall_time_ns=WallSpanNs(start=t, end=t + 1000), sim_time_s=SimSpanS(start=1.0, end=2.5))
    base.update(kw)
    return CallRecord(**base)


def _messages(path: Path) -> dict[str, list[dict]]:
    """Every message of a finalised file through mcap's (seeking) reader, decoded from JSON."""
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def _streaming_messages(path: Path) -> tuple[list[tuple[str, dict]], Exception | None]:
    """Messages of a possibly truncated file: mcap's non-seeking reader, in file order, up to the torn tail."""
    got: list[tuple[str, dict]] = []
    err = None
    with open(path, "rb") as f:
        try:
            for _schema, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(
                log_time_order=False
            ):
                got.append((channel.topic, json.loads(message.data)))
        except Exception as exc:  # the torn tail
            err = exc
    return got, err


@pytest.fixture(params=["thread", "process"])
def log(tmp_path: Path, request: pytest.FixtureRequest):
    """A session log with each writer: a thread of this process, and a writer process (the server's default)."""
    lg = open_session_log(tmp_path, SessionMetadata(seed=7, scene={"objects": ["coke"]}, gate_mode="shadow",
                                                    model_hashes={"ctm.pt": "ab12"}).to_mcap(), writer=request.param)
    yield lg
    lg.close()


# --------------------------------------------------------------------------------------------------------- schemas


def _walk(node):
    if isinstance(node, dict):
        yield node
        for v in node.values():
            yield from _walk(v)
    elif isinstance(node, list):
        for v in node:
            yield from _walk(v)


def test_schemas_are_json_schema_with_foxglove_names():
    for topic, model in S.TOPIC_MODELS.items():
        sch = S.json_schema(model)
        assert sch["type"] == "object" and sch["title"] == S.schema_name(model)
        assert not any("$ref" in n or "$defs" in n for n in _walk(sch)), f"{topic}: refs must be inlined"
    assert S.schema_name(S.TOPIC_MODELS["/camera/head/rgb"]) == "foxglove.CompressedImage"
    assert S.schema_name(S.TOPIC_MODELS["/scene/objects"]) == "foxglove.FrameTransforms"
    img = S.json_schema(S.CompressedImage)
    assert set(img["properties"]) == {"timestamp", "frame_id", "data", "format"}
    assert img["properties"]["data"]["type"] == "string"
    assert img["properties"]["data"]["contentEncoding"] == "base64"
    assert set(img["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}
    tf = S.json_schema(S.FrameTransforms)["properties"]["transforms"]["items"]
    assert set(tf["properties"]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert set(tf["properties"]["translation"]["properties"]) == {"x", "y", "z"}
    assert set(tf["properties"]["rotation"]["properties"]) == {"x", "y", "z", "w"}
    for model in S.TOPIC_MODELS.values():  # our own: sim time inside
        if not S.schema_name(model).startswith("foxglove."):
            assert "sim_time_s" in S.json_schema(model)["properties"]


def test_file_channels_and_schemas(log: SessionLog):
    log.close()
    with open(log.path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(topics) >= {"/mcp/calls", "/robot/joint_states", "/scene/objects", "/scene/objects_info",
                           "/camera/head/rgb", "/ctm/gate"}
    assert topics["/camera/head/rgb"].name == "foxglove.CompressedImage"
    assert topics["/scene/objects"].name == "foxglove.FrameTransforms"
    for topic, schema in topics.items():
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data) == S.json_schema(S.TOPIC_MODELS[topic])
    assert all(c.message_encoding == "json" for c in summary.channels.values())
    assert re.fullmatch(r"session-\d{8}T\d{6}\.\d{6}Z-\d+(-\d+)?\.mcap", log.path.name)


def test_unique_paths(tmp_path: Path):
    a, b = SessionLog.open(tmp_path, {}), SessionLog.open(tmp_path, {})
    try:
        assert a.path != b.path and a.path.parent == tmp_path == b.path.parent
    finally:
        a.close()
        b.close()


# ------------------------------------------------------------------------------------------------------ round trip


def test_round_trip_every_topic(log: SessionLog):
    jsonschema = pytest.importorskip("jsonschema")
    log.log_joint_state(_js(3))
    log.log_objects({"coke": [0.5, 0.1, 0.8, 1.0, 0.0, 0.0, 0.0], "apple": [0.2, 0.3, 0.9]}, 0.06,
                    base_pose=np.array([0.0, 0.0, 0.79, 0.7071, 0.0, 0.0, 0.7071]),
                    info={"coke": {"kind": "coke", "location": "counter", "held_by": None}})
    log.log_image(PNG_1x1, 1, 1, 0.08)
    log.log_call(_call(1, arguments={"target": "counter", "speed": np.float32(0.5)}))
    log.log_gate(GateMsg(call_id=1, tool="move_to", arguments={"target": "counter"}, decision="execute",
                         predicted="success", certainty=0.91, epsilon=0.05, gamma=0.9, slabs=2, ticks=16, branches=4,
                         winner=2, latency_ms=12.5, mode="shadow", outcome="success", outcome_is_error=False,
                         trace=[SlabTrace(slab=1, certainty=[0.5, 0.6, 0.7, 0.8], consensus_certainty=0.7,
                                          epsilon=0.1, affect_norm=1.2)]))
    counts = log.counts()
    log.close()
    msgs = _messages(log.path)
    assert {t: len(v) for t, v in msgs.items()} == {t: n for t, n in counts.items() if n}

    js = msgs["/robot/joint_states"][0]
    assert js["names"] == NAMES and js["sim_time_s"] == pytest.approx(0.06)
    assert js["position"][1] == pytest.approx(0.031) and js["torque_command"] == [1.5] * 29
    assert (js["base_x"], js["base_y"], js["base_yaw"]) == (0.1, -0.2, 0.3)
    assert set(js["timestamp"]) == {"sec", "nsec"}

    assert set(msgs["/scene/objects"][0]) == {"transforms"}  # exactly Foxglove's layout
    assert set(msgs["/camera/head/rgb"][0]) == {"timestamp", "frame_id", "data", "format"}
    tfs = msgs["/scene/objects"][0]["transforms"]
    by_child = {t["child_frame_id"]: t for t in tfs}
    assert set(by_child) == {"coke", "apple", S.ROBOT_BASE_FRAME}
    assert all(t["parent_frame_id"] == "world" for t in tfs)
    assert by_child["coke"]["translation"] == {"x": 0.5, "y": 0.1, "z": 0.8}
    assert by_child["coke"]["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}  # wxyz in, xyzw out
    assert by_child[S.ROBOT_BASE_FRAME]["rotation"]["z"] == pytest.approx(0.7071)
    assert by_child["apple"]["rotation"]["w"] == 1.0
    info = msgs["/scene/objects_info"][0]
    assert info["sim_time_s"] == 0.06
    assert {o["name"]: o["kind"] for o in info["objects"]} == {"coke": "coke", "apple": None}

    img = msgs["/camera/head/rgb"][0]
    assert img["format"] == "png" and img["frame_id"] == S.HEAD_CAMERA_FRAME
    assert S.CompressedImage.model_validate_json(json.dumps(img)).data == PNG_1x1  # base64 in JSON
    meta = msgs["/camera/head/info"][0]
    assert (meta["width"], meta["height"], meta["sim_time_s"], meta["size_bytes"]) == (1, 1, 0.08, len(PNG_1x1))
    assert meta["timestamp"] == img["timestamp"]

    call = msgs["/mcp/calls"][0]
    assert call["tool"] == "move_to" and call["arguments"] == {"target": "counter", "speed": 0.5}
    assert call["result"] == {"arrived": True} and call["is_error"] is False and call["error"] is None
    assert call["sim_time_s"] == {"start": 1.0, "end": 2.5} and call["call_id"] == 1
    assert set(call["wall_time_ns"]) == {"start", "end"}

    gate = msgs["/ctm/gate"][0]
    assert gate["decision"] == "execute" and gate["agrees"] is True and gate["winner"] == 2
    assert gate["trace"][0]["branch_certainty"] == [0.5, 0.6, 0.7, 0.8]

    # every message validates against its channel's schema
    for topic, items in msgs.items():
        for m in items:
            jsonschema.validate(m, S.json_schema(S.TOPIC_MODELS[topic]))


def test_session_metadata_record(log: SessionLog):
    log.close()
    with open(log.path, "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    meta = records["session"]
    assert meta["seed"] == "7" and meta["gate_mode"] == "shadow"
    assert json.loads(meta["model_hashes"]) == {"ctm.pt": "ab12"}
    assert json.loads(meta["scene"]) == {"objects": ["coke"]}
    assert meta["package_version"] and meta["start_wall_time"].endswith("+00:00") and meta["log_format"] == S.LOG_FORMAT_VERSION == "2"
    back = SessionMetadata.from_mcap(meta)
    assert back.seed == 7 and back.model_hashes == {"ctm.pt": "ab12"}
    assert json.loads(records["session_end"]["counts"])["/mcp/calls"] == 0


def test_gate_from_verdict():
    from pydantic import BaseModel

    class Trace(BaseModel):  # the shape of ctm_mcp.ctm.verdict.SlabTrace / Verdict
        slab: int
        ticks: int
        branch_certainty: list[float]
        consensus_certainty: float
        epsilon: float
        affect_norm: float

    class Verdict(BaseModel):
        predicted: str
        probabilities: dict[str, float]
        certainty: float
        epsilon: float
        slabs: int
        ticks: int
        branches: int
        winner: int | None
        halted: bool
        latency_ms: float
        timed_out: bool
        safe_pass: bool
        source: str
        affect: list[float]
        trace: list[Trace]

    v = Verdict(predicted="unsafe", probabilities={"success": 0.1, "unsafe": 0.9}, certainty=0.8, epsilon=0.2,
                slabs=2, ticks=16, branches=4, winner=None, halted=False, latency_ms=3.0, timed_out=True,
                safe_pass=True, source="slab_cache", affect=np.array([0.1, np.nan]),
                trace=[Trace(slab=1, ticks=8, branch_certainty=[0.1, 0.2, 0.3, 0.4], consensus_certainty=0.3,
                             epsilon=0.2, affect_norm=0.5)])
    g = GateMsg.from_verdict(v, tool="place", decision="safe_pass", call_id=4, mode="gate", outcome="success")
    assert (g.predicted, g.winner, g.timed_out, g.source, g.agrees) == ("unsafe", None, True, "slab_cache", False)
    assert g.trace[0].branch_certainty == [0.1, 0.2, 0.3, 0.4] and g.trace[0].ticks == 8
    assert g.affect[0] == 0.1 and g.affect[1] is None


# ------------------------------------------------------------------------------------------------------- bad input


class _Weird:
    def __repr__(self):
        raise RuntimeError("no repr")


def test_nan_and_odd_content_never_raise(log: SessionLog):
    nan, inf = float("nan"), float("inf")
    log.log_joint_state(JointStateMsg(sim_time_s=nan, names=["a", "b"], position=[nan, inf], velocity=np.array([-inf, 1]),
                                      base_yaw=nan))
    log.log_call(_call(1, arguments={"x": nan, 3: "int key", "arr": np.array([1.0, np.nan]), "blob": b"\x00\xff", "obj": _Weird(),
                                     "nested": {(1, 2): {1, 2}}, "path": Path("/tmp/x")},
                       result={"score": np.float64(inf)}, is_error=True, error=ValueError("bad target")))
    log.log_objects({"coke": [nan] * 7, "broken": "not a pose", "short": [1.0]}, nan, base_pose=[inf])
    log.log_image(b"not a png at all", None, "x", nan)  # type: ignore[arg-type]
    log.log_gate(GateMsg(tool="grasp", decision="refuse", certainty=nan, trace=[SlabTrace(slab=1, certainty=[nan])]))
    assert log.errors == 0
    log.close()
    log.log_joint_state(_js(1))  # after close: dropped, no exception
    assert log.dropped == 1

    msgs = _messages(log.path)
    js = msgs["/robot/joint_states"][0]
    assert js["sim_time_s"] is None and js["position"] == [None, None] and js["velocity"] == [None, 1.0]
    call = msgs["/mcp/calls"][0]
    assert call["arguments"]["3"] == "int key"
    assert call["arguments"]["x"] is None and call["arguments"]["arr"] == [1.0, None]
    assert call["arguments"]["blob"] == "AP8=" and call["arguments"]["path"] == "/tmp/x"
    assert "unrepresentable" in call["arguments"]["obj"]
    assert call["result"] == {"score": None} and call["error"] == "ValueError: bad target"
    # a pose with a non-finite number has no place in foxglove.FrameTransform (plain numbers): left out, and named
    assert msgs["/scene/objects"][0]["transforms"] == []
    info = msgs["/scene/objects_info"][0]
    assert info["non_finite_frames"] == ["coke", "broken", "short", S.ROBOT_BASE_FRAME]
    assert [o["name"] for o in info["objects"]] == ["coke", "broken", "short"] and info["sim_time_s"] is None
    assert msgs["/ctm/gate"][0]["certainty"] is None
    assert msgs["/camera/head/rgb"][0]["data"] == "bm90IGEgcG5nIGF0IGFsbA=="  # kept, base64
    assert msgs["/camera/head/info"][0]["height"] is None and msgs["/camera/head/info"][0]["width"] is None
    for items in msgs.values():  # all strictly valid JSON (no NaN tokens)
        for m in items:
            json.dumps(m, allow_nan=False)


def test_counts(log: SessionLog):
    for i in range(10):
        log.log_joint_state(_js(i))
    for i in range(3):
        log.log_objects({"coke": [0, 0, 1]}, 0.1 * i)
    log.log_call(_call(1))
    c = log.counts()
    assert c["/robot/joint_states"] == 10 and c["/scene/objects"] == 3 and c["/scene/objects_info"] == 3
    assert c["/mcp/calls"] == 1 and c["/ctm/gate"] == 0 and c["/camera/head/rgb"] == 0
    assert log.next_call_id() == 2


# --------------------------------------------------------------------------------------------------------- threads


def test_two_writer_threads(log: SessionLog):
    n = 400
    errors: list[BaseException] = []

    def joints():
        try:
            for i in range(n):
                log.log_joint_state(_js(i))
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    def calls():
        try:
            for i in range(n):
                log.log_call(_call(i + 1))
                log.log_objects({"coke": [0.1 * i, 0, 1]}, 0.02 * i)
        except BaseException as exc:  # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=joints), threading.Thread(target=calls)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and log.errors == 0
    log.close()
    msgs = _messages(log.path)
    assert len(msgs["/robot/joint_states"]) == n and len(msgs["/mcp/calls"]) == n
    assert len(msgs["/scene/objects"]) == n
    assert sorted(c["call_id"] for c in msgs["/mcp/calls"]) == list(range(1, n + 1))
    with open(log.path, "rb") as f:
        seqs = [m.sequence for _, c, m in make_reader(f).iter_messages(topics=["/robot/joint_states"])]
    assert sorted(seqs) == list(range(1, n + 1))


def test_close_while_threads_write(tmp_path: Path):
    lg = SessionLog.open(tmp_path, {})
    stop = threading.Event()

    def spam():
        i = 0
        while not stop.is_set():
            lg.log_joint_state(_js(i))
            i += 1

    threads = [threading.Thread(target=spam) for _ in range(2)]
    for t in threads:
        t.start()
    time.sleep(0.1)
    lg.close()
    stop.set()
    for t in threads:
        t.join()
    raw = read_raw(lg.path)
    assert raw.finalised and len(raw.messages) == lg.counts()["/robot/joint_states"] > 0


# ---------------------------------------------------------------------------------------------- kills and signals

_CHILD_COMMON = """
import sys, time
from pathlib import Path
from ctm_mcp.server.mcap_log import SessionLog, install_signal_handlers
from ctm_mcp.schemas.log import JointStateMsg, CallRecord, WallSpanNs
NAMES = [f"j{k}" for k in range(29)]
def js(i):
    return JointStateMsg(sim_time_s=i * 0.02, names=NAMES, position=[0.01 * i] * 29, velocity=[0.5] * 29)
def call(i):
    t = time.time_ns()
    return CallRecord(call_id=i, tool="move_to", arguments={"target": "table"}, result={"ok": True},
                      wall_time_ns=WallSpanNs(start=t, end=t))
"""

_KILL_CHILD = _CHILD_COMMON + """
log = SessionLog.open(Path(sys.argv[1]), {"seed": "7"}, flush_interval_s=0.2)
for i in range(300):
    log.log_joint_state(js(i))
log.log_call(call(1))
log.flush()
print("FLUSHED", flush=True)
i = 300
while True:
    log.log_joint_state(js(i))
    i += 1
    time.sleep(0.0005)
"""

_SERVER_CHILD = _CHILD_COMMON + """
import anyio
log = SessionLog.open(Path(sys.argv[1]), {"seed": "7"})
install_signal_handlers(log)
def worker():  # an anyio worker thread logging joint states, as the robot loop does
    i = 0
    while not log.closed:
        log.log_joint_state(js(i))
        i += 1
        time.sleep(0.001)
async def main():
    async with anyio.create_task_group() as tg:
        tg.start_soon(anyio.to_thread.run_sync, worker)
        k = 0
        while True:  # the event loop thread logging calls
            k += 1
            log.log_call(call(k))
            if k == 10:
                print("READY", flush=True)
            await anyio.sleep(0.005)
try:
    anyio.run(main)
finally:
    print("EXITING closed=%s" % log.closed, flush=True)
"""


def _spawn(code: str, log_dir: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), str(log_dir)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_line(proc: subprocess.Popen, word: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if word in line:
            return
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"child never printed {word}: {proc.stderr.read()}")


def _only_file(d: Path) -> Path:
    files = list(d.glob("session-*.mcap"))
    assert len(files) == 1, files
    return files[0]


def test_sigkill_leaves_a_readable_file(tmp_path: Path):
    proc = _spawn(_KILL_CHILD, tmp_path)
    try:
        _wait_line(proc, "FLUSHED")
        time.sleep(0.5)  # more messages, some in flushed chunks, some pending
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    path = _only_file(tmp_path)
    assert not path.read_bytes().endswith(b"\x89MCAP0\r\n")  # no footer: not finalised

    got, err = _streaming_messages(path)  # the mcap library's own reader
    topics = [t for t, _ in got]
    assert topics.count("/robot/joint_states") >= 300 and topics.count("/mcp/calls") == 1
    positions = [m["position"][0] for t, m in got if t == "/robot/joint_states"]
    assert positions[:300] == pytest.approx([0.01 * i for i in range(300)])
    metas = []
    with open(path, "rb") as f:
        try:
            for m in NonSeekingReader(f).iter_metadata():
                metas.append(m)
        except Exception:  # the torn tail
            pass
    assert [(m.name, m.metadata["seed"]) for m in metas] == [("session", "7")]

    rec = read_session(path)
    assert not rec.finalised and rec.session["seed"] == "7"
    assert len(rec.joint_states) >= 300 and len(rec.calls) == 1

    fixed = tmp_path / "fixed.mcap"
    n = recover(path, fixed)
    assert n == len(got)
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == n
        assert {m.name for m in reader.iter_metadata()} == {"session"}


def _run_server_and_signal(tmp_path: Path, sig: int) -> tuple[subprocess.Popen, str]:
    proc = _spawn(_SERVER_CHILD, tmp_path)
    try:
        _wait_line(proc, "READY")
        time.sleep(0.2)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc, out + err


def _assert_finalised(path: Path) -> None:
    data = path.read_bytes()
    assert data.endswith(b"\x89MCAP0\r\n")
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        end = {m.name: m.metadata for m in reader.iter_metadata()}["session_end"]
    counts = json.loads(end["counts"])
    assert summary.statistics.message_count == sum(counts.values())
    assert counts["/mcp/calls"] >= 10 and counts["/robot/joint_states"] > 0
    assert read_session(path).finalised


def test_sigterm_finalises_under_anyio(tmp_path: Path):
    proc, text = _run_server_and_signal(tmp_path, signal.SIGTERM)
    assert proc.returncode == -signal.SIGTERM, text  # finalised, then died by the signal as it would have
    _assert_finalised(_only_file(tmp_path))


def test_sigint_finalises_under_anyio(tmp_path: Path):
    proc, text = _run_server_and_signal(tmp_path, signal.SIGINT)
    assert proc.returncode != 0 and "EXITING closed=True" in text, text
    _assert_finalised(_only_file(tmp_path))


def test_signal_handler_in_process_and_deferred(tmp_path: Path):
    lg = SessionLog.open(tmp_path / "a", {})
    before = signal.getsignal(signal.SIGTERM)
    uninstall = install_signal_handlers(lg, signals=(signal.SIGTERM,), default_action="exit")
    try:
        lg.log_joint_state(_js(0))
        with pytest.raises(SystemExit) as info:
            signal.raise_signal(signal.SIGTERM)
        assert info.value.code == 128 + signal.SIGTERM and lg.closed
    finally:
        uninstall()
    assert signal.getsignal(signal.SIGTERM) == before
    assert read_raw(lg.path).finalised

    # a signal landing while the main thread is inside a write is handled at the end of that write
    lg2 = SessionLog.open(tmp_path / "b", {})
    uninstall = install_signal_handlers(lg2, signals=(signal.SIGTERM,), default_action="exit")
    try:
        with pytest.raises(SystemExit):
            with lg2._locked():
                signal.raise_signal(signal.SIGTERM)
                assert not lg2.closed  # deferred, not run inside the critical section
        assert lg2.closed
    finally:
        uninstall()
    assert read_raw(lg2.path).finalised


def test_flush_interval_bounds_loss(tmp_path: Path):
    lg = SessionLog.open(tmp_path, {}, flush_interval_s=0.1)
    try:
        size0 = lg.path.stat().st_size
        lg.log_joint_state(_js(0))  # one message, then nothing: the background thread flushes it
        deadline = time.monotonic() + 3.0
        while lg.path.stat().st_size == size0 and time.monotonic() < deadline:
            time.sleep(0.02)
        got, _ = _streaming_messages(lg.path)
        assert [t for t, _ in got] == ["/robot/joint_states"]
    finally:
        lg.close()


# ------------------------------------------------------------------------------------------ schemas agree with data


def _file_schemas(path: Path) -> dict[str, dict]:
    """Each topic's JSON schema as the file itself declares it (the channel's schema record)."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in summary.channels.values()}


def test_every_message_validates_against_its_channels_schema_nan_included(log: SessionLog):
    jsonschema = pytest.importorskip("jsonschema")
    nan, inf = float("nan"), float("inf")
    log.log_joint_state(_js(1))
    log.log_joint_state(JointStateMsg(sim_time_s=nan, names=["a", "b"], position=[nan, -inf], velocity=[inf, 1.0],
                                      torque_command=np.array([np.nan, 2.0]), base_x=nan, base_yaw=inf))
    log.log_objects({"coke": [0.5, 0.1, 0.8, 1.0, 0.0, 0.0, 0.0], "nan_can": [nan, 0, 0, 1, 0, 0, 0],
                     "inf_quat": [0, 0, 0, inf, 0, 0, 0]}, nan, base_pose=[0.0, 0.0, 0.79, nan, 0, 0, 0],
                    info={"coke": {"kind": "coke"}})
    log.log_objects(None, 1.0)  # type: ignore[arg-type]  # not poses at all
    log.log_image(PNG_1x1, 1, 1, nan)
    log.log_image(np.zeros((2, 2, 3), np.uint8), 2, 2, 0.5)  # type: ignore[arg-type]  # not encoded: refused
    log.log_call(_call(1, arguments={"x": nan, "v": [inf, 1.0]}, result={"score": np.float64(-inf)},
                       sim_time_s=SimSpanS(start=nan, end=inf)))
    log.log_gate(GateMsg(call_id=1, tool="grasp", decision="refuse", certainty=nan, epsilon=inf, latency_ms=nan,
                         probabilities={"success": nan, "fail": 1.0}, affect=[nan, 0.5],
                         trace=[SlabTrace(slab=1, certainty=[nan, 0.2], consensus_certainty=inf, epsilon=nan)]))
    log.close()
    schemas = _file_schemas(log.path)
    msgs = _messages(log.path)
    assert set(msgs) == set(S.TOPIC_MODELS)
    for topic, items in msgs.items():
        schema = schemas[topic]
        validator = jsonschema.validators.validator_for(schema)(schema)
        for m in items:
            errors = [e.message for e in validator.iter_errors(m)]
            assert not errors, (topic, m, errors)
    # the NaNs are there, as null, where the schema says null means "not a finite number"
    js = msgs["/robot/joint_states"][1]
    assert js["position"] == [None, None] and js["base_x"] is None and js["sim_time_s"] is None
    null_branch = schemas["/robot/joint_states"]["properties"]["position"]["items"]["anyOf"][1]
    assert null_branch["type"] == "null" and "not a finite number" in null_branch["description"]
    assert msgs["/ctm/gate"][0]["certainty"] is None and msgs["/ctm/gate"][0]["probabilities"]["success"] is None
    info = msgs["/scene/objects_info"][0]
    assert info["non_finite_frames"] == ["nan_can", "inf_quat", S.ROBOT_BASE_FRAME]
    assert [t["child_frame_id"] for t in msgs["/scene/objects"][0]["transforms"]] == ["coke"]
    assert msgs["/scene/objects"][1]["transforms"] == [] and msgs["/scene/objects_info"][1]["log_error"]
    # the Foxglove schemas keep plain numbers: nothing non-finite was written into them
    vec = schemas["/scene/objects"]["properties"]["transforms"]["items"]["properties"]["translation"]
    assert vec["properties"]["x"]["type"] == "number"
    assert log.errors == 2  # the None poses and the raw pixel array


# ----------------------------------------------------------------------------------------------------- images


def test_images_are_logged_exactly_as_given(log: SessionLog):
    import base64
    import io

    from PIL import Image

    rgb = np.random.default_rng(1).integers(0, 255, (24, 32, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    png = buf.getvalue()
    log.log_image(png, 32, 24, 1.5)
    log.log_image(rgb, 32, 24, 1.6)  # type: ignore[arg-type]  # raw pixels are never logged
    log.close()
    msgs = _messages(log.path)
    img, refused = msgs["/camera/head/rgb"]
    assert base64.b64decode(img["data"]) == png and img["format"] == "png"
    info, refused_info = msgs["/camera/head/info"]
    assert (info["size_bytes"], info["width"], info["height"], info["log_error"]) == (len(png), 32, 24, None)
    assert refused["data"] == "" and refused_info["size_bytes"] == 0
    assert "not an encoded image" in refused_info["log_error"] and log.errors == 1


# ------------------------------------------------------------------------------------------- off the control step


def _random_js(i: int, rng: np.random.Generator, *, moving: bool = True, t: float | None = None,
               position: np.ndarray | None = None) -> JointStateMsg:
    n = len(NAMES)
    return JointStateMsg(sim_time_s=0.01 * i if t is None else t, names=NAMES,
                         position=rng.random(n) if position is None else position,
                         velocity=rng.random(n) + 0.1 if moving else np.zeros(n), torque_command=rng.random(n),
                         torque_filtered=rng.random(n), pwm=rng.random(n))


def test_log_calls_never_wait_for_a_stalled_disk(tmp_path: Path):
    """The file is a pipe nobody reads: the writer thread blocks in write(), the log calls do not."""
    import os

    from mcap.writer import CompressionType

    fifo = tmp_path / "stalled.mcap"
    os.mkfifo(fifo)
    rfd = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    lg = SessionLog(fifo, open(fifo, "wb"), chunk_size=16 * 1024, compression=CompressionType.ZSTD,
                    flush_interval_s=0.05, flush_every=8, queue_max_mb=0.1, block_timeout_s=0.2)
    lg._begin({"seed": "1"}, time.time_ns())
    rng = np.random.default_rng(0)
    msgs = [_random_js(i, rng) for i in range(3000)]
    slowest = 0.0
    t_all = time.perf_counter()
    for m in msgs:
        t0 = time.perf_counter()
        lg.log_joint_state(m)
        slowest = max(slowest, time.perf_counter() - t0)
    t_all = time.perf_counter() - t_all
    assert lg.dropped > 0, "the pipe holds 64 KiB: the queue must have filled"
    assert slowest < 0.25 and t_all < 5.0, (slowest, t_all)  # generous: 2 loaded cores; typically ~20 us
    t0 = time.perf_counter()
    lg.log_call(_call(1))  # a call waits for room at most block_timeout_s
    assert time.perf_counter() - t0 < 1.5

    os.set_blocking(rfd, True)
    chunks: list[bytes] = []

    def drain() -> None:
        while data := os.read(rfd, 1 << 16):
            chunks.append(data)

    reader = threading.Thread(target=drain)
    reader.start()
    lg.close()
    reader.join(timeout=20)
    os.close(rfd)
    assert not reader.is_alive()
    out = tmp_path / "drained.mcap"
    out.write_bytes(b"".join(chunks))
    got = _messages(out)
    counts = lg.counts()
    written = len(got["/robot/joint_states"])
    assert written == counts["/robot/joint_states"] and written + lg.dropped == 3001 - counts["/mcp/calls"]
    sent = {round(m.sim_time_s, 6): list(m.position) for m in msgs}
    # intact (periodic samples are written to 1e-6: PERIODIC_DECIMALS)
    assert all(max((abs(a - b) for a, b in zip(m["position"], sent[round(m["sim_time_s"], 6)], strict=True)),
                   default=0.0) <= 5e-7 for m in got["/robot/joint_states"])


def test_close_writes_everything_queued(tmp_path: Path):
    lg = SessionLog.open(tmp_path, {})
    rng = np.random.default_rng(2)
    n = 2000
    for i in range(n):
        lg.log_joint_state(_random_js(i, rng))
        if i % 100 == 0:
            lg.log_call(_call(i // 100 + 1))
    lg.close()  # no sync before: close drains the queue
    assert lg.dropped == 0 and lg.errors == 0
    with open(lg.path, "rb") as f:
        reader = make_reader(f)
        js = [(m.sequence, json.loads(m.data)["sim_time_s"])
              for _, _, m in reader.iter_messages(topics=["/robot/joint_states"], log_time_order=False)]
    assert [s for s, _ in js] == list(range(1, n + 1))
    assert [t for _, t in js] == pytest.approx([0.01 * i for i in range(n)])
    assert len(_messages(lg.path)["/mcp/calls"]) == 20


def test_periodic_joint_states_are_rounded_and_forced_ones_exact(tmp_path: Path):
    from ctm_mcp.server.log_writer import PERIODIC_DECIMALS

    lg = SessionLog.open(tmp_path, {})
    rng = np.random.default_rng(5)
    periodic, forced = _random_js(1, rng), _random_js(2, rng)
    lg.log_joint_state(periodic)
    lg.log_joint_state(forced, force=True)
    lg.close()
    got = _messages(lg.path)["/robot/joint_states"]
    assert len(got) == 2
    for field in ("position", "velocity", "torque_command"):
        sent, logged = getattr(periodic, field), got[0][field]
        assert logged == [round(v, PERIODIC_DECIMALS) for v in sent] and logged != sent
        assert got[1][field] == getattr(forced, field)       # bit for bit: what --rerun compares against
    # the rounding is what makes periodic telemetry small: about a quarter of the bytes
    assert len(json.dumps(got[0])) < 0.6 * len(json.dumps(got[1]))


def test_log_time_is_monotonic_across_a_wall_clock_jump(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    lg = SessionLog.open(tmp_path, {})
    try:
        for i in range(5):
            lg.log_joint_state(_js(i))
        real = time.time_ns
        monkeypatch.setattr(time, "time_ns", lambda: real() - 3600 * 10**9)  # the system clock steps back 1 h
        for i in range(5, 10):
            lg.log_joint_state(_js(i))
            time.sleep(0.002)
        monkeypatch.undo()
    finally:
        lg.close()
    with open(lg.path, "rb") as f:
        reader = make_reader(f)
        start = int({m.name: m.metadata for m in reader.iter_metadata()}["session"]["start_wall_time_ns"])
        items = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(log_time_order=False)]
    times = [t for t, _ in items]
    assert len(times) == 10 and times == sorted(times) and times[-1] - times[0] >= 4 * 2_000_000
    assert all(start <= t < start + 60 * 10**9 for t in times)  # nothing an hour back
    for t, m in items:  # the timestamp field is the same instant
        assert m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == t
    assert abs(lg.log_time_ns() - time.time_ns()) < 10**9


# -------------------------------------------------------------------------------------------------------- size


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_rotation_into_parts(tmp_path: Path, writer: str):
    from ctm_mcp.server.mcap_log import read_raw_parts, session_parts

    cap_mb = 0.2
    lg = open_session_log(tmp_path, {"seed": "5"}, max_file_mb=cap_mb, chunk_size=64 * 1024, writer=writer)
    rng = np.random.default_rng(3)
    n = 600
    for i in range(n):
        lg.log_joint_state(_random_js(i, rng))
        if i % 50 == 0:
            lg.log_call(_call(i // 50 + 1))
    lg.close()
    parts = lg.paths
    assert len(parts) >= 3 and parts == session_parts(parts[-1]) == session_parts(parts[0])
    assert parts[0].name.endswith(f"-{__import__('os').getpid()}.mcap")
    assert [p.name for p in parts[1:]] == [f"{parts[0].stem}-part{k}.mcap" for k in range(2, len(parts) + 1)]
    cap = cap_mb * 1024 * 1024
    seqs, total = [], 0
    for k, p in enumerate(parts, 1):
        assert p.stat().st_size <= cap * 1.05, (p.name, p.stat().st_size)
        with open(p, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            seqs += [m.sequence for _, _, m in reader.iter_messages(topics=["/robot/joint_states"])]
        assert summary is not None and p.read_bytes().endswith(b"\x89MCAP0\r\n")  # every part finalised
        session = meta["session"]
        assert session["seed"] == "5" and session["part"] == str(k)  # the session metadata, repeated
        assert session.get("previous_part") == (parts[k - 2].name if k > 1 else None)
        assert meta["session_end"].get("next_part") == (parts[k].name if k < len(parts) else None)
        total += summary.statistics.message_count
    assert seqs == list(range(1, n + 1))  # sequence numbers go on across parts
    assert total == n + 12 == sum(lg.counts().values())
    raw = read_raw_parts(parts[1])
    assert raw.finalised and len(raw.messages) == total and raw.paths == parts
    assert [ch.topic for ch, _ in raw.messages].count("/mcp/calls") == 12
    assert read_session(parts[-1]).finalised  # each part is a session log of its own


def test_total_cap_stops_telemetry_but_not_calls_or_forced_samples(tmp_path: Path):
    from ctm_mcp.server.mcap_log import read_raw_parts

    lg = SessionLog.open(tmp_path, {}, max_file_mb=0.15, max_total_mb=0.4, chunk_size=32 * 1024)
    rng = np.random.default_rng(4)
    n, forced = 1500, []
    for i in range(n):
        if i % 50 == 49:
            lg.log_joint_state(_random_js(i, rng), force=True)
            forced.append(round(0.01 * i, 9))
        else:
            lg.log_joint_state(_random_js(i, rng))
        if i % 30 == 0:
            lg.log_objects({"coke": rng.random(7)}, 0.01 * i)
            lg.log_call(_call(i // 30 + 1))
    lg.close()
    assert lg.telemetry_stopped and lg.suppressed > 0 and lg.dropped == 0
    raw = read_raw_parts(lg.path)
    topics = [ch.topic for ch, _ in raw.messages]
    assert topics.count("/mcp/calls") == n // 30  # every call
    logged = {round(json.loads(m.data)["sim_time_s"], 9) for ch, m in raw.messages if ch.topic == "/robot/joint_states"}
    assert set(forced) <= logged and len(logged) < n - len(forced)  # every forced sample, not every other one
    for end in (json.loads(m.metadata["counts"]) for m in raw.metadata if m.name == "session_end"):
        assert end["/scene/objects"] == end["/scene/objects_info"]  # a snapshot's two messages share a part
    assert len(lg.paths) >= 3
    stops = [m for m in raw.metadata if m.name == "telemetry_stopped"]
    assert len(stops) == 1 and stops[0].metadata["reason"] == "max_total_mb"
    # past the cap only calls and forced samples: a few KB each
    size = sum(p.stat().st_size for p in lg.paths)
    assert 0.4 * 1024 * 1024 <= size <= 0.4 * 1024 * 1024 + 200 * 1024, size
    assert all(json.loads(m.metadata["telemetry_stopped"]) for m in raw.metadata
               if m.name == "session_end" and "telemetry_stopped" in m.metadata)


def test_idle_decimation_keeps_motion_forced_samples_and_the_last_still_state(tmp_path: Path):
    lg = SessionLog.open(tmp_path, {}, idle_hz=5)
    rng = np.random.default_rng(5)
    pose = [0.5, 0.1, 0.8, 1.0, 0.0, 0.0, 0.0]
    sent: list[tuple[float, str]] = []

    rest = rng.random(len(NAMES))

    def step(i: int, moving: bool, *, force: bool = False, can_moves: bool = False, creep: float = 0.0) -> None:
        t = round(0.01 * i, 6)
        q = None if moving else rest + creep * i
        lg.log_joint_state(_random_js(i, rng, moving=moving, t=t, position=q), force=force)
        sent.append((t, "moving" if moving else "still"))
        if i % 5 == 0:  # objects at 20 Hz
            can = [0.5 + (0.001 * i if can_moves else 0.0), *pose[1:]]
            lg.log_objects({"coke": pose, "can": can}, t, force=force)

    for i in range(0, 100):  # 1 s moving: everything kept
        step(i, True)
    for i in range(100, 196):  # ~1 s still: 5 Hz, and the last one before the call that ends it
        step(i, False)
    lg.log_call(_call(1))
    for i in range(196, 300):  # still, but the can slides: its snapshots are all kept
        step(i, False, can_moves=True)
    step(300, False, force=True)  # the end-of-job sample
    for i in range(301, 320):
        step(i, True)
    for i in range(320, 340):  # velocities under 1e-2 but creeping 5e-5 a sample: every other one is kept
        step(i, False, creep=5e-5)
    lg.close()
    msgs = _messages(lg.path)
    js = [round(m["sim_time_s"], 6) for m in msgs["/robot/joint_states"]]
    moving = [t for t, kind in sent if kind == "moving"]
    assert set(moving) <= set(js) and 3.0 in js and 1.95 in js  # motion, the forced one, the last before the call
    still_1 = [t for t in js if 1.0 <= t < 1.96]
    assert 4 <= len(still_1) <= 7, still_1  # ~5 Hz instead of 100 Hz
    assert all(b - a >= 0.2 - 1e-6 for a, b in zip(still_1, still_1[1:-1]))
    creeping = [t for t in js if t >= 3.2]
    assert len(creeping) >= 9, creeping  # a drift past 5e-5 is logged, with the sample before it
    # replay's own motion test sees no long gap: every skipped stretch lies between two still, unchanged samples
    from ctm_mcp.server.replay import joint_state_rate

    rate = joint_state_rate(msgs["/robot/joint_states"])
    assert rate.min_hz is not None and rate.min_hz >= 99.0, rate.describe()
    obj_t = [round(m["sim_time_s"], 6) for m in msgs["/scene/objects_info"]]
    snapshots = len(range_t(0.0, 3.4, 0.05))
    assert lg.decimated == (len(sent) - len(js)) + 2 * (snapshots - len(obj_t)) > 200 and lg.dropped == 0
    assert set(range_t(0.0, 1.0, 0.05)) <= set(obj_t)  # the robot moves: every snapshot
    assert len([t for t in obj_t if 1.0 <= t < 1.96]) <= 7  # still, nothing moves: ~5 Hz
    assert set(range_t(2.0, 3.0, 0.05)) <= set(obj_t)  # still robot, but the can moves: every snapshot
    assert 3.0 in obj_t
    assert json.loads({m.name: m.metadata for m in make_reader(open(lg.path, "rb")).iter_metadata()}
                      ["session_end"]["decimated"]) == lg.decimated


def range_t(a: float, b: float, step: float) -> list[float]:
    out, k = [], 0
    while round(a + k * step, 6) < b:
        out.append(round(a + k * step, 6))
        k += 1
    return out


def test_log_size_flags_reach_the_config():
    from ctm_mcp.server.cli import build_parser
    from ctm_mcp.server.config import ServerConfig, load_config

    defaults = ServerConfig()
    assert (defaults.log_max_mb, defaults.log_total_mb, defaults.log_idle_hz) == (256.0, 4096.0, 5.0)
    args = build_parser().parse_args(["--log-max-mb", "64", "--log-total-mb", "0", "--log-idle-hz", "2"])
    overrides = {k: v for k, v in vars(args).items() if k != "config" and v is not None}
    config = load_config(None, overrides, env={})
    assert (config.log_max_mb, config.log_total_mb, config.log_idle_hz) == (64.0, 0.0, 2.0)
