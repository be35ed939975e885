"""The robot in Foxglove's 3D panel: the 3D scene in the session log (read back from the real MCAP file with the
``mcap`` reader) and live over the Foxglove WebSocket protocol (a real ``websockets`` client on the real server's
``--foxglove-port``), while the SDK's MCP client drives the robot.

One server serves the module: it starts with ``--foxglove-port 0``, a WebSocket client records everything from
the start, the MCP client runs ``move_to table`` and then ``reset_scene`` to another kitchen, a second WebSocket
client connects while the robot is still, and the server stops; the tests read what each saw.
"""

from __future__ import annotations

import base64
import json
import re
import socket
import struct
import subprocess
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from ctm_mcp.robot.assets import find_g1_files
from ctm_mcp.schemas import log as S
from ctm_mcp.server import foxglove_scene as FS
from server_harness import SERVER, http_remote, server_env, start_http_server

websockets_sync = pytest.importorskip("websockets.sync.client")

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove.websocket.v1 under the name foxglove-sdk speaks
SECOND_SCENE = "coke on far counter, apple on close counter, water bottle on table, robot at user"


def _urdf() -> tuple[dict[str, str], set[str]]:
    """child link -> parent link of every URDF joint, and the links that have a visual."""
    root = ET.parse(find_g1_files().urdf).getroot()
    parents = {j.find("child").get("link"): j.find("parent").get("link") for j in root.findall("joint")}
    visual = {link.get("name") for link in root.findall("link") if link.find("visual") is not None}
    return parents, visual


# ---------------------------------------------------------------------------------------------- a WebSocket client


@dataclass
class Recording:
    server_info: dict[str, Any] | None = None
    subprotocol: str | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)  # channel id -> advertised channel
    messages: list[tuple[str, int, bytes, float]] = field(default_factory=list)  # topic, log time, data, received

    def topic(self, name: str) -> list[tuple[int, bytes, float]]:
        return [(t, d, r) for topic, t, d, r in self.messages if topic == name]


class FoxgloveClient:
    """Connects with the Foxglove WebSocket protocol, subscribes to every advertised channel, records every
    message (op 1: subscription id u32, log time u64, payload), until :meth:`close`."""

    def __init__(self, url: str) -> None:
        self.rec = Recording()
        self._url = url
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._error: BaseException | None = None
        self._sub_topic: dict[int, str] = {}
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._connected.wait(30), self._error

    def _run(self) -> None:
        try:
            with websockets_sync.connect(self._url, subprotocols=[SUBPROTOCOL], open_timeout=20, max_size=None,
                                         proxy=None) as ws:
                self.rec.subprotocol = ws.subprotocol
                self._connected.set()
                self._receive(ws)
        except BaseException as exc:  # surfaces in the test that waits on it
            self._error = exc
            self._connected.set()

    def _receive(self, ws: Any) -> None:
        next_sub = 1
        while not self._stop.is_set():
            try:
                frame = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    self.rec.server_info = msg
                elif msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        self.rec.channels[ch["id"]] = ch
                        self._sub_topic[next_sub] = ch["topic"]
                        subs.append({"id": next_sub, "channelId": ch["id"]})
                        next_sub += 1
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame[:1] == b"\x01":
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                self.rec.messages.append((self._sub_topic.get(sub, "?"), log_time, bytes(frame[13:]), time.time()))

    def wait_for(self, topic: str, n: int = 1, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.rec.topic(topic)) < n and time.monotonic() < deadline:
            time.sleep(0.05)

    def close(self) -> Recording:
        self._stop.set()
        self._thread.join(timeout=10)
        assert self._error is None, self._error
        return self.rec


# ------------------------------------------------------------------------------------------------------ the session


@dataclass
class Session:
    live: Recording
    late: Recording
    mcap: Path
    objects_before: list[str]
    objects_after: list[str]
    move_span_s: tuple[float, float]  # wall time of the move_to call
    stderr: str


