"""Foxglove's well-known schemas as pydantic models: the exact names and field layout of
https://github.com/foxglove/schemas (JSON encoding), so Foxglove's panels read the session log's messages.

``time``, ``Vector3``, ``Quaternion``, ``FrameTransform(s)`` and ``CompressedImage`` carry the object poses and the
camera; ``SceneUpdate`` and the primitives it holds, the 3D scene. They are re-exported by
:mod:`ctm_mcp.schemas.log`, the contract of the log.
"""

from __future__ import annotations

import base64
import math
import time
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema, field_serializer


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


__all__ = [
    "Time", "Vector3", "Quaternion", "FrameTransform", "FrameTransforms", "CompressedImage", "Color", "Point3", "Pose",
    "Duration", "KeyValuePair", "ArrowPrimitive", "CubePrimitive", "SpherePrimitive", "CylinderPrimitive",
    "LineType", "LinePrimitive", "TriangleListPrimitive", "TextPrimitive", "ModelPrimitive", "SceneEntity",
    "SceneEntityDeletionType", "SceneEntityDeletion", "SceneUpdate",
]
