"""The session log's fast paths write what the general ones would (issue 11: the log's share of the motion wall
time): a joint state given as the robot's sample, object snapshots read without pydantic models, the link frames
built on the writer thread from a template, and the queue that does not wake its writer per item."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.log import JointStateMsg
from ctm_mcp.server.log_encoding import (
    PERIODIC_DECIMALS,
    JointSample,
    ObjectSnapshot,
    encode,
    rounded_joint_state,
)
from ctm_mcp.server.log_joint_states import _round_exact
from ctm_mcp.server.mcap_log import SessionLog

NAMES = [f"joint_{i}" for i in range(12)]
FIELDS = ("position", "velocity", "torque_command", "torque_filtered", "pwm")


def _sample(rng: np.random.Generator, t: float, *, scale: float = 1.0, still: bool = False) -> dict:
    n = len(NAMES)
    vel = rng.normal(size=n) * (1e-4 if still else 1.0)
    return {"sim_time_s": t, "names": list(NAMES), "position": (rng.normal(size=n) * scale).tolist(),
            "velocity": vel.tolist(), "torque_command": (rng.normal(size=n) * 30).tolist(),
            "torque_filtered": (rng.normal(size=n) * 30).tolist(), "pwm": rng.uniform(-1, 1, size=n).tolist(),
            "base_x": float(rng.normal()), "base_y": float(rng.normal()), "base_yaw": float(rng.normal())}


def _messages(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def test_exact_rounding_is_pythons_round_even_at_halves_and_large_values():
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=20000) * s for s in (1e-4, 1.0, 100.0, 3e3, 1e5, 1e9)]
    parts.append((np.arange(2000) + 0.5) / 1e6)  # halves of the last decimal, as close as doubles get
    parts.append(np.round(rng.normal(size=2000), 6) + 0.5e-6)
    parts.append(np.array([0.0, -0.0, -1e-9, 1e-300, 2147.4836475, -2147.4836485, 1e300]))
    a = np.concatenate(parts)
    got = _round_exact(a)
    want = np.array([round(float(v), PERIODIC_DECIMALS) for v in a])
    assert np.array_equal(got, want)
    odd = _round_exact(np.array([np.nan, np.inf, -np.inf]))
    assert math.isnan(odd[0]) and odd[1] == math.inf and odd[2] == -math.inf


@pytest.mark.parametrize("rows", ["lists", "arrays", "arrays, names cached"])
@pytest.mark.parametrize("rounded", [True, False])
def test_a_joint_sample_encodes_as_its_joint_state_message(rounded: bool, rows: str):
    """The robot's sample as float lists or as float64 arrays (``log_joint_rows``' general way), through the
    first-sample path or the cached-names one: the same message."""
    rng = np.random.default_rng(1)
    sample = _sample(rng, 1.25)
    sample["velocity"][3] = float("nan")
    sample["pwm"][0] = float("inf")
    sample["base_yaw"] = float("nan")
    given = sample if rows == "lists" else {
        k: np.array(v, dtype=np.float64) if k in ("position", "velocity", "torque_command", "torque_filtered",
                                                 "pwm") else v for k, v in sample.items()}
    fast = JointSample.of(given, [sample["names"]] if rows.endswith("cached") else [])
    assert fast is not None
    JointSample.prepare([fast], 1e-2)
    msg = JointStateMsg(**sample)
    want = encode(rounded_joint_state(msg) if rounded else msg, 1_765_000_000_123_456_789, print)
    got = fast.encode(1_765_000_000_123_456_789, rounded)
    assert json.loads(got) == json.loads(want)
    assert list(json.loads(got)) == list(json.loads(want))  # the same keys in the same order
    if not rounded:
        assert json.loads(got)["position"] == sample["position"]  # bit for bit


def test_what_does_not_fit_the_fast_path_is_left_to_the_writer():
    rng = np.random.default_rng(2)
    base = _sample(rng, 0.5)
    assert JointSample.of(base, []) is not None
    # a None reads as NaN: null in the JSON, as JointStateMsg writes it
    with_none = {**base, "position": [None, *base["position"][1:]]}
    assert json.loads(JointSample.of(with_none, []).encode(5, True))["position"][0] is None
    text = {**base, "position": ["abc", *base["position"][1:]]}
    ragged = {**base, "velocity": base["velocity"][:-1]}
    extra = {**base, "gripper": 1.0}
    numpy_rows = {**base, "position": np.array(base["position"])}
    int_time = {**base, "sim_time_s": 1}
    for s in (text, ragged, extra, numpy_rows, int_time, {"names": NAMES}, [1, 2]):
        assert JointSample.of(s, []) is None, s


def test_joint_rows_log_what_the_sample_logs_and_what_does_not_fit_goes_the_general_way(tmp_path: Path):
    """``log_joint_rows`` (the robot's ``joint_state_rows()``, the dispatcher's way): the same messages as the
    sample mapping; a name list the log has not validated, a wrong shape, an int time or an odd base go the general
    way (validated on the writer: names made strings as ``JointStateMsg`` makes them), and rows that are not rows
    are an error record, not a crash."""
    rng = np.random.default_rng(4)
    samples = [_sample(rng, 0.01 * i) for i in range(6)]
    names = list(NAMES)

    def rows(s: dict) -> tuple:
        return (s["sim_time_s"], names, np.array([s[k] for k in FIELDS]), (s["base_x"], s["base_y"], s["base_yaw"]))

    cache = [names]
    assert JointSample.of_rows(*rows(samples[0]), cache) is not None
    assert JointSample.of_rows(*rows(samples[0]), [list(NAMES)]) is None      # an equal list, not the validated one
    t, n, v, b = rows(samples[0])
    for odd in ((t, n, v[:4], b), (t, n, v.astype(np.float32), b), (1, n, v, b), (t, n, v, (1, 2.0, 3.0)),
                (t, n, v, [b[0], b[1], b[2]])):
        assert JointSample.of_rows(*odd, cache) is None
    a = SessionLog.open(tmp_path / "a", {}, register_atexit=False)
    r = SessionLog.open(tmp_path / "r", {}, register_atexit=False)
    for i, s in enumerate(samples):
        a.log_joint_state(dict(s), force=i == 5)
        r.log_joint_rows(*rows(s), force=i == 5)
    again = list(NAMES)                                                       # a new robot: an equal new list
    r.log_joint_rows(*rows(samples[5])[:1], again, *rows(samples[5])[2:])
    assert r._producer_names[0] is again                                      # taken as the validated one
    r.log_joint_rows(0.07, ["a", 3], np.zeros((5, 2)), (0.0, 0.0, 0.0))       # validated: the names as strings
    r.log_joint_rows(0.08, names, "not rows", (0.0, 0.0, 0.0))
    a.close()
    r.close()
    got, want = _messages(r.path)[S.TOPIC_JOINT_STATES], _messages(a.path)[S.TOPIC_JOINT_STATES]
    strip = lambda m: {k: v for k, v in m.items() if k != "timestamp"}  # noqa: E731
    assert [strip(m) for m in got[:6]] == [strip(m) for m in want]
    assert got[6]["sim_time_s"] == samples[5]["sim_time_s"] and got[6]["names"] == NAMES
    assert got[7]["names"] == ["a", "3"] and got[7]["position"] == [0.0, 0.0]
    assert len(got) == 9 and r.errors == 1 and r.dropped == 0


def test_joint_states_logged_as_samples_read_back_as_messages(tmp_path: Path):
    """Periodic samples rounded to 1e-6 exactly as round(), forced ones bit for bit, the ones that do not fit
    through JointStateMsg, still ones decimated as before (idle_hz)."""
    rng = np.random.default_rng(3)
    lg = SessionLog.open(tmp_path, {}, idle_hz=5.0, register_atexit=False)
    sent = []
    for i in range(40):
        s = _sample(rng, 0.01 * i)
        sent.append(s)
        lg.log_joint_state(s, force=(i == 39))
    odd = {**_sample(rng, 0.40), "position": ["not a number"] * len(NAMES)}  # through JointStateMsg: null
    lg.log_joint_state(odd)
    still = _sample(rng, 0.41, still=True)
    for i in range(30):  # still and not moving: one kept per 1/idle_hz of sim time, the last held one released
        lg.log_joint_state({**still, "sim_time_s": 0.41 + 0.01 * i})
    lg.close()
    assert lg.errors == 0 and lg.dropped == 0
    got = _messages(lg.path)[S.TOPIC_JOINT_STATES]
    by_t = {round(m["sim_time_s"], 9): m for m in got}
    for i, s in enumerate(sent):
        m = by_t[round(s["sim_time_s"], 9)]
        for k in FIELDS:
            want = s[k] if i == 39 else [round(v, PERIODIC_DECIMALS) for v in s[k]]
            assert m[k] == want, (i, k)
        assert m["names"] == NAMES
    assert by_t[0.4]["position"] == [None] * len(NAMES)
    still_t = [m["sim_time_s"] for m in got if m["sim_time_s"] > 0.405]
    assert 2 <= len(still_t) < 10 and lg.decimated > 0


def test_an_object_snapshot_read_fast_encodes_as_the_models_do():
    nan = float("nan")

    class Obj:  # the scene state's ObjectState: attributes, not a mapping
        def __init__(self, kind, location, held_by):
            self.kind, self.location, self.held_by = kind, location, held_by

    cases = [
        ({"coke": [1.0, 2.0, 0.8, 0.9, 0.0, 0.1, 0.2], "can": [0.5, 0.5, 0.5]}, 1.5,
         [0.1, 0.2, 0.79, 1.0, 0.0, 0.0, 0.0], {"coke": Obj("coke", "table", None), "can": {"kind": "can"}}, "pelvis"),
        ({"coke": [1.0, nan, 0.8, 1.0, 0.0, 0.0, 0.0]}, nan, None, None, "pelvis"),
        ({"a": [1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0]}, None, [math.inf] + [0.0] * 6, {"a": {"held_by": "left"}}, "base"),
    ]
    for args in cases:
        fast, slow = ObjectSnapshot.of(args), ObjectSnapshot.from_models(args, 1_765_000_000_000_000_007, print)
        assert fast is not None
        assert fast.encode(1_765_000_000_000_000_007, print) == slow.encode(1_765_000_000_000_000_007, print)
        assert (fast.frames, fast.objects, fast.non_finite) == (slow.frames, slow.objects, slow.non_finite)
    # not the common shape: the general way
    assert ObjectSnapshot.of(({"a": [1, 2, 3]}, 1.0, None, None, "pelvis")) is None
    assert ObjectSnapshot.of(({"pelvis": [1.0, 2.0, 3.0]}, 1.0, [0.0] * 7, None, "pelvis")) is None


def test_link_frames_from_the_template_are_the_dicts_json():
    from ctm_mcp.server.foxglove_scene import LinkTemplate, LinkTransforms

    rng = np.random.default_rng(4)
    frames = tuple((f"p{i}", f"c{i}") for i in range(6))
    t, q = np.round(rng.normal(size=(6, 3)), 5) + 0.0, np.round(rng.normal(size=(6, 4)), 5) + 0.0
    tmpl = LinkTemplate(frames)
    fast = LinkTransforms(frames, t, q, 1_765_000_000_000_000_123, tmpl)
    plain = LinkTransforms(frames, t, q, 1_765_000_000_000_000_123)
    assert fast.encode_json() == plain.encode_json()
    assert json.loads(fast.encode_json()) == fast.as_dict()
    t2 = t.copy()
    t2[2, 1] = np.nan  # a non-finite transform is left out, as before
    assert len(json.loads(LinkTransforms(frames, t2, q, 5, tmpl).encode_json())["transforms"]) == 5
    assert json.loads(LinkTemplate(()).encode(np.zeros((0, 7)), 5)) == {"transforms": []}


def test_link_frames_relative_to_their_parents(tmp_path: Path):
    """The vectorised relative poses equal the parent^-1 * child composition, body by body."""
    from ctm_mcp.robot import KitchenRobot
    from ctm_mcp.server.foxglove_scene import LinkFrames

    robot = KitchenRobot("coke on table", seed=0)
    data = robot.sim.data
    frames = LinkFrames(robot.sim.model)
    t, q = frames.relative(data)
    for k, (b, p) in enumerate(zip(frames.ids, frames.parents)):
        rp = data.xmat[p].reshape(3, 3)
        want_t = rp.T @ (data.xpos[b] - data.xpos[p])
        assert np.allclose(t[k], want_t, atol=1.1e-5)
        rel = rp.T @ data.xmat[b].reshape(3, 3)
        x, y, z, w = q[k]
        r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        assert w >= 0 and np.allclose(r, rel, atol=1e-4)
    assert len(t) == len(frames.frames)


def test_a_log_call_does_not_wake_the_writer_but_sync_does(tmp_path: Path):
    lg = SessionLog.open(tmp_path, {}, flush_interval_s=5.0, register_atexit=False)  # a 1 s writer tick
    try:
        deadline = time.monotonic() + 2.0
        while not lg._writer_waiting and time.monotonic() < deadline:
            time.sleep(0.01)
        rng = np.random.default_rng(5)
        for i in range(50):
            lg.log_joint_state(_sample(rng, 0.01 * i))
        assert lg._writer_waiting and lg._processed < lg._enqueued  # queued, the writer still asleep
        t0 = time.monotonic()
        assert lg.sync(2.0)
        assert time.monotonic() - t0 < 0.5  # woken, not left to its tick
        assert lg.counts()[S.TOPIC_JOINT_STATES] == 50
    finally:
        lg.close()


def test_the_fast_message_path_writes_what_mcaps_add_message_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Messages, statistics, chunk and message indexes of a log that rotates, with and without the fast path (which
    turns itself off, leaving mcap's add_message, if a future mcap writes other bytes)."""
    import ctm_mcp.server.log_parts as parts

    def write(out: Path, fast: bool) -> list:
        if not fast:
            monkeypatch.setattr(parts, "_fast_add", lambda writer: None)
        rng = np.random.default_rng(6)
        lg = SessionLog.open(out, {}, idle_hz=5.0, max_file_mb=0.05, register_atexit=False)
        assert (lg._add is not None) == (fast and parts._fast_add_is_exact())
        for i in range(300):
            lg.log_joint_state(_sample(rng, 0.01 * i))
            if i % 20 == 0:
                lg.log_objects({"coke": [1.0, 0.01 * i, 0.8, 1.0, 0.0, 0.0, 0.0]}, 0.01 * i)
        lg.close()
        monkeypatch.undo()
        got = []
        for p in lg.paths:
            with open(p, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                st = summary.statistics
                got.append((st.message_count, st.message_start_time, st.message_end_time,
                            dict(st.channel_message_counts), st.chunk_count,
                            [(c.message_start_time, c.message_end_time, sorted(c.message_index_offsets))
                             for c in summary.chunk_indexes],
                            [(c.topic, m.sequence, m.data) for _, c, m in reader.iter_messages(log_time_order=True)]))
        return got

    def untimed(v):  # log times differ between the two runs: compare everything else
        if isinstance(v, dict):
            return {k: untimed(x) for k, x in v.items() if k != "timestamp"}
        return [untimed(x) for x in v] if isinstance(v, list) else v

    def strip(parts_: list) -> list:
        return [(n, counts, chunks, [(t, s, untimed(json.loads(d))) for t, s, d in msgs])
                for n, _, _, counts, chunks, _, msgs in parts_]

    fast, slow = write(tmp_path / "fast", True), write(tmp_path / "slow", False)
    assert len(fast) > 1  # it rotated
    assert strip(fast) == strip(slow)
