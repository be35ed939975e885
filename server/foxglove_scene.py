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

The meshes are built in :mod:`.foxglove_meshes` and the link frames in :mod:`.foxglove_links`; their names are
importable from here too.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import weakref
from typing import Any

import numpy as np
from ctm_mcp.schemas import log as S

from .foxglove_links import LINK_DECIMALS, LinkFrames, LinkTemplate, LinkTransforms, _quat_mul, link_transforms
from .foxglove_meshes import (
    GLTF_Z_UP_ROTATION,
    MEDIA_TYPE_GLB,
    MESH_CELL_FRACTION,
    MESH_CELL_MAX_M,
    MESH_CELL_MIN_M,
    LinkMesh,
    cluster_mesh,
    read_stl,
    robot_meshes,
    to_glb,
)

_log = logging.getLogger(__name__)

#: While no link moves, a /robot/links message is kept once per this much sim time (s).
LINK_KEEPALIVE_S = 1.0
WALL_ALPHA = 0.25

# MuJoCo geom types (mjtGeom), without importing mujoco here.
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 2, 3, 4, 5, 6, 7


# ---------------------------------------------------------------------------------------------------------------------
# Geoms -> primitives
# ---------------------------------------------------------------------------------------------------------------------


def _pose(pos: Any, quat_wxyz: Any) -> S.Pose:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return S.Pose(position=S.Vector3(x=float(pos[0]), y=float(pos[1]), z=float(pos[2])),
                  orientation=S.Quaternion(x=x, y=y, z=z, w=w))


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
        self.token = next(_STREAM_TOKENS)  # which stream a pickled sample belongs to (see __reduce__)
        self._pid = os.getpid()
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._last_t = -math.inf
        self._held: LinkTransforms | None = None

    def __reduce__(self) -> tuple:
        # Handed to the log's writer process (:mod:`~ctm_mcp.server.log_process`, which sends a stream it has sent
        # before by its key alone): there, every batch's samples of one stream must find the same stream, whose
        # state (the last frames, the held one) carries over from batch to batch.
        return _stream_of, (*self.key, self.frames, self.keepalive_s)

    @property
    def key(self) -> tuple[int, int]:
        """(pid, token): which stream this is, across processes."""
        return self._pid, self.token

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


_STREAM_TOKENS = itertools.count(1)
_STREAMS: dict[tuple[int, int], LinkStream] = {}  # in the writer process: the streams read back, by origin


def _stream_of(pid: int, token: int, frames: LinkFrames, keepalive_s: float) -> LinkStream:
    """A pickled :class:`LinkStream` read back: the one read before under the same (pid, token), else a new one
    (the few latest are kept: a scene's stream is replaced when the scene is)."""
    key = (pid, token)
    stream = _STREAMS.get(key)
    if stream is None:
        stream = _STREAMS[key] = LinkStream(frames, keepalive_s)
        while len(_STREAMS) > 8:
            del _STREAMS[next(iter(_STREAMS))]
    return stream


def stream_by_key(key: tuple[int, int]) -> LinkStream:
    """The stream :func:`_stream_of` read back under ``key`` (KeyError if none)."""
    return _STREAMS[key]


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

    def __reduce__(self) -> tuple:
        # to the log's writer process: the three arrays as raw bytes (a fifth of the cost of pickling them)
        return _link_sample, (self.stream, self.xpos.shape[0], self.xpos.tobytes(), self.xquat.tobytes(),
                              self.xmat.tobytes(), self.sim_time_s, self.force)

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


def _link_sample(stream: LinkStream, nbody: int, xpos: bytes, xquat: bytes, xmat: bytes, sim_time_s: float,
                 force: bool) -> LinkSample:
    """A pickled :class:`LinkSample` read back."""
    def rows(data: bytes, width: int) -> np.ndarray:
        return np.frombuffer(data, dtype=np.float64).reshape(nbody, width)

    return LinkSample(stream, rows(xpos, 3), rows(xquat, 4), rows(xmat, 9), sim_time_s, force)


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
           "robot_meshes", "to_glb", "GLTF_Z_UP_ROTATION", "LINK_DECIMALS", "MEDIA_TYPE_GLB", "MESH_CELL_FRACTION",
           "MESH_CELL_MAX_M", "MESH_CELL_MIN_M"]
