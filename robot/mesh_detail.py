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


def cluster(model: mujoco.MjModel, mesh: int, cell_m: float = CELL_M) -> LowDetailMesh:
    """Mesh ``mesh`` of ``model`` with its vertices merged on a grid of ``cell_m``."""
    va, vn = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    fa, fn = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
    verts = model.mesh_vert[va:va + vn].astype(np.float64)
    _, cell_of = np.unique(np.floor(verts / cell_m).astype(np.int64), axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    n = int(cell_of.max()) + 1
    centres = np.zeros((n, 3))
    np.add.at(centres, cell_of, verts)
    centres /= np.bincount(cell_of, minlength=n)[:, None]
    faces = cell_of[model.mesh_face[fa:fa + fn]]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)   # one of each merged triangle
    faces = faces[np.sort(first)]
    tri = centres[faces]
    face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])     # length: twice the area
    normals = np.zeros((n, 3))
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
