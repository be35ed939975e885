"""What the session log's writer thread turns a log call into: the messages (object poses as FrameTransforms, a
camera frame and its info) and their encoded bytes.

Every function here runs on the writer thread and never raises: what cannot be read or encoded becomes a valid
message saying why (``log_error``), and ``on_error`` is told. :mod:`ctm_mcp.server.mcap_log` is the public face.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pydantic_core

from ctm_mcp.schemas import log as S
from ctm_mcp.schemas.jsonable import _safe_repr

OnError = Callable[[BaseException], None]

#: Periodic joint states are written rounded to this many decimals (1 µrad, 1 µrad/s, 1 µN m, 1e-6 duty): JSON
#: then carries about 8 characters a number instead of 18, a quarter of the bytes, far below what any joint
#: sensor resolves. Forced samples (the start state and the end of every job, which ``--rerun`` compares to
#: 1e-6) keep full double precision.
PERIODIC_DECIMALS = 6
_ROUNDED_ARRAYS = ("position", "velocity", "torque_command", "torque_filtered", "pwm")


class JointSample:
    """A joint state as the robot handed it over (``KitchenRobot.joint_state_sample()``: a dict of float lists),
    read on the writer thread into a ``(k, n)`` float array: what :meth:`SessionLog.log_joint_state` turns a
    mapping into, so the robot thread builds no pydantic model. Encodes to the same JSON as the
    :class:`~ctm_mcp.schemas.log.JointStateMsg` it stands for (same keys in the same order; periodic samples
    rounded exactly as :func:`round` rounds to :data:`PERIODIC_DECIMALS`, NaN/inf as null).

    :meth:`of` gives None for what does not fit the fast path (a missing name list, a value that is not a number,
    ragged arrays, an unknown key): such a sample goes the general way, through ``JointStateMsg``. (A None in an
    array reads as NaN: null in the JSON either way.) :meth:`prepare`
    rounds a whole batch at once and tests its stillness.
    """

    __slots__ = ("sim_time_s", "names", "fields", "values", "base", "rounded", "still")

    def __init__(self, sim_time_s: float | None, names: list[str], fields: tuple[str, ...], values: np.ndarray,
                 base: tuple[float | None, float | None, float | None]) -> None:
        self.sim_time_s = sim_time_s
        self.names = names
        self.fields = fields  # which of _ROUNDED_ARRAYS are given, in that order (the others encode as [])
        self.values = values  # (len(fields), n) float64
        self.base = base  # base_x, base_y, base_yaw
        self.rounded: np.ndarray | None = None  # values rounded to PERIODIC_DECIMALS, once asked for
        self.still: bool | None = None  # every velocity under the log's idle velocity (set by prepare)

    @classmethod
    def of(cls, sample: Mapping[str, Any], names_cache: list | None = None) -> JointSample | None:
        """The fast form of one sample, or None where it does not fit. ``names_cache``: a one-item list holding
        the last validated name list (reused while equal). Costs one array conversion (a few µs): the robot
        thread calls it, so that the sample's float lists are freed at once, while still in its cache, and the
        writer thread reads one contiguous array instead of 230 scattered float objects."""
        if type(sample) is dict and names_cache and sample.keys() == _SAMPLE_KEYS and (
                sample["names"] is names_cache[0] or sample["names"] == names_cache[0]):
            # the robot's own sample, its names seen before: the same checks as _sample_head, inline (the robot
            # thread calls this at the joint-state rate)
            get = sample.__getitem__
            rows = [get("position"), get("velocity"), get("torque_command"), get("torque_filtered"), get("pwm")]
            t, bx, by, byaw = get("sim_time_s"), get("base_x"), get("base_y"), get("base_yaw")
            if ([type(r) for r in rows] == _FIVE_LISTS and (type(t) is float or t is None)
                    and (type(bx) is float or bx is None) and (type(by) is float or by is None)
                    and (type(byaw) is float or byaw is None)):
                try:
                    values = np.array(rows, dtype=np.float64)
                except (TypeError, ValueError):
                    return None
                if values.ndim == 2:
                    return cls(t, names_cache[0], _ROUNDED_ARRAYS, values, (bx, by, byaw))
        head = _sample_head(sample, names_cache)
        if head is None:
            return None
        fields, t, names, base = head
        try:
            values = np.array([sample[k] for k in fields], dtype=np.float64)  # None, a string, ragged: an error
        except (TypeError, ValueError):
            return None
        if values.ndim != 2:
            if values.size or values.ndim != 1:
                return None
            values = values.reshape(len(fields), 0)
        return cls(t, names, fields, values, base)

    @staticmethod
    def prepare(samples: list[JointSample], idle_velocity: float | None = None) -> None:
        """Round a batch of samples, and say whether each is still (every velocity under ``idle_velocity``), in
        one go for all those of the same shape (the writer thread does this per batch)."""
        groups: dict[tuple, list[JointSample]] = {}
        for js in samples:
            if js.rounded is None:
                groups.setdefault((js.fields, js.values.shape), []).append(js)
        for (fields, _shape), group in groups.items():
            values = np.stack([js.values for js in group]) if len(group) > 1 else group[0].values[None]
            rounded = _round_exact(values)
            still = None
            if idle_velocity is not None:
                if "velocity" in fields and values.shape[2] > 0:
                    v = values[:, fields.index("velocity"), :]
                    still = (np.abs(v) < idle_velocity).all(axis=1).tolist()  # NaN compares False: moving
                else:
                    still = [False] * len(group)
            for j, js in enumerate(group):
                js.rounded = rounded[j]
                if still is not None:
                    js.still = still[j]

    def row(self, field: str) -> np.ndarray | None:
        try:
            return self.values[self.fields.index(field)]
        except ValueError:
            return None

    def to_model(self) -> Any:
        """The equivalent :class:`~ctm_mcp.schemas.log.JointStateMsg` (for what wants a model)."""
        return S.JointStateMsg(sim_time_s=self.sim_time_s, names=self.names,
                               **{k: v.tolist() for k, v in zip(self.fields, self.values)},
                               base_x=self.base[0], base_y=self.base[1], base_yaw=self.base[2])

    def encode(self, now: int, rounded: bool) -> bytes:
        """The message's JSON, stamped ``now`` (ns); ``rounded``: a periodic sample (arrays and base pose to
        :data:`PERIODIC_DECIMALS`, exactly as ``round``), else full precision."""
        base = self.base
        if rounded:
            if self.rounded is None:
                self.rounded = _round_exact(self.values)
            values = self.rounded.tolist()
            base = (_round_scalar(base[0]), _round_scalar(base[1]), _round_scalar(base[2]))
        else:
            values = self.values.tolist()
        if self.fields is _ROUNDED_ARRAYS:
            p, v, tc, tf, pwm = values
        else:
            rows = dict(zip(self.fields, values))
            p, v, tc, tf, pwm = (rows.get(k, _EMPTY) for k in _ROUNDED_ARRAYS)
        return pydantic_core.to_json({
            "timestamp": {"sec": now // 1_000_000_000, "nsec": now % 1_000_000_000}, "sim_time_s": self.sim_time_s,
            "names": self.names, "position": p, "velocity": v, "torque_command": tc, "torque_filtered": tf,
            "pwm": pwm, "base_x": base[0], "base_y": base[1], "base_yaw": base[2]}, inf_nan_mode="null")


_SAMPLE_KEYS = frozenset({"sim_time_s", "names", *_ROUNDED_ARRAYS, "base_x", "base_y", "base_yaw"})
_FIVE_LISTS = [list] * len(_ROUNDED_ARRAYS)
_EMPTY: list = []
_SCALE = 10.0 ** PERIODIC_DECIMALS


def _sample_head(sample: Any, names_cache: list | None) -> tuple | None:
    """(fields, sim time, names, base) of a sample that fits :class:`JointSample`'s fast path, else None. The
    numbers themselves are checked by the array conversion."""
    if type(sample) is not dict:
        return None
    keys = sample.keys()
    if keys == _SAMPLE_KEYS:
        fields = _ROUNDED_ARRAYS
    elif _SAMPLE_KEYS.issuperset(keys) and "names" in keys and "sim_time_s" in keys:  # JointStateMsg's required
        fields = tuple(k for k in _ROUNDED_ARRAYS if k in keys)
    else:
        return None
    names = sample["names"]
    if type(names) is not list:
        return None
    cached = names_cache[0] if names_cache else None
    if cached is not None and (names is cached or names == cached):
        names = cached
    else:
        for n in names:
            if type(n) is not str:
                return None
        if names_cache is not None:
            names_cache[:] = [names]
    for k in fields:
        if type(sample[k]) is not list:
            return None
    get = sample.get
    t, bx, by, byaw = get("sim_time_s"), get("base_x"), get("base_y"), get("base_yaw")
    for v in (t, bx, by, byaw):
        if v is not None and type(v) is not float:
            return None
    return fields, t, names, (bx, by, byaw)


def _round_scalar(v: Any) -> Any:
    return round(v, PERIODIC_DECIMALS) if isinstance(v, float) and math.isfinite(v) else v


def _round_exact(a: np.ndarray) -> np.ndarray:
    """``round(v, PERIODIC_DECIMALS)`` of every element, vectorised. NumPy rounds ``v * 1e6`` to an integer and
    divides back, which is Python's correctly rounded result unless ``v * 1e6`` lies within its own rounding error
    of a half, or is too large for that error to be far below 1e-6 (``|v| >= 2**31 / 1e6``): those few elements
    are rounded by Python itself. NaN and inf stay what they are (null in the JSON)."""
    with np.errstate(invalid="ignore", over="ignore"):
        y = a * _SCALE
        r = np.rint(y)
        near = np.abs(y - r) > 0.5 - 1e-6  # NaN, inf: False
        near |= np.abs(y) >= 2.0 ** 31  # inf: True (left alone below)
        r /= _SCALE
    if near.any():
        for idx in zip(*np.nonzero(near)):
            v = float(a[idx])
            if math.isfinite(v):
                r[idx] = round(v, PERIODIC_DECIMALS)
    return r


def rounded_joint_state(msg: Any) -> Any:
    def r(v: Any) -> Any:
        return round(v, PERIODIC_DECIMALS) if isinstance(v, float) and math.isfinite(v) else v

    try:
        update = {k: [r(v) for v in getattr(msg, k)] for k in _ROUNDED_ARRAYS if getattr(msg, k, None)}
        update.update({k: r(getattr(msg, k)) for k in ("base_x", "base_y", "base_yaw") if hasattr(msg, k)})
        return msg.model_copy(update=update)
    except Exception:  # a message of another shape: write it as it is
        return msg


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
           "image_messages"]