@pytest.fixture(scope="module")
def session(module_dir: Path) -> Session:
    server = start_http_server(module_dir / "live", "--foxglove-port", "0")
    try:
        m = re.search(r"Foxglove WebSocket (ws://\S+)", server.stderr())
        assert m, server.stderr()
        url = m.group(1)
        first = FoxgloveClient(url)
        with http_remote(server.url, stderr=server.stderr) as remote:
            before = remote.call("query_scene").structured_content
            t0 = time.time()
            r = remote.call("move_to", {"target": "table"})
            t1 = time.time()
            assert not r.is_error, r.content
            r = remote.call("reset_scene", {"scene": SECOND_SCENE})
            assert not r.is_error, r.content
            after = remote.call("query_scene").structured_content
            first.wait_for(S.TOPIC_SCENE_ENTITIES, 2)
            late = FoxgloveClient(url)  # the robot is still: only what the bridge kept comes
            for topic in (S.TOPIC_SCENE_ENTITIES, S.TOPIC_ROBOT_MESHES, S.TOPIC_LINKS, S.TOPIC_OBJECTS):
                late.wait_for(topic)
            mcap_path = remote.log_path
        live, late_rec = first.close(), late.close()
    finally:
        server.stop()
    return Session(live, late_rec, mcap_path, [o["name"] for o in before["objects"]],
                   [o["name"] for o in after["objects"]], (t0, t1), server.stderr())


