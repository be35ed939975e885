"""The contract of the session log: one pydantic model per MCAP message, the topics they go on, and their encoding.

Every message is JSON (MCAP message encoding ``json``) and every channel carries a JSON Schema (schema encoding
``jsonschema``) generated from these models with :func:`json_schema` (``model_json_schema()`` with the ``$ref``\\ s
inlined, because Foxglove's JSON-schema reader does not follow references). Nothing here is hand-written schema text.

Topics
------
=========================  ============================  ==========================================================
topic                      schema name                   model
=========================  ============================  ==========================================================
``/mcp/calls``             ``ctm_mcp.CallRecord``        :class:`CallRecord`, one per tool call
``/robot/joint_states``    ``ctm_mcp.JointState``        :class:`JointStateMsg`, >= 50 Hz of sim time in motion
``/scene/objects``         ``foxglove.FrameTransforms``  :class:`FrameTransforms`, world -> object (and robot base)
``/scene/objects_info``    ``ctm_mcp.ObjectsInfo``       :class:`ObjectsInfo`, sim time, kind, location, held_by
``/camera/head/rgb``       ``foxglove.CompressedImage``  :class:`CompressedImage`, PNG, each frame ``look`` returns
``/camera/head/info``      ``ctm_mcp.ImageInfo``         :class:`ImageInfo`, sim time, width, height of each frame
``/ctm/gate``              ``ctm_mcp.GateDecision``      :class:`GateMsg`, one per gate decision
``/scene/entities``        ``foxglove.SceneUpdate``      :class:`SceneUpdate`, the kitchen and objects, per scene
``/robot/meshes``          ``foxglove.SceneUpdate``      :class:`SceneUpdate`, the robot's link meshes, once
``/robot/links``           ``foxglove.FrameTransforms``  :class:`FrameTransforms`, parent link -> link, scene rate
=========================  ============================  ==========================================================

The last three are the 3D scene (:data:`SCENE_TOPIC_MODELS`): a log opened with them (the server's are) writes the
robot's link meshes once (embedded glTF models, each in its link's frame), the static scene once per scene (at
start and after each ``reset_scene``: every entity deleted, then the kitchen's furniture as cubes and each object as
its MuJoCo geom's primitive in the object's frame) and every robot link's pose in its parent link with each object
snapshot (``pelvis`` itself is on ``/scene/objects``), so Foxglove's 3D panel draws the robot moving in the kitchen
(see :mod:`ctm_mcp.server.foxglove_scene`).

(:meth:`GateMsg.from_verdict` builds a gate message from ``ctm_mcp.ctm.verdict.Verdict``),
plus one MCAP *Metadata* record named ``session`` (:class:`SessionMetadata`, a string -> string map) written when the
file is opened, and one named ``session_end`` (counts, end time) written when it is closed cleanly.

Time
----
* MCAP ``log_time`` and ``publish_time`` are the instant the message was logged (the ``log_*`` call, not the later
  write), on a clock anchored to the wall clock once: ``time.time_ns()`` read when the session log is opened
  (``start_wall_time_ns`` in the ``session`` record) plus the ``time.monotonic_ns()`` elapsed since. A step of the
  system clock during the session (NTP, a manual change) can therefore neither reorder the log nor make it jump
  back; log times read as wall time and differ from the system clock only by how much it was stepped since.
* Every ``timestamp`` field ({sec, nsec}, Foxglove's ``time``) is that same instant, so Foxglove's
  timeline, its transform lookups and its image sync all agree (sim time restarts on ``reset_scene``; a
  ``timestamp`` that jumps back would make Foxglove's transform tree show stale poses).
* ``sim_time_s`` (seconds of simulated time) is carried inside our own messages and is **authoritative for rates**
  (the 50 Hz joint-state and 10 Hz object-pose requirements are in sim time; the sim may run faster or slower than
  real time). The two Foxglove schemas have no room for it, so each ``/scene/objects`` message is paired with an
  ``/scene/objects_info`` message, and each ``/camera/head/rgb`` frame with a ``/camera/head/info`` message, logged
  with the same ``log_time`` and carrying ``sim_time_s``.

Encoding rules (:func:`encode_message`)
---------------------------------------
* JSON has no NaN or infinity. In our own schemas every float field is declared ``number`` or ``null``
  (``anyOf``), and ``null`` means *not a finite number* (NaN, +inf or -inf) or not known: every non-finite float
  is written as ``null``. The Foxglove schemas declare plain ``number``\\ s, so nothing non-finite goes into them:
  a transform with a NaN or infinite component is left out of its ``/scene/objects`` message, and its frame is
  named in ``non_finite_frames`` of the ``/scene/objects_info`` message logged with it. Every message validates
  against its channel's schema.
* ``bytes`` are standard base64 strings (RFC 4648 with ``+/`` and padding), Foxglove's JSON convention for its
  ``bytes`` fields (the schema marks them ``"contentEncoding": "base64"``).
* numpy arrays and scalars, tuples, sets, enums, paths, dataclasses and nested pydantic models in the free-form
  ``arguments`` / ``result`` dicts become plain JSON; anything else becomes its ``repr``. Encoding never raises.
"""

from __future__ import annotations

