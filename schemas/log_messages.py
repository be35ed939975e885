"""Our own messages in the session log (``ctm_mcp.*`` schemas) and the ``session`` metadata record.

One pydantic model per message: :class:`CallRecord` (``/mcp/calls``), :class:`JointStateMsg`
(``/robot/joint_states``), :class:`ObjectsInfo` (``/scene/objects_info``), :class:`ImageInfo`
(``/camera/head/info``), :class:`GateMsg` (``/ctm/gate``), and :class:`SessionMetadata`. Every float field is
:data:`OptFloat` (``number`` or ``null``: see the encoding rules in :mod:`ctm_mcp.schemas.log`, which re-exports
everything here), and the validators accept what the robot hands over (numpy arrays, tuples, numpy scalars).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Annotated, Any, ClassVar

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, WithJsonSchema, field_validator, model_validator

from ctm_mcp.schemas.foxglove import Time
from ctm_mcp.schemas.jsonable import dumps, to_jsonable
from ctm_mcp.schemas.log_topics import HEAD_CAMERA_FRAME, LOG_FORMAT_VERSION
from ctm_mcp.schemas.vocabulary import GATE_DECISIONS, GateDecisionKind

try:  # numpy is a project dependency, but the contract must import without it
    import numpy as _np
except ImportError:  # pragma: no cover
    _np = None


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
    base: str | None = Field(default=None, description="The robot's body: planar or floating (None: a log from "
                             "before the floating body, planar)")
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


__all__ = [
    "GATE_DECISIONS", "NULL_FLOAT_MEANING", "OptFloat", "WallSpanNs", "SimSpanS", "CallRecord", "JointStateMsg",
    "ObjectInfo", "ObjectsInfo", "ImageInfo", "SlabTrace", "GateMsg", "SessionMetadata", "metadata_to_strings",
]
