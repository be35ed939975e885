"""What the session log's writer thread turns a log call into: the messages (object poses as FrameTransforms, a
camera frame and its info) and their encoded bytes.

Every function here runs on the writer thread and never raises: what cannot be read or encoded becomes a valid
message saying why (``log_error``), and ``on_error`` is told. :mod:`ctm_mcp.server.mcap_log` is the public face.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import pydantic_core
from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.jsonable import _safe_repr

from .log_joint_states import PERIODIC_DECIMALS, JointSample, rounded_joint_state

OnError = Callable[[BaseException], None]


def _floats(values: Any, n: int) -> list[float]:
    """``n`` floats from ``values`` (padded with NaN); never raises."""
    out: list[float] = []
    try:
        for v in values if values is not None else ():
            try:
                out.append(float(v))
            except (TypeError, ValueError):
                out.append(float("nan"))
    except TypeError:
        pass
    return (out + [float("nan")] * n)[:n]


def pose_transform(parent: str, child: str, pose: Any, stamp: S.Time) -> S.FrameTransform:
    """A FrameTransform from a pose given the MuJoCo way.

    ``pose``: 7 numbers ``[x, y, z, qw, qx, qy, qz]`` (a free joint's qpos, or ``xpos`` + ``xquat``), 3 numbers
    ``[x, y, z]`` (identity rotation), a mapping with ``pos`` and ``quat`` (w, x, y, z), or a FrameTransform.
    Missing or malformed numbers become NaN (and such a transform is left out of the log: see
    :meth:`ctm_mcp.schemas.log.FrameTransforms.split_finite`).
    """
    if isinstance(pose, S.FrameTransform):
        return pose.model_copy(update={"parent_frame_id": parent, "child_frame_id": child, "timestamp": stamp})
    if isinstance(pose, Mapping):
        pos = _floats(pose.get("pos", pose.get("position")), 3)
        quat = _floats(pose.get("quat", pose.get("quat_wxyz", (1.0, 0.0, 0.0, 0.0))), 4)
    else:
        vals = _floats(pose, 7)
        try:
            n = len(pose)
        except TypeError:
            n = 0
        pos = vals[:3]
        quat = vals[3:7] if n >= 7 else [1.0, 0.0, 0.0, 0.0]
    w, x, y, z = quat
    return S.FrameTransform(
        timestamp=stamp,
        parent_frame_id=parent,
        child_frame_id=child,
        translation=S.Vector3(x=pos[0], y=pos[1], z=pos[2]),
        rotation=S.Quaternion(x=x, y=y, z=z, w=w),
    )


def opt_int(v: Any) -> int | None:
    try:
        return None if v is None else int(v)
    except (TypeError, ValueError, OverflowError):
        return None


def detect_format(data: bytes) -> str:
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return "png"


def finite_or_none(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


# Models whose fields are all typed (no dict[str, Any]), so model_dump_json() already follows the encoding rules.
# The 3D scene's SceneUpdate (the robot's meshes: 1.4 MB of base64) is one: 2 ms instead of 9.
_TYPED_MODELS: frozenset[type] = frozenset({S.JointStateMsg, S.ObjectsInfo, S.ImageInfo, S.FrameTransforms,
                                            S.CompressedImage, S.SceneUpdate})


# Models with free-form (``dict[str, Any]``) fields whose values are JSON values in practice: a call's arguments
# (parsed from the JSON-RPC request), its result (a report's JSON dump), a gate decision's arguments. For them
# pydantic's JSON is the same as to_jsonable's, at a tenth of the cost; a value that is not plain JSON (bytes,
# numpy, a custom object) sends the message down the general path.
_PLAIN_JSON_MODELS: frozenset[type] = frozenset({S.CallRecord, S.GateMsg})
_JSON_SCALARS = (str, int, float, bool, type(None))


def _plain_json(value: Any) -> bool:
    """``value`` holds only dicts with str keys, lists and JSON scalars (NaN/inf allowed: written as null)."""
    stack = [value]
    pop, push = stack.pop, stack.extend
    while stack:
        v = pop()
        t = type(v)
        if t is dict:
            for k in v:
                if type(k) is not str:
                    return False
            push(v.values())
        elif t is list:
            push(v)
        elif t not in _JSON_SCALARS:
            return False
    return True


def _encode_plain(msg: Any, now: int) -> bytes | None:
    """A :data:`_PLAIN_JSON_MODELS` message through pydantic (None: not plain JSON, take the general path)."""
    payload = msg.model_dump(mode="python", warnings=False)
    if not all(_plain_json(payload.get(k)) for k in ("arguments", "result")):
        return None
    if payload.get("timestamp", 0) is None:
        payload["timestamp"] = {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000}
    return pydantic_core.to_json(payload, inf_nan_mode="null")


def encode(msg: Any, now: int, on_error: OnError) -> bytes:
    """The JSON bytes of one message logged at ``now`` (ns): a message that encodes itself (``encode_json``), a
    typed model through pydantic (a call record or gate decision too, when its free-form fields are plain JSON),
    anything else through :func:`ctm_mcp.schemas.log.to_jsonable`; our messages' ``timestamp`` left None is filled
    in."""
    encode_json = getattr(msg, "encode_json", None)  # a message that encodes itself (the 3D scene's link frames)
    if callable(encode_json):
        try:
            return encode_json()
        except Exception as exc:
            on_error(exc)
    if type(msg) in _PLAIN_JSON_MODELS:
        try:
            data = _encode_plain(msg, now)
            if data is not None:
                return data
        except Exception:
            pass  # the general path below
    if type(msg) in _TYPED_MODELS:  # no free-form fields: pydantic's own JSON (NaN/inf -> null) is enough
        try:
            if getattr(msg, "timestamp", 0) is None:
                msg = msg.model_copy(update={"timestamp": S.Time.from_ns(now)})
            if type(msg) is S.FrameTransforms:
                msg = msg.split_finite()[0]
            return msg.model_dump_json(warnings=False).encode("utf-8")
        except Exception:
            pass  # e.g. a model_construct()ed message with odd values: the general path below
    try:
        payload = S.to_jsonable(msg)
        if not isinstance(payload, dict):
            payload = {"value": payload}
        # our own messages have a timestamp field left None: fill it; Foxglove messages keep their exact layout
        if payload.get("timestamp", 0) is None or (isinstance(msg, Mapping) and "timestamp" not in payload):
            payload["timestamp"] = {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000}
        return S.dumps(payload).encode("utf-8")
    except Exception as exc:  # to_jsonable does not raise; this is a last resort
        on_error(exc)
        return S.dumps({"timestamp": {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000},
                        "_log_error": f"{type(exc).__name__}: {exc}", "_repr": _safe_repr(msg)}).encode()


class ObjectSnapshot:
    """One ``log_objects`` call as the writer thread reads it: what the idle decimation compares (each frame's
    numbers, each object's name, kind, location and holder, the sim time) and the two messages' JSON.

    :meth:`of` reads the common case without building pydantic models (poses as 7 or 3 floats, info as mappings or
    objects with ``kind`` / ``location`` / ``held_by``), and gives None for anything else, which
    :meth:`from_models` takes through :func:`object_messages`; both encode to the same JSON."""

    __slots__ = ("frames", "objects", "sim_time_s", "non_finite", "_tfs", "_info")

    def __init__(self, frames: dict[str, tuple[float, ...]], objects: list[tuple], sim_time_s: Any,
                 non_finite: list[str], tfs: S.FrameTransforms | None = None, info: S.ObjectsInfo | None = None
                 ) -> None:
        self.frames = frames  # child frame -> (x, y, z, qx, qy, qz, qw), the finite ones, in order
        self.objects = objects  # (name, kind, location, held_by) of each object
        self.sim_time_s = sim_time_s
        self.non_finite = non_finite
        self._tfs, self._info = tfs, info  # the models, when read the general way

    @classmethod
    def of(cls, args: tuple) -> ObjectSnapshot | None:
        try:
            return cls._read(*args)
        except Exception:  # anything odd: the general way
            return None

    @classmethod
    def _read(cls, poses: Any, sim_time_s: Any, base_pose: Any, info: Any, base_frame: Any) -> ObjectSnapshot | None:
        if type(poses) is not dict or (info is not None and type(info) is not dict) or not (
                sim_time_s is None or type(sim_time_s) is float) or type(base_frame) is not str:
            return None
        frames: dict[str, tuple[float, ...]] = {}
        bad: list[str] = []
        names = []
        items = list(poses.items())
        if base_pose is not None:
            items.append((base_frame, base_pose))
        for i, (name, pose) in enumerate(items):
            if type(name) is not str or type(pose) not in (list, tuple):
                return None
            if len(pose) == 7:
                x, y, z, qw, qx, qy, qz = pose
            elif len(pose) == 3:
                (x, y, z), qw, qx, qy, qz = pose, 1.0, 0.0, 0.0, 0.0
            else:
                return None
            v = (x, y, z, qx, qy, qz, qw)
            for c in v:
                if type(c) is not float:
                    return None
            if i < len(poses):
                names.append(name)
            if name in frames or name in bad:  # a name twice (the base frame among the objects): the slow way
                return None
            if math.isfinite(x + y + z + qx + qy + qz + qw) or all(math.isfinite(c) for c in v):
                frames[name] = v
            else:
                bad.append(name)
        objects = []
        for n in names:
            extra = (info or {}).get(n) or {}
            if isinstance(extra, S.ObjectInfo):
                return None
            if isinstance(extra, Mapping):
                vals = [extra.get(k) for k in ("kind", "location", "held_by")]
            else:
                vals = [getattr(extra, k, None) for k in ("kind", "location", "held_by")]
            objects.append((n, *(None if v is None else str(v) for v in vals)))
        return cls(frames, objects, sim_time_s, bad)

    @classmethod
    def from_models(cls, args: tuple, log_ns: int, on_error: OnError) -> ObjectSnapshot:
        tfs, info = object_messages(args, log_ns, on_error)
        frames = {t.child_frame_id: (t.translation.x, t.translation.y, t.translation.z, t.rotation.x, t.rotation.y,
                                     t.rotation.z, t.rotation.w) for t in tfs.transforms}
        objects = [(o.name, o.kind, o.location, o.held_by) for o in info.objects]
        return cls(frames, objects, info.sim_time_s, list(info.non_finite_frames), tfs, info)

    def encode(self, log_ns: int, on_error: OnError) -> tuple[bytes, bytes]:
        """The ``/scene/objects`` and ``/scene/objects_info`` messages' JSON, stamped ``log_ns``."""
        if self._tfs is not None:
            return encode(self._tfs, log_ns, on_error), encode(self._info, log_ns, on_error)
        ts = {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000}
        world = S.WORLD_FRAME
        tfs = pydantic_core.to_json({"transforms": [
            {"timestamp": ts, "parent_frame_id": world, "child_frame_id": n,
             "translation": {"x": v[0], "y": v[1], "z": v[2]}, "rotation": {"x": v[3], "y": v[4], "z": v[5], "w": v[6]}}
            for n, v in self.frames.items()]})
        info = pydantic_core.to_json({
            "timestamp": ts, "sim_time_s": self.sim_time_s,
            "objects": [{"name": n, "kind": k, "location": loc, "held_by": h} for n, k, loc, h in self.objects],
            "non_finite_frames": self.non_finite, "log_error": None}, inf_nan_mode="null")
        return tfs, info


def object_messages(args: tuple, log_ns: int, on_error: OnError) -> tuple[S.FrameTransforms, S.ObjectsInfo]:
    """The ``/scene/objects`` and ``/scene/objects_info`` messages of one ``log_objects`` call (``args``: poses,
    sim time, base pose, info, base frame), stamped ``log_ns``."""
    poses, sim_time_s, base_pose, info, base_frame = args
    stamp = S.Time.from_ns(log_ns)
    try:
        if isinstance(poses, S.FrameTransforms):
            tfs = poses.model_copy(deep=True)
            for t in tfs.transforms:
                t.timestamp = stamp
            names = [t.child_frame_id for t in tfs.transforms if t.child_frame_id != base_frame]
        else:
            names = [str(n) for n in poses]
            tfs = S.FrameTransforms(transforms=[pose_transform(S.WORLD_FRAME, str(n), p, stamp)
                                                for n, p in poses.items()])
        if base_pose is not None:
            tfs.transforms.append(pose_transform(S.WORLD_FRAME, base_frame, base_pose, stamp))
        tfs, bad = tfs.split_finite()
        objects = []
        for n in names:
            extra = (info or {}).get(n) or {}
            if isinstance(extra, S.ObjectInfo):
                objects.append(extra.model_copy(update={"name": n}))
                continue
            if not isinstance(extra, Mapping):
                extra = {k: getattr(extra, k, None) for k in ("kind", "location", "held_by")}
            objects.append(S.ObjectInfo(
                name=n,
                **{k: (None if extra.get(k) is None else str(extra.get(k))) for k in ("kind", "location", "held_by")}
            ))
        info_msg = S.ObjectsInfo(timestamp=stamp, sim_time_s=sim_time_s, objects=objects, non_finite_frames=bad)
    except Exception as exc:  # not poses at all: an empty snapshot saying why, both still valid messages
        on_error(exc)
        tfs = S.FrameTransforms(transforms=[])
        info_msg = S.ObjectsInfo(timestamp=stamp, sim_time_s=finite_or_none(sim_time_s),
                                 log_error=f"{type(exc).__name__}: {exc}"[:2000])
    return tfs, info_msg


def image_messages(args: tuple, log_ns: int, on_error: OnError) -> tuple[S.CompressedImage, S.ImageInfo]:
    """The ``/camera/head/rgb`` and ``/camera/head/info`` messages of one ``log_image`` call (``args``: data or
    None, why not, width, height, sim time, frame id), stamped ``log_ns``."""
    data, err, width, height, sim_time_s, frame_id = args
    stamp = S.Time.from_ns(log_ns)
    try:
        if data is None:
            on_error(ValueError(err))
        raw = data or b""
        fmt = detect_format(raw)
        img = S.CompressedImage(timestamp=stamp, frame_id=str(frame_id), data=raw, format=fmt)
        meta = S.ImageInfo(timestamp=stamp, sim_time_s=finite_or_none(sim_time_s), width=opt_int(width),
                           height=opt_int(height), format=fmt, frame_id=str(frame_id), size_bytes=len(raw),
                           log_error=err)
    except Exception as exc:
        on_error(exc)
        img = S.CompressedImage(timestamp=stamp, frame_id=S.HEAD_CAMERA_FRAME, data=b"", format="png")
        meta = S.ImageInfo(timestamp=stamp, size_bytes=0, log_error=f"{type(exc).__name__}: {exc}"[:2000])
    return img, meta


__all__ = ["PERIODIC_DECIMALS", "JointSample", "ObjectSnapshot", "pose_transform", "encode", "object_messages",
           "image_messages", "rounded_joint_state"]
