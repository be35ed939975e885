"""The robot's meshes for Foxglove's 3D panel (``/robot/meshes``, see :mod:`.foxglove_scene`): each URDF link's
visual mesh from the ``example-robot-data`` package, thinned by vertex clustering to a cell of 1/40 of the mesh's
size, between 2 and 8 mm (500,000 triangles, 23 MB, become 90,000, 1.1 MB in all, once per process), and embedded as
a glTF binary model (``model/gltf-binary``: glTF rather than STL because Foxglove turns STL meshes by its "mesh up
axis" setting, y-up by default, while glTF says which way is up) in its material's colour.
"""

from __future__ import annotations

import json
import logging
import math
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

_log = logging.getLogger(__name__)

#: Vertex clustering cell of a robot mesh: this fraction of its bounding-box diagonal, within the bounds below (m).
MESH_CELL_FRACTION = 1.0 / 40.0
MESH_CELL_MIN_M = 0.002
MESH_CELL_MAX_M = 0.008
MEDIA_TYPE_GLB = "model/gltf-binary"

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
    from ctm_mcp.robot.mesh_detail import cluster_vertices  # here: the log's writer process needs no MuJoCo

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