import base64
import copy
import dataclasses
import datetime as _dt
import enum
import json
import math
import time
from collections.abc import Mapping
from pathlib import PurePath
from typing import Annotated, Any, ClassVar, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, WithJsonSchema, field_serializer, field_validator, model_validator

try:  # numpy is a project dependency, but the contract must import without it
    import numpy as _np
except ImportError:  # pragma: no cover
    _np = None

# ---------------------------------------------------------------------------------------------------------------------
# Topics, encodings, metadata names
# ---------------------------------------------------------------------------------------------------------------------

TOPIC_CALLS = "/mcp/calls"
TOPIC_JOINT_STATES = "/robot/joint_states"
TOPIC_OBJECTS = "/scene/objects"
TOPIC_OBJECTS_INFO = "/scene/objects_info"
TOPIC_CAMERA = "/camera/head/rgb"
TOPIC_CAMERA_INFO = "/camera/head/info"
TOPIC_GATE = "/ctm/gate"
TOPIC_SCENE_ENTITIES = "/scene/entities"
TOPIC_ROBOT_MESHES = "/robot/meshes"
TOPIC_LINKS = "/robot/links"

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

METADATA_SESSION = "session"
METADATA_SESSION_END = "session_end"

#: Version of this log contract, written into the ``session`` metadata as ``log_format``.
#: 2: non-finite poses are left out of /scene/objects (named in ObjectsInfo.non_finite_frames), ``log_error``
#: fields, monotonic-anchored log times; files may come in parts (``session`` metadata ``part``).
LOG_FORMAT_VERSION = "2"

WORLD_FRAME = "world"
#: Child frame of the robot's floating base in ``/scene/objects`` (the G1's root body).
ROBOT_BASE_FRAME = "pelvis"
HEAD_CAMERA_FRAME = "head_camera"

GateDecisionKind = Literal["execute", "refuse", "safe_pass"]
GATE_DECISIONS: tuple[str, ...] = ("execute", "refuse", "safe_pass")


# ---------------------------------------------------------------------------------------------------------------------
# JSON conversion that never raises
# ---------------------------------------------------------------------------------------------------------------------

_MAX_DEPTH = 64
_MAX_REPR = 2000


def _safe_repr(obj: Any) -> str:
    try:
        text = repr(obj)
    except Exception as exc:  # a broken __repr__ must not break the log
        text = f"<unrepresentable {type(obj).__name__}: {type(exc).__name__}>"
    return text if len(text) <= _MAX_REPR else text[:_MAX_REPR] + "...(truncated)"


def _jsonable_list(items: Any, depth: int, seen: frozenset[int]) -> list[Any]:
    out: list[Any] = []
    append = out.append
    for v in items:
        t = type(v)
        if t is float:
            append(v if v - v == 0.0 else None)  # False for NaN and +-inf
        elif t is str or t is int or v is None or t is bool:
            append(v)
        else:
            append(to_jsonable(v, depth + 1, seen))
    return out


def to_jsonable(obj: Any, _depth: int = 0, _seen: frozenset[int] = frozenset()) -> Any:
    """Convert ``obj`` into plain JSON values: NaN/inf -> None, bytes -> standard base64, numpy -> lists/numbers.

    Never raises: what cannot be converted becomes its (truncated) ``repr``.
    """
    try:
        if obj is None or isinstance(obj, (bool, str)):
            return obj
        if isinstance(obj, int):
            return int(obj)
        if isinstance(obj, float):
            return float(obj) if math.isfinite(obj) else None
        if _depth >= _MAX_DEPTH:
            return "<max depth>"
        if _np is not None:
            if isinstance(obj, _np.ndarray):
                return _jsonable_list(obj.tolist(), _depth, _seen) if obj.ndim == 1 else to_jsonable(
                    obj.tolist(), _depth + 1, _seen)
            if isinstance(obj, _np.generic):
                return to_jsonable(obj.item(), _depth + 1, _seen)
        if isinstance(obj, (bytes, bytearray, memoryview)):
            return base64.b64encode(bytes(obj)).decode("ascii")
        if isinstance(obj, enum.Enum):
            return to_jsonable(obj.value, _depth + 1, _seen)
        if isinstance(obj, PurePath):
            return str(obj)
        if isinstance(obj, (_dt.datetime, _dt.date, _dt.time)):
            return obj.isoformat()
        if isinstance(obj, complex):
            return [to_jsonable(obj.real), to_jsonable(obj.imag)]
        if isinstance(obj, BaseException):
            return f"{type(obj).__name__}: {obj}"
        # containers: guard against cycles
        if id(obj) in _seen:
            return "<cycle>"
        seen = _seen | {id(obj)}
        if isinstance(obj, BaseModel):
            return to_jsonable(obj.model_dump(mode="python", warnings=False), _depth + 1, seen)
        if isinstance(obj, Mapping):
            return {
                (k if isinstance(k, str) else str(to_jsonable(k, _depth + 1, seen))): to_jsonable(v, _depth + 1, seen)
                for k, v in obj.items()
            }
        if isinstance(obj, (list, tuple, set, frozenset)) or type(obj).__name__ == "deque":
            return _jsonable_list(obj, _depth, seen)
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return {f.name: to_jsonable(getattr(obj, f.name, None), _depth + 1, seen) for f in dataclasses.fields(obj)}
        if hasattr(obj, "tolist"):  # torch tensors, array-likes
            return to_jsonable(obj.tolist(), _depth + 1, seen)
        return _safe_repr(obj)
    except Exception:
        return _safe_repr(obj)


