"""The robot and the kitchen for Foxglove's 3D panel: ``foxglove.SceneUpdate`` messages (the robot's meshes once,
the kitchen and its objects per scene) and the robot's link frames at the scene rate, logged on the 3D scene's
topics (:data:`ctm_mcp.schemas.log.SCENE_TOPIC_MODELS`).

* ``/scene/entities`` (once per scene: at start and after each ``reset_scene``, detected as a new
  ``Simulation``): every entity on the topic deleted, then

  - ``kitchen/<part>`` in ``world``: the room and each location's furniture, one entity per location, every box
    geom a cube (the walls drawn translucent, so the panel's camera sees in from outside the room);
  - ``object/<name>`` in the object's frame (the child frames of ``/scene/objects``), ``frame_locked``: the
    object's MuJoCo geom as its primitive (cylinder, sphere, box; a capsule as a cylinder and two spheres).

* ``/robot/meshes`` (once per session, at start: the robot does not change with the scene, and a player that
  seeks shows the last message of each topic, so it is there after every reset): ``robot/<link>`` in the link's
  frame, ``frame_locked``: the link's visual mesh from the URDF of the ``example-robot-data`` package, embedded as
  a glTF binary model (``model/gltf-binary``; glTF rather than STL because Foxglove turns STL meshes by its
  "mesh up axis" setting, y-up by default, while glTF says which way is up) in its material's colour. The STL
  meshes (500,000 triangles, 23 MB) are thinned by vertex clustering to a cell of 1/40 of each mesh's size,
  between 2 and 8 mm (90,000 triangles, 1.1 MB in all), once per process.

* ``/robot/links`` (with every object snapshot, 20 Hz of sim time while anything moves): a
  ``foxglove.FrameTransforms`` with the pose of every URDF link in its parent link (``pelvis`` itself, the
  root, is on ``/scene/objects`` as world -> pelvis) and ``head_camera``, the optical frame of the head camera
  (x right, y down, z forward) that ``/camera/head/rgb`` names, in ``d435_link``. The link frames are MuJoCo's body
  frames (``xpos`` / ``xquat``), which are the URDF link frames the meshes are expressed in (the G1 is compiled
  from that URDF with every link kept as a body; Pinocchio agrees, see ``tests/robot/test_model_agreement.py``
  and ``tests/server/test_foxglove.py``). Numbers are rounded to 1e-5 (10 micrometres, 1e-5 of a quaternion
  component: far below what the panel draws, and a still joint then writes the same text, which compresses to
  nothing). While no link moves, one message a second of sim time is kept; the last skipped one is written
  before the next change.

Everything here runs on the robot thread inside the dispatcher's scene snapshot and never raises: a failure is
logged once and the motion carries on. The meshes cost their thinning once per process (under a second). For the
link frames the robot thread only copies the bodies' poses (three small arrays, :class:`LinkSample`); the log's
writer thread turns them into the transforms, decides what to keep (:class:`LinkStream`) and writes the JSON from
a per-scene template (:class:`LinkTemplate`).
"""

from __future__ import annotations

import json
import logging
import math
import struct
import weakref
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pydantic_core

from ctm_mcp.robot.mesh_detail import cluster_vertices
from ctm_mcp.schemas import log as S

_log = logging.getLogger(__name__)

#: Vertex clustering cell of a robot mesh: this fraction of its bounding-box diagonal, within the bounds below (m).
MESH_CELL_FRACTION = 1.0 / 40.0
MESH_CELL_MIN_M = 0.002
MESH_CELL_MAX_M = 0.008
#: While no link moves, a /robot/links message is kept once per this much sim time (s).
LINK_KEEPALIVE_S = 1.0
#: Decimals of the link transforms (10 micrometres, 1e-5 of a quaternion component).
LINK_DECIMALS = 5
WALL_ALPHA = 0.25
MEDIA_TYPE_GLB = "model/gltf-binary"

# MuJoCo geom types (mjtGeom), without importing mujoco here.
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 2, 3, 4, 5, 6, 7


# ---------------------------------------------------------------------------------------------------------------------
# Meshes: STL -> thinned triangle mesh -> glTF binary
# ---------------------------------------------------------------------------------------------------------------------


