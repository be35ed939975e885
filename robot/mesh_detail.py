"""Low-detail copies of the G1's visual meshes, for the thinking layer's small camera frame.

The hands' meshes carry 244k triangles (each finger link 9.5k), drawn at 64 x 64 pixels where a finger is a few
pixels wide; the software rasteriser spent nearly all of a sensor read on them. Vertex clustering (every vertex
moved to the mean of its cell of a regular grid, triangles that collapse dropped) keeps the silhouette within a
cell. Only a render context is made from the result: the simulated model, its collisions and the ``look`` tool's
frames keep the full meshes.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable
from dataclasses import dataclass

import mujoco
import numpy as np

#: The grid cell: at the head camera's stand-off a 3 mm cell is a tenth of a pixel of a 64 x 64 frame.
CELL_M = 0.003


@dataclass(frozen=True)
class LowDetailMesh:
    mesh: int
    vertices: np.ndarray      # (V, 3) float32, in the mesh frame
    faces: np.ndarray         # (F, 3) int32, indices into vertices
    normals: np.ndarray       # (V, 3) float32, area-weighted vertex normals


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell_m: float,
                     origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Thin a triangle mesh by vertex clustering: vertices in the same ``cell_m`` cube of a grid anchored at
    ``origin`` (default: the mesh frame's origin) merge into their mean, triangles that collapse or repeat are
    dropped, the others keep their order and winding, and vertices no triangle uses go. Returns ``(vertices (m, 3)
    float64, faces (k, 3))``, faces indexing vertices."""
    verts = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(verts) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    shifted = verts if origin is None else verts - origin
    cells = np.floor(shifted / float(cell_m)).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    # One integer per cell, in the cells' lexicographic order (a 1-D unique is ~20x faster than one over rows).
    _, cell_of = np.unique((cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2], return_inverse=True)
    cell_of = cell_of.ravel()
    centres = np.stack([np.bincount(cell_of, verts[:, k]) for k in range(3)], axis=1) \
        / np.bincount(cell_of)[:, None]
    tri = cell_of[np.asarray(faces).reshape(-1, 3)]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    srt, n = np.sort(tri, axis=1), len(centres)
    _, first = np.unique((srt[:, 0] * n + srt[:, 1]) * n + srt[:, 2], return_index=True)  # one of each triangle
    tri = tri[np.sort(first)]
    used, reindexed = np.unique(tri.ravel(), return_inverse=True)
    return centres[used], reindexed.reshape(-1, 3)


def cluster(model: mujoco.MjModel, mesh: int, cell_m: float = CELL_M) -> LowDetailMesh:
    """Mesh ``mesh`` of ``model`` with its vertices merged on a grid of ``cell_m`` (:func:`cluster_vertices`)."""
    va, vn = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    fa, fn = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    centres, faces = cluster_vertices(model.mesh_vert[va:va + vn], model.mesh_face[fa:fa + fn], cell_m)
    tri = centres[faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])     # length: twice the area
    normals = np.zeros_like(centres)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return LowDetailMesh(mesh, centres.astype(np.float32), faces.astype(np.int32), normals.astype(np.float32))


def render_model(model: mujoco.MjModel, meshes: Iterable[LowDetailMesh]) -> mujoco.MjModel:
    """A copy of ``model`` whose listed meshes are the low-detail ones, to make a render context from (the copy's
    mesh arrays keep their size; each mesh uses the first of its slots)."""
    out = copy.copy(model)
    for low in meshes:
        m = low.mesh
        va, fa, na = out.mesh_vertadr[m], out.mesh_faceadr[m], out.mesh_normaladr[m]
        out.mesh_vert[va:va + len(low.vertices)] = low.vertices
        out.mesh_vertnum[m] = len(low.vertices)
        out.mesh_face[fa:fa + len(low.faces)] = low.faces
        out.mesh_facenum[m] = len(low.faces)
        out.mesh_normal[na:na + len(low.normals)] = low.normals
        out.mesh_normalnum[m] = len(low.normals)
        out.mesh_facenormal[fa:fa + len(low.faces)] = low.faces
        out.mesh_texcoordadr[m] = -1          # the robot's meshes are untextured; the merged vertices have none
    return out