def dumps(obj: Any) -> str:
    """Compact JSON text of ``obj`` after :func:`to_jsonable` (so it has no NaN and never raises)."""
    return json.dumps(to_jsonable(obj), allow_nan=False, separators=(",", ":"), ensure_ascii=False)


def encode_message(msg: BaseModel | Mapping[str, Any]) -> bytes:
    """UTF-8 JSON bytes of one log message, following the encoding rules in the module docstring."""
    return dumps(msg).encode("utf-8")


def _float_list(value: Any) -> Any:
    """Accept numpy arrays, tuples, generators and numpy scalars for a ``list[float | None]`` field."""
    if value is None:
        return []
    if _np is not None and isinstance(value, _np.ndarray):
        return _np.asarray(value, dtype=float).ravel().tolist()
    if isinstance(value, (list, tuple)) or hasattr(value, "__iter__") and not isinstance(value, (str, bytes, Mapping)):
        out = []
        for v in value:
            if v is None:
                out.append(None)
            else:
                try:
                    out.append(float(v))
                except (TypeError, ValueError):
                    out.append(None)
        return out
    return value


def _as_dict(value: Any) -> dict[str, Any] | None:
    """A free-form dict field: None stays None, models are dumped, keys become strings, non-dicts are wrapped."""
    if value is None:
        return None
    if isinstance(value, BaseModel):
        value = value.model_dump(mode="python", warnings=False)
    if isinstance(value, Mapping):
        return {(k if isinstance(k, str) else str(k)): v for k, v in value.items()}
    return {"value": value}


def _opt_float(value: Any) -> Any:
    if value is None or isinstance(value, float):
        return value
    try:
        return float(value)
    except (TypeError, ValueError):
        return value  # let pydantic report it


# ---------------------------------------------------------------------------------------------------------------------
# Foxglove well-known schemas (exact names and field layout of https://github.com/foxglove/schemas, JSON encoding)
# ---------------------------------------------------------------------------------------------------------------------