def read_stl(path: Path) -> np.ndarray:
    """The triangles of an STL file (binary or ASCII) as a ``(3 n, 3)`` array of vertices, three per triangle."""
    raw = Path(path).read_bytes()
    if len(raw) >= 84:
        n = struct.unpack_from("<I", raw, 80)[0]
        if 84 + 50 * n == len(raw):
            rec = np.frombuffer(raw, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), n, 84)
            return rec["v"].reshape(-1, 3).astype(np.float64)
    words = raw.decode("ascii", errors="replace").split()
    verts = [[float(words[i + 1]), float(words[i + 2]), float(words[i + 3])]
             for i, w in enumerate(words) if w == "vertex"]
    return np.asarray(verts, dtype=np.float64).reshape(-1, 3)


def cluster_mesh(soup: np.ndarray, cell_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Thin a triangle soup (three vertices a triangle) by vertex clustering on a grid anchored at its lowest
    corner (:func:`ctm_mcp.robot.mesh_detail.cluster_vertices`). Returns ``(vertices (m, 3), faces (k, 3))``."""
    soup = np.asarray(soup, dtype=np.float64).reshape(-1, 3)
    if len(soup) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return cluster_vertices(soup, np.arange(len(soup)).reshape(-1, 3), cell_m, origin=soup.min(axis=0))


#: glTF is y-up; the node turns the z-up mesh by -90 degrees about x, which a z-up viewer (Foxglove's 3D panel
#: turns every glTF model by +90 degrees about x) undoes exactly.
GLTF_Z_UP_ROTATION = [-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]


def to_glb(vertices: np.ndarray, faces: np.ndarray, rgba: tuple[float, float, float, float], name: str = "mesh"
           ) -> bytes:
    """A glTF 2.0 binary (``.glb``) of one mesh: float32 positions, uint16 (or uint32) indices, one material of
    colour ``rgba`` (no normals: viewers shade it flat), under a node that makes its z axis the model's up."""
    pos = np.ascontiguousarray(vertices, dtype="<f4")
    index_type = "<u2" if len(pos) < 65535 else "<u4"
    idx = np.ascontiguousarray(faces, dtype=index_type).ravel()
    vb, ib = pos.tobytes(), idx.tobytes()
    ib += b"\0" * (-len(ib) % 4)
    doc = {
        "asset": {"version": "2.0", "generator": "ctm-mcp"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0, "rotation": GLTF_Z_UP_ROTATION}],
        "meshes": [{"name": name, "primitives": [{"attributes": {"POSITION": 0}, "indices": 1, "material": 0,
                                                  "mode": 4}]}],
        "materials": [{"name": name, "pbrMetallicRoughness": {
            "baseColorFactor": [float(c) for c in rgba], "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": int(len(pos)), "type": "VEC3",
             "min": [float(v) for v in pos.min(axis=0)] if len(pos) else [0.0] * 3,
             "max": [float(v) for v in pos.max(axis=0)] if len(pos) else [0.0] * 3},
            {"bufferView": 1, "componentType": 5123 if index_type == "<u2" else 5125, "count": int(idx.size),
             "type": "SCALAR"},
        ],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": len(vb), "target": 34962},
                        {"buffer": 0, "byteOffset": len(vb), "byteLength": int(idx.nbytes), "target": 34963}],
        "buffers": [{"byteLength": len(vb) + len(ib)}],
    }
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    binary = vb + ib
    total = 12 + 8 + len(js) + 8 + len(binary)
    return b"".join([struct.pack("<4sII", b"glTF", 2, total), struct.pack("<I4s", len(js), b"JSON"), js,
                     struct.pack("<I4s", len(binary), b"BIN\0"), binary])


@dataclass(frozen=True)
class LinkMesh:
    """One robot link's visual: its thinned mesh as a glTF binary, and the colour of its URDF material."""

    link: str
    glb: bytes
    rgba: tuple[float, float, float, float]
    triangles: int
    source: str  # the mesh file's name


def _rgba(text: str | None) -> tuple[float, float, float, float] | None:
    try:
        vals = [float(v) for v in (text or "").split()]
    except ValueError:
        return None
    return (vals[0], vals[1], vals[2], vals[3]) if len(vals) == 4 else None


