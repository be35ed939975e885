"""The robot's link frames for Foxglove's 3D panel (``/robot/links``, see :mod:`.foxglove_scene`): the pose of
every URDF link in its parent link and the head camera's optical frame, as ``foxglove.FrameTransforms``. The robot
thread copies the bodies' poses (:class:`LinkFrames`); the log's writer thread turns them into transforms
(:func:`link_transforms`) and writes the JSON from a per-scene template (:class:`LinkTemplate`,
:class:`LinkTransforms`). Numbers are rounded to :data:`LINK_DECIMALS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pydantic_core
from ctm_mcp.schemas import log as S

#: Decimals of the link transforms (10 micrometres, 1e-5 of a quaternion component).
LINK_DECIMALS = 5


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (..., 4) quaternions in MuJoCo's w, x, y, z order."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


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