class Time(BaseModel):
    """Foxglove ``time``: seconds and nanoseconds since the Unix epoch (here: the wall clock of the log)."""

    model_config = ConfigDict(title="time")

    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, le=999_999_999)

    @classmethod
    def from_ns(cls, ns: int) -> Time:
        ns = max(int(ns), 0)
        return cls(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    @classmethod
    def now(cls) -> Time:
        return cls.from_ns(time.time_ns())

    def to_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nsec


class Vector3(BaseModel):
    model_config = ConfigDict(title="foxglove.Vector3")

    x: float = Field(description="x coordinate length")
    y: float = Field(description="y coordinate length")
    z: float = Field(description="z coordinate length")


class Quaternion(BaseModel):
    """A rotation as a quaternion in Foxglove's (x, y, z, w) order. (MuJoCo's order is w, x, y, z.)"""

    model_config = ConfigDict(title="foxglove.Quaternion")

    x: float = Field(description="x value")
    y: float = Field(description="y value")
    z: float = Field(description="z value")
    w: float = Field(description="w value")

    @classmethod
    def identity(cls) -> Quaternion:
        return cls(x=0.0, y=0.0, z=0.0, w=1.0)

    @classmethod
    def from_wxyz(cls, w: float, x: float, y: float, z: float) -> Quaternion:
        return cls(x=x, y=y, z=z, w=w)

    @classmethod
    def from_yaw(cls, yaw: float) -> Quaternion:
        return cls(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


class FrameTransform(BaseModel):
    """Foxglove ``FrameTransform``: the pose of ``child_frame_id`` in ``parent_frame_id``."""

    model_config = ConfigDict(title="foxglove.FrameTransform")

    timestamp: Time = Field(description="Timestamp of transform")
    parent_frame_id: str = Field(description="Name of the parent frame")
    child_frame_id: str = Field(description="Name of the child frame")
    translation: Vector3 = Field(description="Translation component of the transform")
    rotation: Quaternion = Field(description="Rotation component of the transform")


class FrameTransforms(BaseModel):
    """Foxglove ``FrameTransforms`` (on ``/scene/objects``): parent ``world``, one child per object and the base."""

    model_config = ConfigDict(title="foxglove.FrameTransforms")

    transforms: list[FrameTransform] = Field(description="Array of transforms")

    def split_finite(self) -> tuple[FrameTransforms, list[str]]:
        """The transforms whose numbers are all finite, and the child frames of the others (which this schema,
        plain ``number``\\ s, cannot carry)."""
        kept: list[FrameTransform] = []
        bad: list[str] = []
        for t in self.transforms:
            v, q = t.translation, t.rotation
            if all(isinstance(c, (int, float)) and math.isfinite(c) for c in (v.x, v.y, v.z, q.x, q.y, q.z, q.w)):
                kept.append(t)
            else:
                bad.append(t.child_frame_id)
        if not bad:
            return self, []
        return FrameTransforms.model_construct(transforms=kept), bad


class CompressedImage(BaseModel):
    """Foxglove ``CompressedImage`` (on ``/camera/head/rgb``); ``data`` is base64 in the JSON encoding."""

    model_config = ConfigDict(title="foxglove.CompressedImage", val_json_bytes="base64")

    timestamp: Time = Field(description="Timestamp of image")
    frame_id: str = Field(description="Frame of reference for the image")
    data: Annotated[
        bytes,
        WithJsonSchema({"type": "string", "contentEncoding": "base64", "description": "Compressed image data"}),
    ]
    format: str = Field(description="Image format (webp, jpeg, png)")

    @field_serializer("data", when_used="json")
    def _data_b64(self, data: bytes) -> str:  # standard base64 (pydantic's own is URL-safe)
        return base64.b64encode(data).decode("ascii")


# The 3D scene: foxglove.SceneUpdate and the primitives it holds (every array of a SceneEntity is required by
# Foxglove's schema, so all eight are here, the ones this server never fills included).


class Color(BaseModel):
    model_config = ConfigDict(title="foxglove.Color")

    r: float = Field(description="Red value between 0 and 1")
    g: float = Field(description="Green value between 0 and 1")
    b: float = Field(description="Blue value between 0 and 1")
    a: float = Field(description="Alpha value between 0 and 1")


class Point3(BaseModel):
    model_config = ConfigDict(title="foxglove.Point3")

    x: float = Field(description="x coordinate position")
    y: float = Field(description="y coordinate position")
    z: float = Field(description="z coordinate position")


class Pose(BaseModel):
    """A position and orientation in the entity's frame."""

    model_config = ConfigDict(title="foxglove.Pose")

    position: Vector3 = Field(description="Point denoting position in 3D space")
    orientation: Quaternion = Field(description="Quaternion denoting orientation in 3D space")

    @classmethod
    def identity(cls) -> Pose:
        return cls(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion.identity())


class Duration(BaseModel):
    """Foxglove ``duration``: a signed span (``lifetime`` 0 means the entity stays until replaced or deleted)."""

    model_config = ConfigDict(title="duration")

    sec: int
    nsec: int = Field(ge=0, le=999_999_999)


class KeyValuePair(BaseModel):
    model_config = ConfigDict(title="foxglove.KeyValuePair")

    key: str = Field(description="Key")
    value: str = Field(description="Value")


class ArrowPrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.ArrowPrimitive")

    pose: Pose = Field(description="Position of the arrow's tail and orientation of the arrow")
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: Color


class CubePrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.CubePrimitive")

    pose: Pose = Field(description="Position of the center of the cube and orientation of the cube")
    size: Vector3 = Field(description="Size of the cube along each axis")
    color: Color


class SpherePrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.SpherePrimitive")

    pose: Pose = Field(description="Position of the center of the sphere and orientation of the sphere")
    size: Vector3 = Field(description="Size (diameter) of the sphere along each axis")
    color: Color


class CylinderPrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.CylinderPrimitive")

    pose: Pose = Field(description="Position of the center of the cylinder; the flat faces are perpendicular to z")
    size: Vector3 = Field(description="Size of the cylinder's bounding box (x, y: diameters, z: height)")
    bottom_scale: float = Field(default=1.0, description="0-1, ratio of the diameter of the cylinder's bottom face")
    top_scale: float = Field(default=1.0, description="0-1, ratio of the diameter of the cylinder's top face")
    color: Color


LineType = Annotated[int, WithJsonSchema({
    "title": "foxglove.LineType", "description": "Drawing primitive to use for lines",
    "oneOf": [{"title": "LINE_STRIP", "const": 0}, {"title": "LINE_LOOP", "const": 1},
              {"title": "LINE_LIST", "const": 2}]})]


class LinePrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.LinePrimitive")

    type: LineType = 0
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3] = Field(default_factory=list)
    color: Color
    colors: list[Color] = Field(default_factory=list)
    indices: list[Annotated[int, Field(ge=0)]] = Field(default_factory=list)


class TriangleListPrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.TriangleListPrimitive")

    pose: Pose
    points: list[Point3] = Field(default_factory=list, description="Vertices, read as triples (0-1-2, 3-4-5, ...)")
    color: Color
    colors: list[Color] = Field(default_factory=list)
    indices: list[Annotated[int, Field(ge=0)]] = Field(default_factory=list)


class TextPrimitive(BaseModel):
    model_config = ConfigDict(title="foxglove.TextPrimitive")

    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class ModelPrimitive(BaseModel):
    """A 3D model embedded in the message (``data``, base64 in JSON, of type ``media_type``) or at ``url``."""

    model_config = ConfigDict(title="foxglove.ModelPrimitive", val_json_bytes="base64")

    pose: Pose = Field(description="Origin of model relative to reference frame")
    scale: Vector3 = Field(description="Scale factor to apply to the model along each axis")
    color: Color = Field(description="Solid color to use for the whole model if `override_color` is true")
    override_color: bool = False
    url: str = Field(default="", description="URL pointing to model file. One of `url` or `data` should be non-empty")
    media_type: str = Field(default="", description="Media type of embedded model (e.g. `model/gltf-binary`)")
    data: Annotated[
        bytes,
        WithJsonSchema({"type": "string", "contentEncoding": "base64", "description": "Embedded model"}),
    ] = b""

    @field_serializer("data", when_used="json")
    def _data_b64(self, data: bytes) -> str:  # standard base64 (pydantic's own is URL-safe)
        return base64.b64encode(data).decode("ascii")


class SceneEntity(BaseModel):
    """One thing in the 3D scene, drawn in ``frame_id``; ``frame_locked`` entities follow that frame as it moves."""

    model_config = ConfigDict(title="foxglove.SceneEntity")

    timestamp: Time = Field(description="Timestamp of the entity")
    frame_id: str = Field(description="Frame of reference")
    id: str = Field(description="Identifier: an entity replaces any prior one on the same topic with the same id")
    lifetime: Duration = Field(default_factory=lambda: Duration(sec=0, nsec=0),
                               description="Zero: visible until it is replaced or deleted")
    frame_locked: bool = Field(default=True, description="Follow frame_id as it moves (true), or stay put (false)")
    metadata: list[KeyValuePair] = Field(default_factory=list)
    arrows: list[ArrowPrimitive] = Field(default_factory=list)
    cubes: list[CubePrimitive] = Field(default_factory=list)
    spheres: list[SpherePrimitive] = Field(default_factory=list)
    cylinders: list[CylinderPrimitive] = Field(default_factory=list)
    lines: list[LinePrimitive] = Field(default_factory=list)
    triangles: list[TriangleListPrimitive] = Field(default_factory=list)
    texts: list[TextPrimitive] = Field(default_factory=list)
    models: list[ModelPrimitive] = Field(default_factory=list)


SceneEntityDeletionType = Annotated[int, WithJsonSchema({
    "title": "foxglove.SceneEntityDeletionType", "description": "Type of deletion action to perform",
    "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]})]


class SceneEntityDeletion(BaseModel):
    model_config = ConfigDict(title="foxglove.SceneEntityDeletion")

    timestamp: Time = Field(description="Only matching entities earlier than this timestamp are deleted")
    type: SceneEntityDeletionType = Field(description="0: the entity with `id`; 1: every entity on the topic")
    id: str = ""


class SceneUpdate(BaseModel):
    """Foxglove ``SceneUpdate`` (on ``/scene/entities``): the deletions are applied first, then the entities."""

    model_config = ConfigDict(title="foxglove.SceneUpdate")

    deletions: list[SceneEntityDeletion] = Field(default_factory=list, description="Scene entities to delete")
    entities: list[SceneEntity] = Field(default_factory=list, description="Scene entities to add or replace")


# ---------------------------------------------------------------------------------------------------------------------
# ctm_mcp messages
# ---------------------------------------------------------------------------------------------------------------------

#: What ``null`` means in a float field of our own schemas.
NULL_FLOAT_MEANING = "null: not a finite number (NaN, +inf or -inf), or not known"

#: A float field that may carry a non-finite value: schema ``number`` or ``null`` (with :data:`NULL_FLOAT_MEANING`).
OptFloat = Annotated[
    float | None, WithJsonSchema({"anyOf": [{"type": "number"}, {"type": "null", "description": NULL_FLOAT_MEANING}]})
]


class _Msg(BaseModel):
    """Base of our own messages: ``timestamp`` (wall clock) is filled in by the log when left ``None``."""

    model_config = ConfigDict(extra="forbid")

    timestamp: Time | None = Field(default=None, description="Wall-clock time of logging (== MCAP log_time)")


class WallSpanNs(BaseModel):
    start: int = Field(description="time.time_ns() when the call started")
    end: int | None = Field(default=None, description="time.time_ns() when it returned")


class SimSpanS(BaseModel):
    start: OptFloat = Field(default=None, description="Simulated time (s) when the call started")
    end: OptFloat = Field(default=None, description="Simulated time (s) when it returned")

    _coerce = field_validator("start", "end", mode="before")(lambda v: _opt_float(v))


class CallRecord(_Msg):
    """One MCP tool call, logged when it returns (on ``/mcp/calls``)."""

    model_config = ConfigDict(title="ctm_mcp.CallRecord")
    SCHEMA_NAME: ClassVar[str] = "ctm_mcp.CallRecord"

    call_id: int = Field(description="Sequence number of the call in this session, from 0 or 1, increasing")
    tool: str
    arguments: dict[str, Any] = Field(default_factory=dict, description="The arguments as the client sent them")
    result: dict[str, Any] | None = Field(default=None, description="The structured result (None on error)")
    is_error: bool = False
    error: str | None = Field(default=None, description="The error message when is_error")
    wall_time_ns: WallSpanNs
    sim_time_s: SimSpanS = Field(default_factory=SimSpanS)

    @field_validator("arguments", mode="before")
    @classmethod
    def _args_dict(cls, v: Any) -> Any:
        return _as_dict(v) or {}

    @field_validator("result", mode="before")
    @classmethod
    def _result_dict(cls, v: Any) -> Any:
        return _as_dict(v)

    @field_validator("error", mode="before")
    @classmethod
    def _error_str(cls, v: Any) -> Any:
        if v is None or isinstance(v, str):
            return v
        return f"{type(v).__name__}: {v}" if isinstance(v, BaseException) else str(v)


class JointStateMsg(_Msg):
    """The robot's joint state at one instant of sim time (on ``/robot/joint_states``).

    All arrays follow ``names`` (same order, same length; an array the caller does not have may be empty).
    Angles in rad, velocities in rad/s, torques in N m, ``pwm`` is the motor duty in [-1, 1].
    The base pose is the floating base in the world: x, y in m, yaw in rad.
    """

    model_config = ConfigDict(title="ctm_mcp.JointState")
    SCHEMA_NAME: ClassVar[str] = "ctm_mcp.JointState"

    sim_time_s: OptFloat = Field(description="Simulated time (s); authoritative for rates")
    names: list[str]
    position: list[OptFloat] = Field(default_factory=list)
    velocity: list[OptFloat] = Field(default_factory=list)
    torque_command: list[OptFloat] = Field(default_factory=list, description="Commanded torque (N m)")
    torque_filtered: list[OptFloat] = Field(default_factory=list, description="Torque after the actuator filter")
    pwm: list[OptFloat] = Field(default_factory=list, description="Motor duty in [-1, 1]")
    base_x: OptFloat = None
    base_y: OptFloat = None
    base_yaw: OptFloat = None

    _arrays = field_validator("position", "velocity", "torque_command", "torque_filtered", "pwm", mode="before")(
        lambda v: _float_list(v)
    )
    _scalars = field_validator("sim_time_s", "base_x", "base_y", "base_yaw", mode="before")(lambda v: _opt_float(v))

    @field_validator("names", mode="before")
    @classmethod
    def _names(cls, v: Any) -> Any:
        return [str(n) for n in v] if v is not None and not isinstance(v, str) else v


class ObjectInfo(BaseModel):
    name: str
    kind: str | None = Field(default=None, description="Catalog kind (e.g. 'coke')")
    location: str | None = Field(default=None, description="Named location the object is at, if any")
    held_by: str | None = Field(default=None, description="'left' / 'right' hand holding it, or None")


class ObjectsInfo(_Msg):
    """What the scene's objects are, at one instant of sim time (on ``/scene/objects_info``).

    Logged with the same log_time as the ``/scene/objects`` message it accompanies, so it also gives that message's
    sim time.
    """

    model_config = ConfigDict(title="ctm_mcp.ObjectsInfo")
    SCHEMA_NAME: ClassVar[str] = "ctm_mcp.ObjectsInfo"

    sim_time_s: OptFloat = None
    objects: list[ObjectInfo] = Field(default_factory=list)
    non_finite_frames: list[str] = Field(
        default_factory=list,
        description="Frames whose pose had a NaN or infinite component: left out of the /scene/objects message "
                    "logged with this one (its schema has no room for a non-number)")
    log_error: str | None = Field(default=None, description="Why the poses given to the log could not be read "
                                                             "(the /scene/objects message then has no transforms)")

    _scalar = field_validator("sim_time_s", mode="before")(lambda v: _opt_float(v))


class ImageInfo(_Msg):
    """Size and sim time of one ``/camera/head/rgb`` frame (on ``/camera/head/info``, same log_time)."""

    model_config = ConfigDict(title="ctm_mcp.ImageInfo")
    SCHEMA_NAME: ClassVar[str] = "ctm_mcp.ImageInfo"

    sim_time_s: OptFloat = None
    width: int | None = None
    height: int | None = None
    format: str = "png"
    frame_id: str = HEAD_CAMERA_FRAME
    size_bytes: int = 0
    log_error: str | None = Field(default=None, description="Why the frame given to the log was not logged (the "
                                                             "/camera/head/rgb message then has no data)")

    _scalar = field_validator("sim_time_s", mode="before")(lambda v: _opt_float(v))


class SlabTrace(BaseModel):
    """The halting check after one completed slab (the fields of ``ctm_mcp.ctm.verdict.SlabTrace``).

    ``branch_certainty`` may also be given as ``certainty``.
    """

    model_config = ConfigDict(populate_by_name=True)

    slab: int = Field(description="Slab index (1-based, as the gate reports it)")
    ticks: int | None = Field(default=None, description="Ticks run so far in this decision")
    branch_certainty: list[OptFloat] = Field(
        default_factory=list, description="Certainty of each branch",
        validation_alias=AliasChoices("branch_certainty", "certainty"),
    )
    consensus_certainty: OptFloat = Field(default=None, description="Certainty of the branches' consensus")
    epsilon: OptFloat = Field(default=None, description="Halting threshold at this slab")
    affect_norm: OptFloat = Field(default=None, description="Norm of the affect vector at this slab")

    _arrays = field_validator("branch_certainty", mode="before")(lambda v: _float_list(v))
    _scalars = field_validator("consensus_certainty", "epsilon", "affect_norm", mode="before")(lambda v: _opt_float(v))


class GateMsg(_Msg):
    """One decision of the thinking layer's gate on one tool call (on ``/ctm/gate``).

    Log it once per decision. It may be logged after the call returned, with the real outcome filled in (shadow
    mode: verdict vs outcome); if a decision is logged twice for one ``call_id``, readers keep the later one.
    """

    model_config = ConfigDict(title="ctm_mcp.GateDecision")
    SCHEMA_NAME: ClassVar[str] = "ctm_mcp.GateDecision"

    call_id: int | None = Field(default=None, description="The CallRecord.call_id this decision is about")
    sim_time_s: OptFloat = None
    mode: str | None = Field(default=None, description="Gate mode: e.g. 'gate', 'shadow', 'off'")
    tool: str
    arguments: dict[str, Any] = Field(default_factory=dict)
    decision: GateDecisionKind
    predicted: str | None = Field(
        default=None, description="The predicted outcome label ('success', 'infeasible', 'unsafe', 'fail')"
    )
    probabilities: dict[str, OptFloat] | None = Field(default=None, description="Probability of each outcome")
    certainty: OptFloat = Field(default=None, description="Certainty of the merged prediction, in [0, 1]")
    epsilon: OptFloat = Field(default=None, description="Halting threshold at the last completed slab")
    gamma: OptFloat = None
    slabs: int | None = Field(default=None, description="Slabs completed before deciding")
    ticks: int | None = Field(default=None, description="Internal ticks run before deciding")
    branches: int | None = Field(default=None, description="Number of parallel branches")
    winner: int | None = Field(default=None, description="Index of the winning branch")
    halted: bool | None = Field(default=None, description="A branch crossed epsilon")
    halt_slab: int | None = None
    timed_out: bool | None = Field(default=None, description="The deadline expired before the decision finished")
    source: str | None = Field(default=None, description="Where the read-out came from (consensus, a cache)")
    committed: bool | None = Field(default=None, description="The persistent thought state advanced")
    latency_ms: OptFloat = None
    affect: list[OptFloat] = Field(default_factory=list, description="Affect vector at the last completed slab")
    trace: list[SlabTrace] = Field(default_factory=list, description="Per-slab trace")
    outcome: str | None = Field(default=None, description="The real outcome, same labels as 'predicted', when known")
    outcome_is_error: bool | None = Field(default=None, description="Whether the call returned an error, when known")
    agrees: bool | None = Field(default=None, description="predicted == outcome (computed when both are known)")

    _scalars = field_validator("sim_time_s", "certainty", "epsilon", "gamma", "latency_ms", mode="before")(
        lambda v: _opt_float(v)
    )

    @field_validator("arguments", mode="before")
    @classmethod
    def _args_dict(cls, v: Any) -> Any:
        return _as_dict(v) or {}

    _affect = field_validator("affect", mode="before")(lambda v: _float_list(v))

    #: The fields copied from a ``ctm_mcp.ctm.verdict.Verdict`` by :meth:`from_verdict`.
    VERDICT_FIELDS: ClassVar[tuple[str, ...]] = (
        "predicted", "probabilities", "certainty", "epsilon", "slabs", "ticks", "branches", "winner", "halted",
        "halt_slab", "timed_out", "source", "committed", "latency_ms", "affect", "trace",
    )

    @classmethod
    def from_verdict(
        cls,
        verdict: Any,
        *,
        tool: str,
        decision: str,
        arguments: Mapping[str, Any] | None = None,
        call_id: int | None = None,
        sim_time_s: float | None = None,
        mode: str | None = None,
        gamma: float | None = None,
        **fields: Any,
    ) -> GateMsg:
        """A gate message from the thinking layer's verdict (a pydantic model, dataclass or dict with the
        ``Verdict`` fields; missing ones stay null) plus what only the caller knows. ``fields`` may add
        ``outcome`` / ``outcome_is_error`` or override anything."""
        v = to_jsonable(verdict)
        v = v if isinstance(v, dict) else {}
        data: dict[str, Any] = {k: v[k] for k in cls.VERDICT_FIELDS if k in v and v[k] is not None}
        data["trace"] = [t for t in data.get("trace") or [] if isinstance(t, dict)]
        data.update(tool=tool, decision=decision, arguments=arguments, call_id=call_id, sim_time_s=sim_time_s,
                    mode=mode, gamma=gamma)
        data.update(fields)
        return cls.model_validate(data)

    @model_validator(mode="after")
    def _agreement(self) -> GateMsg:
        if self.agrees is None and self.predicted is not None and self.outcome is not None:
            self.agrees = self.predicted == self.outcome
        return self


# ---------------------------------------------------------------------------------------------------------------------
# Session metadata
# ---------------------------------------------------------------------------------------------------------------------


class SessionMetadata(BaseModel):
    """The ``session`` metadata record. MCAP metadata is string -> string: :meth:`to_mcap` serialises the fields
    (dicts and lists as compact JSON, numbers with ``str``); :meth:`from_mcap` reads them back.
    """

    model_config = ConfigDict(extra="allow")

    seed: int | None = None
    scene: Any = Field(default=None, description="The scene spec (dict, or its name)")
    package_version: str | None = None
    model_hashes: dict[str, str] = Field(default_factory=dict, description="file name -> sha256 of each model file")
    gate_mode: str | None = None
    start_wall_time: str | None = Field(default=None, description="ISO 8601 UTC")
    start_wall_time_ns: int | None = None
    log_format: str = LOG_FORMAT_VERSION

    def to_mcap(self) -> dict[str, str]:
        return metadata_to_strings(self.model_dump(mode="python", exclude_none=True))

    @classmethod
    def from_mcap(cls, data: Mapping[str, str]) -> SessionMetadata:
        parsed: dict[str, Any] = {}
        for k, v in data.items():
            if k in ("scene", "model_hashes") or (isinstance(v, str) and v[:1] in "{["):
                try:
                    parsed[k] = json.loads(v)
                    continue
                except (ValueError, TypeError):
                    pass
            parsed[k] = v
        try:
            return cls.model_validate(parsed)
        except Exception:
            return cls.model_construct(**parsed)


def metadata_to_strings(data: Mapping[str, Any]) -> dict[str, str]:
    """A string -> string map for an MCAP Metadata record: str kept, None -> "", others as compact JSON."""
    out: dict[str, str] = {}
    for k, v in (data or {}).items():
        key = k if isinstance(k, str) else str(k)
        if isinstance(v, str):
            out[key] = v
        elif v is None:
            out[key] = ""
        else:
            out[key] = dumps(v)
    return out


# ---------------------------------------------------------------------------------------------------------------------
# Schemas
# ---------------------------------------------------------------------------------------------------------------------

#: The model of each topic's messages.
TOPIC_MODELS: dict[str, type[BaseModel]] = {
    TOPIC_CALLS: CallRecord,
    TOPIC_JOINT_STATES: JointStateMsg,
    TOPIC_OBJECTS: FrameTransforms,
    TOPIC_OBJECTS_INFO: ObjectsInfo,
    TOPIC_CAMERA: CompressedImage,
    TOPIC_CAMERA_INFO: ImageInfo,
    TOPIC_GATE: GateMsg,
}

#: The 3D scene's topics: written by a log opened with ``extra_topics=SCENE_TOPIC_MODELS`` (the server's), which
#: registers their channels too; a log without a robot model to draw has neither.
SCENE_TOPIC_MODELS: dict[str, type[BaseModel]] = {
    TOPIC_SCENE_ENTITIES: SceneUpdate,
    TOPIC_ROBOT_MESHES: SceneUpdate,
    TOPIC_LINKS: FrameTransforms,
}


def schema_name(model: type[BaseModel]) -> str:
    """The MCAP schema name of a model: its title (``foxglove.*`` for the Foxglove schemas)."""
    return str(model.model_config.get("title") or model.__name__)


def _inline_refs(node: Any, defs: Mapping[str, Any], stack: tuple[str, ...] = ()) -> Any:
    if isinstance(node, dict):
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            name = ref[len("#/$defs/"):]
            if name in stack:  # recursive model: leave the reference (none of ours is recursive)
                return dict(node)
            target = _inline_refs(copy.deepcopy(defs[name]), defs, stack + (name,))
            extra = {k: _inline_refs(v, defs, stack) for k, v in node.items() if k != "$ref"}
            return {**target, **extra}
        return {k: _inline_refs(v, defs, stack) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline_refs(v, defs, stack) for v in node]
    return node


def json_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema of a model's messages as written (serialisation mode), with every ``$ref`` inlined."""
    raw = model.model_json_schema(mode="serialization")
    out = _inline_refs(raw, raw.get("$defs", {}))
    out["title"] = schema_name(model)
    return out


def json_schema_bytes(model: type[BaseModel]) -> bytes:
    return json.dumps(json_schema(model), separators=(",", ":")).encode("utf-8")


__all__ = [
    "TOPIC_CALLS", "TOPIC_JOINT_STATES", "TOPIC_OBJECTS", "TOPIC_OBJECTS_INFO", "TOPIC_CAMERA", "TOPIC_CAMERA_INFO",
    "TOPIC_GATE", "TOPIC_MODELS", "TOPIC_SCENE_ENTITIES", "TOPIC_ROBOT_MESHES", "TOPIC_LINKS", "SCENE_TOPIC_MODELS",
    "MESSAGE_ENCODING", "SCHEMA_ENCODING", "METADATA_SESSION", "METADATA_SESSION_END",
    "LOG_FORMAT_VERSION", "WORLD_FRAME", "ROBOT_BASE_FRAME", "HEAD_CAMERA_FRAME", "GATE_DECISIONS",
    "NULL_FLOAT_MEANING", "OptFloat",
    "Time", "Vector3", "Quaternion", "FrameTransform", "FrameTransforms", "CompressedImage",
    "Color", "Point3", "Pose", "Duration", "KeyValuePair", "ArrowPrimitive", "CubePrimitive", "SpherePrimitive",
    "CylinderPrimitive", "LinePrimitive", "TriangleListPrimitive", "TextPrimitive", "ModelPrimitive", "SceneEntity",
    "SceneEntityDeletion", "SceneUpdate",
    "WallSpanNs", "SimSpanS", "CallRecord", "JointStateMsg", "ObjectInfo", "ObjectsInfo", "ImageInfo", "SlabTrace",
    "GateMsg", "SessionMetadata", "metadata_to_strings", "to_jsonable", "dumps", "encode_message", "schema_name",
    "json_schema", "json_schema_bytes",
]