@cache
def robot_meshes(urdf: Path | None = None, mesh_dir: Path | None = None) -> tuple[LinkMesh, ...]:
    """Every link's visual mesh of the G1's URDF (``example-robot-data``; :func:`ctm_mcp.robot.assets.
    find_g1_files` finds it), thinned and encoded once per process."""
    if urdf is None or mesh_dir is None:
        from ctm_mcp.robot.assets import find_g1_files

        files = find_g1_files()
        urdf, mesh_dir = files.urdf, files.mesh_dir
    root = ET.parse(urdf).getroot()
    materials = {m.get("name"): _rgba(m.find("color").get("rgba")) for m in root.findall("material")
                 if m.find("color") is not None}
    out = []
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            mesh = visual.find("geometry/mesh")
            if mesh is None:
                continue
            origin = visual.find("origin")
            if origin is not None and any(float(v) for v in (origin.get("xyz", "0 0 0") + " "
                                                               + origin.get("rpy", "0 0 0")).split()):
                _log.debug("%s: visual origin not at the link frame; drawn at the link frame", link.get("name"))
            mat = visual.find("material")
            rgba = None
            if mat is not None:
                col = mat.find("color")
                rgba = _rgba(col.get("rgba")) if col is not None else materials.get(mat.get("name"))
            name = mesh.get("filename", "").replace("\\", "/").rsplit("/", 1)[-1]
            soup = read_stl(Path(mesh_dir) / name)
            scale = [float(v) for v in (mesh.get("scale") or "1 1 1").split()]
            soup = soup * np.asarray(scale[:3] if len(scale) >= 3 else [scale[0]] * 3)
            diag = float(np.linalg.norm(np.ptp(soup, axis=0))) if len(soup) else 0.0
            cell = min(max(diag * MESH_CELL_FRACTION, MESH_CELL_MIN_M), MESH_CELL_MAX_M)
            verts, faces = cluster_mesh(soup, cell)
            color = rgba or (0.7, 0.7, 0.7, 1.0)
            out.append(LinkMesh(link.get("name"), to_glb(verts, faces, color, link.get("name")), color,
                                int(len(faces)), name))
            break  # one visual per link in this URDF
    return tuple(out)


# ---------------------------------------------------------------------------------------------------------------------
# Geoms -> primitives
# ---------------------------------------------------------------------------------------------------------------------


