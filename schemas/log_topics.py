"""The names of the session log's contract: its topics, encodings, metadata records, format version and frames.

Re-exported by :mod:`ctm_mcp.schemas.log`, whose docstring says what goes on each topic.
"""

from __future__ import annotations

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


__all__ = [
    "TOPIC_CALLS", "TOPIC_JOINT_STATES", "TOPIC_OBJECTS", "TOPIC_OBJECTS_INFO", "TOPIC_CAMERA", "TOPIC_CAMERA_INFO",
    "TOPIC_GATE", "TOPIC_SCENE_ENTITIES", "TOPIC_ROBOT_MESHES", "TOPIC_LINKS", "MESSAGE_ENCODING", "SCHEMA_ENCODING",
    "METADATA_SESSION", "METADATA_SESSION_END", "LOG_FORMAT_VERSION", "WORLD_FRAME", "ROBOT_BASE_FRAME",
    "HEAD_CAMERA_FRAME",
]
