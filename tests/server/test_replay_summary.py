"""ctm-mcp-replay on a small synthetic session: the summary, the plot, truncated files, the --rerun hook."""

from __future__ import annotations

import math
import re
import shutil
import time
from pathlib import Path

import pytest

from ctm_mcp.schemas.log import CallRecord, GateMsg, JointStateMsg, SessionMetadata, SimSpanS, WallSpanNs
from ctm_mcp.server import replay
from ctm_mcp.server.mcap_log import SessionLog

NAMES = ["left_hip_pitch_joint", "right_hip_pitch_joint", "waist_yaw_joint", "left_shoulder_pitch_joint"]
PNG_1x1 = bytes.fromhex(
    "89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489"
    "0000000d49444154789c6360f8cfc0f01f0005000201e5273de20000000049454e44ae426082"
)


def _state(t: float) -> JointStateMsg:
    moving = 0.5 <= t <= 1.5
    q0 = 0.3 * math.sin(2 * math.pi * (t - 0.5)) if moving else 0.0
    v0 = 0.6 * math.pi * math.cos(2 * math.pi * (t - 0.5)) if moving else 0.0
    q3 = 0.2 * (t - 0.5) if moving else (0.0 if t < 0.5 else 0.2)
    return JointStateMsg(sim_time_s=t, names=NAMES, position=[q0, -q0, 0.0, q3], velocity=[v0, -v0, 0.0, 0.2 * moving],
                         torque_command=[1.0, -1.0, 0.0, 0.1], torque_filtered=[0.9, -0.9, 0.0, 0.1],
                         pwm=[0.05, -0.05, 0.0, 0.01], base_x=0.0, base_y=0.0, base_yaw=0.0)


def _span(t0: float, t1: float) -> tuple[WallSpanNs, SimSpanS]:
    now = time.time_ns()
    return WallSpanNs(start=now, end=now + 1_000_000), SimSpanS(start=t0, end=t1)


def make_session(log_dir: Path, *, close: bool = True) -> SessionLog:
    log = SessionLog.open(log_dir, SessionMetadata(seed=42, scene="kitchen-1", gate_mode="gate",
                                                   model_hashes={"ctm.pt": "deadbeef"}).to_mcap())
    calls = {
        0.5: ("move_to", {"target": "counter"}, None, (0.5, 1.5)),
        1.6: ("grasp", {"object": "coke", "hand": "right"}, "object not reachable from here", (1.6, 1.7)),
        1.8: ("look", {}, None, (1.8, 1.8)),
    }
    call_id = 0
    for i in range(100):  # 2 s of sim at 50 Hz
        t = round(i * 0.02, 6)
        log.log_joint_state(_state(t))
        if i % 5 == 0:
            log.log_objects({"coke": [0.6, 0.1, 0.9, 1, 0, 0, 0]}, t, info={"coke": {"kind": "coke"}})
        if t in calls:
            tool, args, err, (t0, t1) = calls[t]
            call_id += 1
            wall, sim = _span(t0, t1)
            decision = "refuse" if err else "execute"
            log.log_gate(GateMsg(call_id=call_id, tool=tool, arguments=args, decision=decision, certainty=0.8,
                                 predicted="failure" if err else "success", outcome="failure" if err else "success"))
            if tool == "look":
                log.log_image(PNG_1x1, 1, 1, t)
            log.log_call(CallRecord(call_id=call_id, tool=tool, arguments=args, is_error=err is not None, error=err,
                                    result=None if err else {"ok": True}, wall_time_ns=wall, sim_time_s=sim))
    if close:
        log.close()
    else:
        log.flush()
    return log


@pytest.fixture
def session(tmp_path: Path) -> Path:
    return make_session(tmp_path).path


def test_read_session(session: Path):
    rec = replay.read_session(session)
    assert rec.finalised and rec.error is None
    assert rec.session["seed"] == "42" and rec.session["gate_mode"] == "gate"
    assert rec.counts()["/robot/joint_states"] == 100 and rec.counts()["/scene/objects"] == 20
    assert [c["tool"] for c in rec.calls] == ["move_to", "grasp", "look"]
    assert rec.gate_by_call()[2]["decision"] == "refuse"
    assert rec.sim_span_s == (0.0, pytest.approx(1.98))
    rate = replay.joint_state_rate(rec.joint_states)
    assert rate.median_hz == pytest.approx(50.0) and rate.min_hz == pytest.approx(50.0)


def test_summary_prints_counts_and_call_table(session: Path, capsys):
    assert replay.main([str(session)]) == 0
    out = capsys.readouterr().out
    assert "state: finalised" in out
    assert re.search(r"/robot/joint_states\s+100\s+ctm_mcp\.JointState", out)
    assert re.search(r"/scene/objects\s+20\s+foxglove\.FrameTransforms", out)
    assert re.search(r"/camera/head/rgb\s+1\s+foxglove\.CompressedImage", out)
    assert re.search(r"/mcp/calls\s+3\b", out)
    assert "seed: 42" in out and "model_hashes" in out
    assert re.search(r"joint-state rate during motion: 50\.0 Hz median", out)
    assert re.search(r"object-pose rate during motion: 10\.0 Hz median", out)
    assert re.search(r"^\s+1\s+move_to\s+\{\"target\":\"counter\"\}\s+ok\s+execute \(0\.80\)\s+1\.00s$", out, re.M)
    assert re.search(r"^\s+2\s+grasp\s+.*error: object not reachable from here\s+refuse \(0\.80\)\s+0\.10s$", out,
                     re.M)
    assert "tool calls: 3" in out and "agreed with the outcome 3/3" in out


def test_plot_writes_png(session: Path, tmp_path: Path, capsys):
    out_png = tmp_path / "plots" / "joints.png"
    assert replay.main([str(session), "--plot", str(out_png), "--quiet"]) == 0
    data = out_png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert f"plot: {out_png}" in capsys.readouterr().out


def test_truncated_file_summary(tmp_path: Path, capsys):
    log = make_session(tmp_path / "logs", close=False)  # flushed but never finalised: what a kill leaves
    killed = tmp_path / "killed.mcap"
    shutil.copyfile(log.path, killed)
    log.close()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(killed.read_bytes()[:-37])  # and one torn mid-record
    for path in (killed, torn):
        assert replay.main([str(path)]) == 0
        out = capsys.readouterr().out
        assert "NOT FINALISED" in out and "tool calls:" in out and "seed: 42" in out
    rec = replay.read_session(killed)
    assert not rec.finalised and len(rec.calls) == 3 and len(rec.joint_states) == 100


def test_rerun_of_an_unbuildable_scene_and_help(session: Path, capsys):
    # the synthetic session's scene ("kitchen-1") is no scene spec: the re-run says so (tests/server/test_rerun.py
    # re-runs real sessions)
    with pytest.raises(replay.RerunError, match="kitchen-1"):
        replay.rerun(session)
    assert replay.main([str(session), "--rerun", "--quiet"]) == 3
    assert "--rerun" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        replay.main(["--help"])
    assert info.value.code == 0
    helptext = capsys.readouterr().out
    assert "usage: ctm-mcp-replay" in helptext and "--plot OUT.png" in helptext and "--rerun" in helptext


def test_not_an_mcap_file(tmp_path: Path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello, not mcap")
    assert replay.main([str(bad)]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert replay.main([str(tmp_path / "missing.mcap")]) == 2