def _pose(pos: Any, quat_wxyz: Any) -> S.Pose:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return S.Pose(position=S.Vector3(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                  orientation=S.Quaternion(x=x, y=y, z=z, w=w))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (..., 4) quaternions in MuJoCo's w, x, y, z order."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _rotate(q_wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _quat_mul(_quat_mul(q_wxyz, np.array([0.0, *v])), q_wxyz * np.array([1.0, -1, -1, -1]))[1:]


def geom_primitives(model: Any, g: int, rgba: Any = None) -> dict[str, list[Any]]:
    """The Foxglove primitives of MuJoCo geom ``g``, posed in its body's frame: ``{"cubes": [...], ...}``."""
    kind = int(model.geom_type[g])
    size = [float(v) for v in model.geom_size[g]]
    pos, quat = np.asarray(model.geom_pos[g], float), np.asarray(model.geom_quat[g], float)
    r, gg, b, a = (float(v) for v in (rgba if rgba is not None else model.geom_rgba[g]))
    color = S.Color(r=r, g=gg, b=b, a=a)
    pose = _pose(pos, quat)
    out: dict[str, list[Any]] = {"cubes": [], "spheres": [], "cylinders": []}
    if kind == _BOX:
        out["cubes"].append(S.CubePrimitive(pose=pose, size=S.Vector3(x=2 * size[0], y=2 * size[1], z=2 * size[2]),
                                            color=color))
    elif kind == _PLANE:  # a thin slab just under z = 0 (an infinite plane: 20 m across)
        hx, hy = (size[0] or 10.0), (size[1] or 10.0)
        below = pos + _rotate(quat, np.array([0.0, 0.0, -0.001]))
        out["cubes"].append(S.CubePrimitive(pose=_pose(below, quat), size=S.Vector3(x=2 * hx, y=2 * hy, z=0.002),
                                            color=color))
    elif kind == _SPHERE:
        d = 2 * size[0]
        out["spheres"].append(S.SpherePrimitive(pose=pose, size=S.Vector3(x=d, y=d, z=d), color=color))
    elif kind == _ELLIPSOID:
        out["spheres"].append(S.SpherePrimitive(pose=pose, size=S.Vector3(x=2 * size[0], y=2 * size[1],
                                                                          z=2 * size[2]), color=color))
    elif kind in (_CYLINDER, _CAPSULE):
        d, h = 2 * size[0], 2 * size[1]
        out["cylinders"].append(S.CylinderPrimitive(pose=pose, size=S.Vector3(x=d, y=d, z=h), bottom_scale=1.0,
                                                    top_scale=1.0, color=color))
        if kind == _CAPSULE:
            for sign in (-1.0, 1.0):
                end = pos + _rotate(quat, np.array([0.0, 0.0, sign * size[1]]))
                out["spheres"].append(S.SpherePrimitive(pose=_pose(end, quat), size=S.Vector3(x=d, y=d, z=d),
                                                        color=color))
    return out


def _entity(stamp: S.Time, frame: str, eid: str, prims: list[dict[str, list[Any]]], *, locked: bool,
            metadata: dict[str, str] | None = None, models: list[S.ModelPrimitive] | None = None) -> S.SceneEntity:
    merged: dict[str, list[Any]] = {"cubes": [], "spheres": [], "cylinders": []}
    for p in prims:
        for k, v in p.items():
            merged[k] += v
    return S.SceneEntity(timestamp=stamp, frame_id=frame, id=eid, frame_locked=locked,
                         metadata=[S.KeyValuePair(key=k, value=v) for k, v in (metadata or {}).items()],
                         models=models or [], **merged)


def _geom_name(model: Any, g: int) -> str:
    return model.geom(g).name or f"geom_{g}"


def build_scene_update(sim: Any, stamp: S.Time) -> S.SceneUpdate:
    """The static scene of one ``Simulation`` (``/scene/entities``): delete every entity, then the kitchen and the
    objects."""
    model = sim.model
    entities: list[S.SceneEntity] = []
    # --- the kitchen: the static geoms, one entity per location (geom names are <location>/<part>)
    groups: dict[str, list[int]] = {}
    for g in range(model.ngeom):
        # Static geometry: the world body's geoms and those of bodies welded to it (each kitchen box has its own).
        if int(model.body_weldid[model.geom_bodyid[g]]) != 0 or int(model.geom_type[g]) == _MESH:
            continue
        name = _geom_name(model, g)
        part = name.split("/", 1)[0] if "/" in name else ("room" if name == "floor" or name.startswith("wall")
                                                            else name)
        groups.setdefault(part, []).append(g)
    for part, geoms in groups.items():
        prims = []
        for g in geoms:
            rgba = np.array(model.geom_rgba[g], float)
            if _geom_name(model, g).startswith("wall"):
                rgba[3] = min(rgba[3], WALL_ALPHA)
            prims.append(geom_primitives(model, g, rgba))
        entities.append(_entity(stamp, S.WORLD_FRAME, f"kitchen/{part}", prims, locked=False,
                                metadata={"location": part.replace("_", " "),
                                          "geoms": ", ".join(_geom_name(model, g) for g in geoms)}))
    # --- the objects, in their own frames (the child frames of /scene/objects)
    for name in getattr(sim, "object_names", ()):
        body = int(sim.object_body[name])
        start, count = int(model.body_geomadr[body]), int(model.body_geomnum[body])
        prims = [geom_primitives(model, g) for g in range(start, start + count)]
        kind = getattr(getattr(sim.scene.objects.get(name), "kind", None), "name", None) if hasattr(
            sim, "scene") else None
        entities.append(_entity(stamp, name, f"object/{name}", prims, locked=True,
                                metadata={"object": name, **({"kind": str(kind)} if kind else {})}))
    return S.SceneUpdate(deletions=[S.SceneEntityDeletion(timestamp=stamp, type=1, id="")], entities=entities)


def build_robot_update(stamp: S.Time, meshes: tuple[LinkMesh, ...] | None = None) -> S.SceneUpdate:
    """The robot (``/robot/meshes``): each link's mesh as an embedded glTF model in the link's frame."""
    entities: list[S.SceneEntity] = []
    one = S.Vector3(x=1.0, y=1.0, z=1.0)
    for m in robot_meshes() if meshes is None else meshes:
        r, g, b, a = m.rgba
        prim = S.ModelPrimitive(pose=S.Pose.identity(), scale=one, color=S.Color(r=r, g=g, b=b, a=a),
                                override_color=False, url="", media_type=MEDIA_TYPE_GLB, data=m.glb)
        entities.append(_entity(stamp, m.link, f"robot/{m.link}", [], locked=True, models=[prim],
                                metadata={"link": m.link, "mesh": m.source, "triangles": str(m.triangles)}))
    return S.SceneUpdate(deletions=[S.SceneEntityDeletion(timestamp=stamp, type=1, id="")], entities=entities)


# ---------------------------------------------------------------------------------------------------------------------
# Link frames
# ---------------------------------------------------------------------------------------------------------------------


def _hamilton_conj_xyzw() -> np.ndarray:
    """The quaternion product ``conj(a) * b`` as a bilinear form, ``(4, 16)``: ``((a @ H).reshape(4, 4) @ b)`` is
    the product in x, y, z, w order, ``a`` and ``b`` in MuJoCo's w, x, y, z."""
    eye = np.eye(4)
    h = np.stack([_quat_mul(eye[j] * np.array([1.0, -1.0, -1.0, -1.0]), eye) for j in range(4)])  # [j, k, i]
    return np.ascontiguousarray(h.transpose(0, 2, 1)[:, [1, 2, 3, 0], :]).reshape(4, 16)


_CONJ_MUL_XYZW = _hamilton_conj_xyzw()


class LinkFrames:
    """Which MuJoCo bodies are the robot's links (every body under the root body ``pelvis`` but the root itself),
    their parents, and the head camera's optical frame; :meth:`relative` reads their poses in their parents."""

    def __init__(self, model: Any, root: str = S.ROBOT_BASE_FRAME, camera: str = "head") -> None:
        root_id = model.body(root).id
        tree = int(model.body_rootid[root_id])
        self.ids = np.array([b for b in range(model.nbody) if int(model.body_rootid[b]) == tree and b != root_id],
                            dtype=int)
        self.parents = np.asarray(model.body_parentid[self.ids], dtype=int)
        self.children = [model.body(int(b)).name for b in self.ids]
        self.parent_names = [model.body(int(b)).name for b in self.parents]
        self.camera: tuple[str, np.ndarray, np.ndarray] | None = None
        try:
            cam = model.camera(camera)
            # MuJoCo's camera looks along its -z with +y up; the optical frame (x right, y down, z forward) is it
            # turned by 180 degrees about x.
            q = _quat_mul(np.asarray(model.cam_quat[cam.id], float), np.array([0.0, 1.0, 0.0, 0.0]))
            self.camera = (model.body(int(model.cam_bodyid[cam.id])).name, np.asarray(model.cam_pos[cam.id], float),
                           q)
        except (KeyError, ValueError):
            pass
        # what relative() writes the camera's row from: its pose in its body, x, y, z and the quaternion x, y, z, w
        # with w >= 0, normalised and rounded as the links' are
        self._camera_row: np.ndarray | None = None
        if self.camera is not None:
            cq = self.camera[2] / np.linalg.norm(self.camera[2])
            cq = -cq if cq[0] < 0 else cq
            self._camera_row = np.round(np.concatenate([self.camera[1], cq[[1, 2, 3, 0]]]), LINK_DECIMALS) + 0.0
        self.frames_tuple: tuple[tuple[str, str], ...] = tuple(self.frames)
        self.template = LinkTemplate(self.frames_tuple)

    def relative(self, data: Any) -> tuple[np.ndarray, np.ndarray]:
        """Translations ``(n, 3)`` and quaternions ``(n, 4)`` (x, y, z, w, w >= 0) of each link in its parent,
        rounded to :data:`LINK_DECIMALS`; the head camera's frame last when there is one. ``data``: MuJoCo's
        ``MjData``, or anything with its ``xpos``, ``xquat`` and ``xmat`` (a :class:`LinkSample`)."""
        out = self.relative_many(np.asarray(data.xpos, float), np.asarray(data.xquat, float),
                                 np.asarray(data.xmat, float))
        return out[:, :3], out[:, 3:]

    def relative_many(self, xpos: np.ndarray, xquat: np.ndarray, xmat: np.ndarray) -> np.ndarray:
        """:meth:`relative` of a stack of samples at once (the log's writer thread does a batch in one go: a dozen
        NumPy calls, 30 µs, whatever the batch): ``xpos`` ``(..., nbody, 3)``, ``xquat`` ``(..., nbody, 4)``,
        ``xmat`` ``(..., nbody, 9)``; returns ``(..., n, 7)``, each row x, y, z, qx, qy, qz, qw."""
        ids, par = self.ids, self.parents
        n = len(ids)
        lead = xpos.shape[:-2]
        out = np.empty((*lead, n + (self._camera_row is not None), 7))
        # the child's origin in the parent's frame: R_parent^T (p_child - p_parent)
        rot = xmat[..., par, :].reshape(*lead, n, 3, 3)
        np.matmul(np.swapaxes(rot, -1, -2), (xpos[..., ids, :] - xpos[..., par, :])[..., None],
                  out=out[..., :n, :3, None])
        # its rotation: conj(q_parent) * q_child, in x, y, z, w order
        np.matmul((xquat[..., par, :] @ _CONJ_MUL_XYZW).reshape(*lead, n, 4, 4), xquat[..., ids, :][..., None],
                  out=out[..., :n, 3:, None])
        q = out[..., :n, 3:]
        q /= np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]
        q[q[..., 3] < 0] *= -1.0
        if self._camera_row is not None:
            out[..., n, :] = self._camera_row
        out = np.round(out, LINK_DECIMALS, out=out)
        out += 0.0  # no -0.0
        return out

    @property
    def frames(self) -> list[tuple[str, str]]:
        """(parent, child) of every transform :meth:`relative` returns, in its order."""
        out = list(zip(self.parent_names, self.children))
        if self.camera is not None:
            out.append((self.camera[0], S.HEAD_CAMERA_FRAME))
        return out


