"""The contract of the session log: one pydantic model per MCAP message, the topics they go on, and their encoding.

Every message is JSON (MCAP message encoding ``json``) and every channel carries a JSON Schema (schema encoding
``jsonschema``) generated from these models with :func:`json_schema` (``model_json_schema()`` with the ``$ref``\\ s
inlined by ``jsonref``, because Foxglove's JSON-schema reader does not follow references). Nothing here is
hand-written schema text.

This module is the contract's public face; the pieces live in :mod:`~ctm_mcp.schemas.log_topics` (the names),
:mod:`~ctm_mcp.schemas.foxglove` (Foxglove's schemas), :mod:`~ctm_mcp.schemas.log_messages` (our messages and the
``session`` record) and :mod:`~ctm_mcp.schemas.jsonable` (the JSON conversion), and are all importable from here.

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

import json
from typing import Any

from pydantic import BaseModel

from ctm_mcp.schemas.foxglove import (
    ArrowPrimitive,
    Color,
    CompressedImage,
    CubePrimitive,
    CylinderPrimitive,
    Duration,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LineType,  # noqa: F401  (re-exported, as before the split, like the other names below)
    ModelPrimitive,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,  # noqa: F401
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Time,
    TriangleListPrimitive,
    Vector3,
)
from ctm_mcp.schemas.json_schema import inline_refs
from ctm_mcp.schemas.jsonable import _safe_repr, dumps, encode_message, to_jsonable  # noqa: F401
from ctm_mcp.schemas.log_messages import (
    GATE_DECISIONS,
    NULL_FLOAT_MEANING,
    CallRecord,
    GateDecisionKind,  # noqa: F401
    GateMsg,
    ImageInfo,
    JointStateMsg,
    ObjectInfo,
    ObjectsInfo,
    OptFloat,
    SessionMetadata,
    SimSpanS,
    SlabTrace,
    WallSpanNs,
    metadata_to_strings,
)
from ctm_mcp.schemas.log_topics import (
    HEAD_CAMERA_FRAME,
    LOG_FORMAT_VERSION,
    MESSAGE_ENCODING,
    METADATA_SESSION,
    METADATA_SESSION_END,
    ROBOT_BASE_FRAME,
    SCHEMA_ENCODING,
    TOPIC_CALLS,
    TOPIC_CAMERA,
    TOPIC_CAMERA_INFO,
    TOPIC_GATE,
    TOPIC_JOINT_STATES,
    TOPIC_LINKS,
    TOPIC_OBJECTS,
    TOPIC_OBJECTS_INFO,
    TOPIC_ROBOT_MESHES,
    TOPIC_SCENE_ENTITIES,
    WORLD_FRAME,
)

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


def json_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON Schema of a model's messages as written (serialisation mode), with every ``$ref`` inlined (each
    reference replaced by a copy of its definition, its sibling keys merged over it) and no ``$defs``."""
    out = inline_refs(model.model_json_schema(mode="serialization"))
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