def _read(path: Path) -> tuple[dict[str, Any], list[tuple[str, int, dict[str, Any]]]]:
    """The channels' schemas (topic -> (name, schema)) and every message, decoded, in log-time order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {c.topic: (summary.schemas[c.schema_id].name, json.loads(summary.schemas[c.schema_id].data))
                   for c in summary.channels.values()}
        msgs = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages(log_time_order=True)]
    return schemas, msgs


@pytest.fixture(scope="module")
def log(session: Session) -> tuple[dict[str, Any], list[tuple[str, int, dict[str, Any]]]]:
    return _read(session.mcap)


def _of(msgs: list, topic: str) -> list[dict[str, Any]]:
    return [m for t, _, m in msgs if t == topic]


# ---------------------------------------------------------------------------------------------------- in the log


def test_the_log_has_the_3d_scenes_channels_and_every_message_validates(log):
    jsonschema = pytest.importorskip("jsonschema")
    schemas, msgs = log
    assert schemas[S.TOPIC_SCENE_ENTITIES][0] == "foxglove.SceneUpdate"
    assert schemas[S.TOPIC_ROBOT_MESHES][0] == "foxglove.SceneUpdate"
    assert schemas[S.TOPIC_LINKS][0] == "foxglove.FrameTransforms"
    for topic in S.SCENE_TOPIC_MODELS:
        validator = jsonschema.validators.validator_for(schemas[topic][1])(schemas[topic][1])
        for m in _of(msgs, topic):
            assert not list(validator.iter_errors(m)), topic


def test_the_kitchen_and_every_object_are_scene_entities(log, session: Session):
    _, msgs = log
    updates = _of(msgs, S.TOPIC_SCENE_ENTITIES)
    assert len(updates) == 2  # the start, the reset
    for update, objects in zip(updates, (session.objects_before, session.objects_after)):
        assert update["deletions"][0]["type"] == 1  # ALL: the previous scene goes
        ents = {e["id"]: e for e in update["entities"]}
        for part in ("room", "table", "close_counter", "far_counter", "trash_can", "user"):
            e = ents[f"kitchen/{part}"]
            assert e["frame_id"] == "world" and e["cubes"], part
        assert len(ents["kitchen/table"]["cubes"]) == 5  # the top and four legs
        assert {i for i in ents if i.startswith("object/")} == {f"object/{n}" for n in objects}
        for name in objects:
            e = ents[f"object/{name}"]
            assert e["frame_id"] == name and e["frame_locked"] is True
            assert len(e["cubes"]) + len(e["spheres"]) + len(e["cylinders"]) == 1
    coke = {e["id"]: e for e in updates[0]["entities"]}["object/coke"]["cylinders"][0]
    assert (coke["size"]["x"], coke["size"]["y"], coke["size"]["z"]) == pytest.approx((0.066, 0.066, 0.122))
    apple = {e["id"]: e for e in updates[1]["entities"]}["object/apple"]["spheres"][0]
    assert apple["size"]["x"] == pytest.approx(0.074)
    # every object frame of /scene/objects has its entity
    frames = {t["child_frame_id"] for m in _of(msgs, S.TOPIC_OBJECTS) for t in m["transforms"]}
    assert frames == set(session.objects_before) | set(session.objects_after) | {S.ROBOT_BASE_FRAME}


def test_the_robots_meshes_are_embedded_once_each_in_its_links_frame(log):
    _, msgs = log
    (update,) = _of(msgs, S.TOPIC_ROBOT_MESHES)  # once per session, not per scene
    _, visual = _urdf()
    ents = {e["id"]: e for e in update["entities"]}
    assert set(ents) == {f"robot/{link}" for link in visual}
    for link in visual:
        e = ents[f"robot/{link}"]
        assert e["frame_id"] == link and e["frame_locked"] is True
        (model,) = e["models"]
        assert model["media_type"] == FS.MEDIA_TYPE_GLB and model["url"] == ""
        glb = base64.b64decode(model["data"], validate=True)
        assert glb[:4] == b"glTF" and struct.unpack_from("<I", glb, 8)[0] == len(glb)
    assert len({e["models"][0]["data"] for e in ents.values()}) == len(ents)  # each mesh its own


def test_a_frame_for_every_robot_link_in_its_urdf_parent(log):
    _, msgs = log
    parents, _ = _urdf()
    links = _of(msgs, S.TOPIC_LINKS)
    assert len(links) > 50
    for m in links:
        got = {t["child_frame_id"]: t["parent_frame_id"] for t in m["transforms"]}
        assert got == {**parents, S.HEAD_CAMERA_FRAME: "d435_link"}


def _mat(q: dict[str, float]) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _se3(t: dict[str, Any]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = _mat(t["rotation"])
    out[:3, 3] = [t["translation"][k] for k in "xyz"]
    return out


def _check_against_pinocchio(msgs: list) -> np.ndarray:
    import pinocchio as pin

    from ctm_mcp.robot.model import build_pinocchio

    js = _of(msgs, S.TOPIC_JOINT_STATES)[-1]
    pelvis = next(t for t in _of(msgs, S.TOPIC_OBJECTS)[-1]["transforms"] if t["child_frame_id"] == "pelvis")
    rel = {t["child_frame_id"]: t for t in _of(msgs, S.TOPIC_LINKS)[-1]["transforms"]}
    world = {"pelvis": _se3(pelvis)}

    def pose(link: str) -> np.ndarray:
        if link not in world:
            t = rel[link]
            world[link] = pose(t["parent_frame_id"]) @ _se3(t)
        return world[link]

    model = build_pinocchio()
    data = model.createData()
    q = np.array(js["position"], dtype=float)
    assert q.shape == (model.nq,)
    pin.framesForwardKinematics(model, data, q)
    parents, _ = _urdf()
    for link in ["pelvis", *parents]:
        oMf = data.oMf[model.getFrameId(link)]
        got = pose(link)
        assert np.abs(got[:3, 3] - oMf.translation).max() < 2e-4, link
        assert np.abs(got[:3, :3] - oMf.rotation).max() < 2e-4, link
    return pose("pelvis")


def test_the_link_frames_are_where_pinocchio_puts_the_urdf_links(log):
    """At the end of the move_to and at the end of the reset (each job's forced joint state, object snapshot and
    link frames are of one instant), composing world -> pelvis (/scene/objects) with the links' parent -> child
    transforms puts every link where Pinocchio's forward kinematics of the same URDF at the logged joint positions
    does."""
    _, msgs = log
    move_logged = next(t for topic, t, m in msgs if topic == S.TOPIC_CALLS and m["tool"] == "move_to")
    at_table = _check_against_pinocchio([x for x in msgs if x[1] < move_logged])
    at_user = _check_against_pinocchio(msgs)
    assert at_table[0, 3] > 0.5 and at_user[0, 3] < 0.0  # by the table (x 1.45), then by the user (x -1.35)


def test_link_frames_move_with_the_motion_and_rest_when_still(log, session: Session):
    _, msgs = log
    pelvis_x = [t["translation"]["x"] for m in _of(msgs, S.TOPIC_OBJECTS) for t in m["transforms"]
                if t["child_frame_id"] == "pelvis"]
    assert max(pelvis_x) - min(pelvis_x) > 0.5
    # the link messages follow the object snapshots (20 Hz of sim time while moving)
    assert len(_of(msgs, S.TOPIC_LINKS)) >= 0.9 * len(_of(msgs, S.TOPIC_OBJECTS))


# ------------------------------------------------------------------------------------------------------------- live


def test_a_websocket_client_gets_the_advertised_channels(session: Session):
    rec = session.live
    assert rec.subprotocol == SUBPROTOCOL
    assert rec.server_info is not None and rec.server_info["name"] == "ctm-mcp"
    advertised = {c["topic"]: c for c in rec.channels.values()}
    assert set(advertised) == set(S.TOPIC_MODELS) | set(S.SCENE_TOPIC_MODELS)
    for topic, c in advertised.items():
        model = {**S.TOPIC_MODELS, **S.SCENE_TOPIC_MODELS}[topic]
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
        assert c["schemaName"] == S.schema_name(model) and json.loads(c["schema"]) == S.json_schema(model)


def test_a_subscribed_client_gets_messages_during_the_motion(session: Session, log):
    rec = session.live
    t0, t1 = session.move_span_s
    for topic in (S.TOPIC_JOINT_STATES, S.TOPIC_OBJECTS, S.TOPIC_LINKS):
        during = [r for _, _, r in rec.topic(topic) if t0 <= r <= t1]
        assert len(during) >= 20, (topic, len(during))  # while the robot drives, not all at the end
    # the same bytes as the file, the same log times
    _, msgs = log
    for topic in (S.TOPIC_LINKS, S.TOPIC_SCENE_ENTITIES, S.TOPIC_ROBOT_MESHES, S.TOPIC_CALLS):
        live = [(t, json.loads(d)) for t, d, _ in rec.topic(topic)]
        in_file = [(t, m) for tp, t, m in msgs if tp == topic]
        assert live and live == in_file[:len(live)], topic
    assert len(rec.topic(S.TOPIC_SCENE_ENTITIES)) == 2 and len(rec.topic(S.TOPIC_ROBOT_MESHES)) == 1


def test_a_client_that_connects_later_gets_the_latest_scene(session: Session):
    rec = session.late
    (update,) = [json.loads(d) for _, d, _ in rec.topic(S.TOPIC_SCENE_ENTITIES)]
    assert {e["id"] for e in update["entities"] if e["id"].startswith("object/")} == \
        {f"object/{n}" for n in session.objects_after}  # the scene after the reset
    assert len(rec.topic(S.TOPIC_ROBOT_MESHES)) == 1 and rec.topic(S.TOPIC_LINKS)
    assert session.objects_after != session.objects_before


# ------------------------------------------------------------------------------------------------- start-up, meshes


def test_a_foxglove_port_in_use_is_one_line_and_exit_1(tmp_path: Path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        p = subprocess.run([*SERVER, "--sim", "--foxglove-port", str(port), "--log-dir", str(tmp_path / "runs")],
                           capture_output=True, text=True, timeout=120, env=server_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 1 and p.stdout == "" and "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ctm-mcp-server: error: "), p.stderr
    assert f"127.0.0.1:{port}" in lines[0] and "in use" in lines[0]
    assert not (tmp_path / "runs").exists()  # it fails before anything is built or logged


def _parse_glb(glb: bytes) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    magic, version, length = struct.unpack_from("<4sII", glb, 0)
    assert (magic, version, length) == (b"glTF", 2, len(glb))
    jlen, jtype = struct.unpack_from("<I4s", glb, 12)
    assert jtype == b"JSON" and jlen % 4 == 0
    doc = json.loads(glb[20:20 + jlen])
    blen, btype = struct.unpack_from("<I4s", glb, 20 + jlen)
    assert btype == b"BIN\0" and blen % 4 == 0 and 28 + jlen + blen == len(glb)
    binary = glb[28 + jlen:]
    assert doc["buffers"][0]["byteLength"] == blen
    pos_acc, idx_acc = (doc["accessors"][i] for i in (0, 1))
    views = doc["bufferViews"]
    pv, iv = views[pos_acc["bufferView"]], views[idx_acc["bufferView"]]
    pos = np.frombuffer(binary, "<f4", pos_acc["count"] * 3, pv["byteOffset"]).reshape(-1, 3)
    idx = np.frombuffer(binary, {5123: "<u2", 5125: "<u4"}[idx_acc["componentType"]], idx_acc["count"],
                        iv["byteOffset"])
    assert pos_acc["min"] == pos.min(axis=0).tolist() and pos_acc["max"] == pos.max(axis=0).tolist()
    assert idx.max() < len(pos) and idx_acc["count"] % 3 == 0
    return doc, pos, idx.reshape(-1, 3)


def test_each_mesh_is_a_valid_glb_that_a_z_up_viewer_draws_where_the_stl_is():
    files = find_g1_files()
    meshes = FS.robot_meshes()
    _, visual = _urdf()
    assert {m.link for m in meshes} == visual
    assert sum(len(m.glb) for m in meshes) < 1.5e6  # 23 MB of STL, thinned
    rot_x_90 = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # the viewer's y-up -> z-up turn
    for m in meshes:
        doc, pos, faces = _parse_glb(m.glb)
        assert doc["nodes"][0]["rotation"] == FS.GLTF_Z_UP_ROTATION
        assert doc["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"] == list(m.rgba)
        x, y, z, w = doc["nodes"][0]["rotation"]
        node = _mat({"x": x, "y": y, "z": z, "w": w})
        shown = pos @ node.T @ rot_x_90.T  # what the 3D panel draws, in the link's frame
        stl = FS.read_stl(files.mesh_dir / m.source)
        lo, hi = stl.min(axis=0), stl.max(axis=0)
        assert np.all(shown >= lo - 1e-6) and np.all(shown <= hi + 1e-6), m.link
        assert np.abs(shown.min(axis=0) - lo).max() < FS.MESH_CELL_MAX_M, m.link  # it still fills the box
        assert np.abs(shown.max(axis=0) - hi).max() < FS.MESH_CELL_MAX_M, m.link
        assert len(faces) == m.triangles > 0


# ------------------------------------------------------------------------------------------------------------ layout


def _panels(node: Any) -> list[dict[str, Any]]:
    if node.get("type") == "panel":
        return [node]
    return [p for item in node.get("items", []) for p in _panels(item["content"])]


def test_the_shipped_layout_shows_topics_and_fields_the_log_has(log):
    """docs/foxglove_layout.json (built with foxglove-sdk's foxglove.layouts): a 3D panel with the scene and the
    robot, the head camera, joint positions, the gate's certainty per call; every topic, field and joint index it
    names is one the session log has."""
    layout = json.loads((Path(__file__).resolve().parents[2] / "docs" / "foxglove_layout.json").read_text())
    assert layout["version"] == 1
    panels = {p["panelType"]: [] for p in _panels(layout["content"])}
    for p in _panels(layout["content"]):
        panels[p["panelType"]].append(p["config"])
    assert set(panels) == {"ThreeDee", "Image", "Plot"}
    schemas, msgs = log
    (three_d,) = panels["ThreeDee"]
    assert set(three_d["topics"]) == {S.TOPIC_SCENE_ENTITIES, S.TOPIC_ROBOT_MESHES}
    assert three_d["fixedFrame"] == S.WORLD_FRAME and three_d["followTf"] == S.ROBOT_BASE_FRAME
    (image,) = panels["Image"]
    assert schemas[image["imageMode"]["imageTopic"]][0] == "foxglove.CompressedImage"
    names = _of(msgs, S.TOPIC_JOINT_STATES)[0]["names"]
    plotted = []
    for plot in panels["Plot"]:
        for series in plot["paths"]:
            topic, path = series["value"].split(".", 1)
            plotted.append(topic)
            props = schemas[topic][1]["properties"]
            m = re.fullmatch(r"position\[(\d+)\]", path)
            if m:
                assert names[int(m.group(1))].startswith(series["label"].split()[0]), series
            else:
                assert path.split(".")[0] in props, series
    assert S.TOPIC_JOINT_STATES in plotted and S.TOPIC_GATE in plotted