class LinkTemplate:
    """The constant text of a ``/robot/links`` message for one list of frames: a message is its numbers (one
    ``pydantic_core.to_json`` of a flat list, split) and its timestamp spliced in, a tenth of the cost of building
    and serialising 53 transform dicts. The JSON is the one :meth:`LinkTransforms.as_dict` describes."""

    def __init__(self, frames: tuple[tuple[str, str], ...]) -> None:
        self.frames = frames
        keys = (b',"translation":{"x":', b',"y":', b',"z":', b'},"rotation":{"x":', b',"y":', b',"z":', b',"w":')
        parts: list[bytes] = []
        for i, (p, c) in enumerate(frames):
            parts.append((b'{"transforms":[' if i == 0 else b'}},') + b'{"timestamp":')
            parts.append(b',"parent_frame_id":' + pydantic_core.to_json(p) + b',"child_frame_id":'
                         + pydantic_core.to_json(c) + keys[0])
            parts.extend(keys[1:])
        # parts: per frame 8 fragments, each followed by a value (timestamp, then the 7 numbers)
        self._parts = parts
        self._tail = b"}}]}" if frames else b'{"transforms":[]}'

    def encode(self, values: np.ndarray, stamp_ns: int) -> bytes:
        """``values``: ``(n, 7)`` finite numbers (x, y, z, qx, qy, qz, qw of each frame)."""
        m = len(self.frames)
        if m == 0:
            return self._tail
        nums = pydantic_core.to_json(values.ravel().tolist())[1:-1].split(b",")
        vals = [b'{"sec":%d,"nsec":%d}' % divmod(stamp_ns, 1_000_000_000)] * (8 * m)
        for k in range(7):
            vals[k + 1::8] = nums[k::7]
        out = [b""] * (16 * m + 1)
        out[0::2] = self._parts + [self._tail]
        out[1::2] = vals
        return b"".join(out)


@dataclass(frozen=True)
class LinkTransforms:
    """A ``foxglove.FrameTransforms`` message that encodes itself (``encode_json``, which the log calls on its
    writer thread): the robot thread only copies the numbers (pydantic models of 53 transforms would take it a
    millisecond, and the log's generic encoder another one and a half on the writer thread)."""

    frames: tuple[tuple[str, str], ...]
    translations: np.ndarray  # (n, 3)
    rotations: np.ndarray  # (n, 4), x, y, z, w
    stamp_ns: int
    template: LinkTemplate | None = field(default=None, compare=False, repr=False)  # the frames' constant text

    def as_dict(self) -> dict[str, Any]:
        """The message as JSON values; a transform with a non-finite number is left out (as the log does for
        ``/scene/objects``: the schema's numbers cannot carry it)."""
        ts = {"sec": self.stamp_ns // 1_000_000_000, "nsec": self.stamp_ns % 1_000_000_000}
        finite = np.isfinite(self.translations).all(axis=1) & np.isfinite(self.rotations).all(axis=1)
        return {"transforms": [
            {"timestamp": ts, "parent_frame_id": p, "child_frame_id": c,
             "translation": {"x": a[0], "y": a[1], "z": a[2]}, "rotation": {"x": b[0], "y": b[1], "z": b[2], "w": b[3]}}
            for (p, c), a, b, ok in zip(self.frames, self.translations.tolist(), self.rotations.tolist(), finite)
            if ok]}

    def encode_json(self) -> bytes:
        template = self.template
        if template is not None and template.frames is self.frames:
            values = np.concatenate([self.translations, self.rotations], axis=1)
            if values.shape == (len(self.frames), 7) and np.isfinite(values).all():
                return template.encode(values, self.stamp_ns)
        # pydantic-core's serializer: the same JSON as json.dumps (shortest round-trip floats), ten times faster
        return pydantic_core.to_json(self.as_dict())

    def to_model(self) -> S.FrameTransforms:
        return S.FrameTransforms.model_validate(self.as_dict())


def link_transforms(frames: list[tuple[str, str]] | tuple[tuple[str, str], ...], t: np.ndarray, q: np.ndarray,
                    stamp_ns: int, template: LinkTemplate | None = None) -> LinkTransforms:
    """The transforms of (parent, child) frames with translations ``t`` and quaternions ``q`` (x, y, z, w);
    ``template``: the frames' :class:`LinkTemplate` (``frames`` must then be its ``frames``)."""
    if template is not None and template.frames is not frames:
        template = None
    return LinkTransforms(frames if type(frames) is tuple else tuple(frames), np.array(t, dtype=float),
                          np.array(q, dtype=float), int(stamp_ns), template)


# ---------------------------------------------------------------------------------------------------------------------
# The dispatcher's hook
# ---------------------------------------------------------------------------------------------------------------------


class LinkStream:
    """The ``/robot/links`` messages of one scene, decided on the log's writer thread: each :class:`LinkSample`
    the robot thread hands over is turned into its link frames there, and written, held or skipped (while no link
    moved, one message per ``keepalive_s`` of sim time is kept, and every forced one; the latest skipped one is
    written before the next change). Only the writer thread touches its state, in log order."""

    def __init__(self, frames: LinkFrames, keepalive_s: float) -> None:
        self.frames = frames
        self.keepalive_s = keepalive_s
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._last_t = -math.inf
        self._held: LinkTransforms | None = None

    def messages(self, sample: LinkSample, log_ns: int) -> list[bytes]:
        frames = self.frames
        rel = sample.rel if sample.rel is not None else frames.relative_many(sample.xpos, sample.xquat, sample.xmat)
        t, q = rel[:, :3], rel[:, 3:]
        msg = LinkTransforms(frames.frames_tuple, t, q, int(log_ns), frames.template)
        now = sample.sim_time_s
        last = self._last
        unchanged = last is not None and np.array_equal(t, last[0]) and np.array_equal(q, last[1])
        if unchanged and not sample.force and 0.0 <= now - self._last_t < self.keepalive_s:
            self._held = msg  # the latest skipped one: written before the next change
            return []
        out = []
        if self._held is not None and not unchanged:
            out.append(self._held.encode_json())
        self._held = None
        out.append(msg.encode_json())
        self._last, self._last_t = (t, q), now
        return out


class LinkSample:
    """What the robot thread copies for one ``/robot/links`` snapshot (three small arrays, a microsecond): the
    bodies' world poses, MuJoCo's ``xpos``, ``xquat``, ``xmat``. The log's writer thread asks it for its messages
    (:meth:`encode_messages`, zero, one or two of them: see :class:`LinkStream`), stamped with its log time.
    Not to be changed once logged."""

    __slots__ = ("stream", "xpos", "xquat", "xmat", "sim_time_s", "force", "rel")

    def __init__(self, stream: LinkStream, xpos: np.ndarray, xquat: np.ndarray, xmat: np.ndarray, sim_time_s: float,
                 force: bool) -> None:
        self.stream, self.xpos, self.xquat, self.xmat = stream, xpos, xquat, xmat
        self.sim_time_s, self.force = sim_time_s, force
        self.rel: np.ndarray | None = None  # the link frames, (n, 7), once worked out (prepare_batch)

    @staticmethod
    def prepare_batch(samples: list[LinkSample]) -> None:
        """Work out the link frames of a whole batch at once, per scene (the log's writer thread calls this
        before it asks each sample for its messages)."""
        groups: dict[int, list[LinkSample]] = {}
        for smp in samples:
            if smp.rel is None:
                groups.setdefault(id(smp.stream), []).append(smp)
        for group in groups.values():
            shapes = {(g.xpos.shape, g.xquat.shape, g.xmat.shape) for g in group}
            if len(shapes) != 1:
                continue  # one at a time, in messages()
            rel = group[0].stream.frames.relative_many(np.stack([g.xpos for g in group]),
                                                       np.stack([g.xquat for g in group]),
                                                       np.stack([g.xmat for g in group]))
            for g, r in zip(group, rel):
                g.rel = r

    def encode_messages(self, log_ns: int) -> list[bytes]:
        return self.stream.messages(self, log_ns)


class FoxgloveScene:
    """Logs the 3D scene from the dispatcher's scene snapshots (robot thread): :meth:`on_snapshot` sends the
    robot's meshes once, the static scene whenever the robot's ``Simulation`` is new (start, ``reset_scene``), and
    a copy of the bodies' poses each time, which the log's writer thread turns into link frames
    (:class:`LinkStream`)."""

    def __init__(self, keepalive_s: float = LINK_KEEPALIVE_S) -> None:
        self.keepalive_s = float(keepalive_s)
        self._sim: weakref.ref[Any] | None = None
        self._stream: LinkStream | None = None
        self._failed = False
        self._meshes_sent = False
        self._log_ref: weakref.ref[Any] | None = None  # the log last seen to have the 3D scene's topics
        self.scenes_sent = 0

    def on_snapshot(self, robot: Any, log: Any, force: bool = False) -> None:
        """Log what changed: the static scene of a new simulation, then the bodies' poses for the link frames.
        Never raises."""
        try:
            sim = getattr(robot, "sim", None)
            if sim is None or log is None:
                return
            if self._log_ref is None or self._log_ref() is not log:
                if S.TOPIC_LINKS not in getattr(log, "topics", ()):
                    return
                self._log_ref = weakref.ref(log)
            if not self._meshes_sent:
                self._meshes_sent = True
                update = build_robot_update(S.Time.from_ns(log.log_time_ns()))
                size = sum(len(m.data) for e in update.entities for m in e.models)
                log.log_message(S.TOPIC_ROBOT_MESHES, update, keep=True, cost=size * 4 // 3 + 65536)
            if self._sim is None or self._sim() is not sim:
                self._new_scene(sim, log)
            data = sim.data
            log.log_message(S.TOPIC_LINKS, LinkSample(self._stream, data.xpos.copy(), data.xquat.copy(),
                                                      data.xmat.copy(), float(data.time), bool(force)))
        except Exception:
            if not self._failed:
                self._failed = True
                _log.exception("the 3D scene for Foxglove could not be logged; the motion carries on")

    def _new_scene(self, sim: Any, log: Any) -> None:
        self._sim = weakref.ref(sim)
        self._stream = LinkStream(LinkFrames(sim.model), self.keepalive_s)  # a new one: the writer may still be
        # busy with the old one's samples
        log.log_message(S.TOPIC_SCENE_ENTITIES, build_scene_update(sim, S.Time.from_ns(log.log_time_ns())), keep=True)
        self.scenes_sent += 1


__all__ = ["FoxgloveScene", "LinkFrames", "LinkMesh", "LinkSample", "LinkStream", "LinkTemplate", "LinkTransforms",
           "build_robot_update", "build_scene_update", "cluster_mesh", "geom_primitives", "link_transforms", "read_stl",
           "robot_meshes", "to_glb", "GLTF_Z_UP_ROTATION", "MEDIA_TYPE_GLB"]
