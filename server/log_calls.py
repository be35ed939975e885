"""The session log's calls: every ``log_*`` method of :class:`~ctm_mcp.server.log_writer.SessionLog`, and its
sinks. What runs on the caller's thread (the robot thread inside the control step, the event loop): each call checks
what it was given as cheaply as it can, stamps it and enqueues it (:meth:`LogQueue._put
<ctm_mcp.server.log_queue.LogQueue._put>`); the writer decides, encodes and writes. None of them returns anything or
raises."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ctm_mcp.schemas import log as S
from ctm_mcp.server.log_joint_states import _ROUNDED_ARRAYS, JointSample
from ctm_mcp.server.log_queue import _F_FORCE, _F_KEEP, _K_IMAGE, _K_META, _K_MSG, _K_OBJECTS, NOMINAL_ITEM_BYTES


class LogCalls:
    """The producer side of the session log (a base of ``SessionLog``; its queue is :class:`LogQueue
    <ctm_mcp.server.log_queue.LogQueue>`'s)."""

    _last_call_id: int
    _producer_names: list
    _topic_models: dict[str, Any]
    _sinks: list

    def log_call(self, record: S.CallRecord) -> None:
        """One tool call on ``/mcp/calls`` (never decimated or stopped by the total cap). It reaches the OS with
        the next chunk flush, within ``flush_interval_s`` (and at ``flush``, ``close`` and the signal handlers):
        a flush per call cost more than the rest of an idle query's round trip."""
        with self._guard():
            try:
                cid = record.call_id if isinstance(record, S.CallRecord) else None
                if isinstance(cid, int) and cid > self._last_call_id:
                    self._last_call_id = cid
            except Exception:
                pass
            self._put(_K_MSG, S.TOPIC_CALLS, record, _F_KEEP)

    def log_gate(self, msg: S.GateMsg) -> None:
        """One gate decision on ``/ctm/gate`` (never decimated or stopped; flushed like a call record)."""
        self._put(_K_MSG, S.TOPIC_GATE, msg, _F_KEEP)

    def log_joint_state(self, msg: S.JointStateMsg | Mapping[str, Any], *, force: bool = False) -> None:
        """One joint state on ``/robot/joint_states``. The caller picks the rate (>= 50 Hz of sim time in motion).

        ``msg``: a :class:`~ctm_mcp.schemas.log.JointStateMsg`, or the mapping of its fields as
        ``KitchenRobot.joint_state_sample()`` returns it (float lists, or float64 arrays; keys that are not fields
        are ignored): the
        cheap way from inside the control loop. Such a sample is copied into one array here (a few µs, no pydantic
        model; :class:`~ctm_mcp.server.log_encoding.JointSample`) and rounded and encoded on the writer thread
        into the same message; one that does not fit (a None, a string, ragged arrays) is validated there as a
        ``JointStateMsg``.

        While the robot is still (every velocity under ``idle_velocity``) the log keeps one every ``1 / idle_hz``
        of sim time. ``force=True``: a full-fidelity sample (the first state and the end of every job) that is
        always written: never decimated, never stopped by the total cap, kept when the queue is full.
        The message is encoded later, on the writer thread: do not change it after the call.
        """
        if type(msg) is dict:  # read into one array now (see JointSample.of); what does not fit: on the writer
            try:
                sample = JointSample.of(msg, self._producer_names)
                if sample is None:  # validated on the writer as a JointStateMsg, which takes lists, not arrays
                    msg = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in msg.items()}
                else:
                    msg = sample
            except Exception:  # pragma: no cover - JointSample.of raises nothing; a log call never raises
                pass
        self._put(_K_MSG, S.TOPIC_JOINT_STATES, msg, (_F_KEEP | _F_FORCE) if force else 0)

    def log_joint_rows(self, sim_time_s: float | None, names: list[str], values: np.ndarray,
                       base: tuple[float, float, float], *, force: bool = False) -> None:
        """:meth:`log_joint_state` of ``KitchenRobot.joint_state_rows()``'s parts, the dispatcher's way from inside
        the control loop: kept as they are (:meth:`JointSample.of_rows`; do not change the array after the call).
        What does not fit goes the general way, as the mapping of the message's fields."""
        sample = JointSample.of_rows(sim_time_s, names, values, base, self._producer_names)
        if sample is None and self._producer_names and type(names) is list and names == self._producer_names[0]:
            self._producer_names = [names]  # the same names in a new list (a new robot): validated, kept from now
            sample = JointSample.of_rows(sim_time_s, names, values, base, self._producer_names)
        if sample is not None:
            self._put(_K_MSG, S.TOPIC_JOINT_STATES, sample, (_F_KEEP | _F_FORCE) if force else 0)
            return
        try:
            msg: Any = {"sim_time_s": sim_time_s, "names": names, **dict(zip(_ROUNDED_ARRAYS, values, strict=True)),
                        "base_x": base[0], "base_y": base[1], "base_yaw": base[2]}
        except Exception:  # not rows at all: the writer validates it, and writes its error record
            msg = {"sim_time_s": sim_time_s, "names": names, "position": values}
        self.log_joint_state(msg, force=force)

    def log_objects(
        self,
        poses: Mapping[str, Any] | S.FrameTransforms,
        sim_time_s: float | None,
        *,
        base_pose: Any = None,
        info: Mapping[str, Mapping[str, Any] | S.ObjectInfo] | None = None,
        base_frame: str = S.ROBOT_BASE_FRAME,
        force: bool = False,
    ) -> None:
        """Object poses as ``foxglove.FrameTransforms`` on ``/scene/objects`` (parent ``world``, child = object
        name, plus ``base_frame`` for the robot base when ``base_pose`` is given), and an ``/scene/objects_info``
        message with the same log time carrying ``sim_time_s`` and each object's kind / location / held_by
        (from ``info``: name -> {kind, location, held_by}; absent fields are null).

        Each pose is MuJoCo-style: ``[x, y, z, qw, qx, qy, qz]`` (or ``[x, y, z]``, or {pos, quat}); see
        :func:`pose_transform`. A pose with a non-finite number is left out and named in ``non_finite_frames``.
        The caller picks the rate (>= 10 Hz of sim time while anything moves); while the robot is still and no
        frame moves, the log keeps one snapshot every ``1 / idle_hz``. ``force=True``: a full-fidelity snapshot
        (the first one and the end of every job), always written, as for :meth:`log_joint_state`.
        The poses are read later, on the writer thread: do not change them after the call.
        """
        try:
            if isinstance(poses, Mapping) and not isinstance(poses, S.FrameTransforms):
                poses = dict(poses)
            if isinstance(info, Mapping):
                info = dict(info)
        except Exception:
            pass
        self._put(_K_OBJECTS, (poses, sim_time_s, base_pose, info, base_frame), None,
                  (_F_KEEP | _F_FORCE) if force else 0)

    def log_image(
        self,
        png_bytes: bytes,
        width: int | None,
        height: int | None,
        sim_time_s: float | None,
        *,
        frame_id: str = S.HEAD_CAMERA_FRAME,
    ) -> None:
        """One camera frame as ``foxglove.CompressedImage`` on ``/camera/head/rgb``, and its size and sim time on
        ``/camera/head/info`` with the same log time.

        ``png_bytes`` is written exactly as given (the encoded frame ``look`` returned: format from its magic,
        png, else jpeg/webp). Anything that is not ``bytes``-like (a raw pixel array, say) is not logged: the pair
        is written with no image data and ``log_error`` saying why, so nothing bigger than the encoded frame
        ever goes in. Camera frames are telemetry: dropped when the queue is full or the total cap is reached.
        """
        if isinstance(png_bytes, (bytes, bytearray, memoryview)):
            try:
                data: bytes | None = bytes(png_bytes)
                err = None
            except Exception as exc:
                data, err = None, f"{type(exc).__name__}: {exc}"
        else:
            data, err = None, f"not an encoded image: {type(png_bytes).__name__} (log the PNG that look returned)"
        cost = NOMINAL_ITEM_BYTES + (len(data) if data else 0)
        self._put(_K_IMAGE, (data, err, width, height, sim_time_s, frame_id), None, 0, cost)

    def log_message(self, topic: str, msg: Any, *, keep: bool = False, cost: int = NOMINAL_ITEM_BYTES) -> None:
        """One message on a registered topic that has no method of its own (the 3D scene's topics), encoded on the
        writer thread like the others (do not change it after the call). ``keep``: not telemetry (never dropped
        for a full queue unless past the second allowance, nor stopped by the total cap); ``cost``: its
        approximate size in the queue.

        A ``msg`` with an ``encode_messages(log_time_ns)`` method decides on the writer thread what it becomes: the
        encoded messages it returns (zero or more) are written on ``topic`` with its log time (what the robot
        thread hands over for ``/robot/links``: the bodies' poses, turned into link frames there)."""
        if topic not in self._topic_models:
            self._count_error(KeyError(f"{topic}: not a topic of this log"))
            return
        self._put(_K_MSG, topic, msg, _F_KEEP if keep else 0, max(int(cost), 1))

    def add_sink(self, sink: Callable[[str, bytes, int], None]) -> None:
        """Also hand every message written to ``sink(topic, data, log_time_ns)``: the exact bytes that go into the
        file, once written (after decimation and the total cap), on the writer thread, in log-time order, in
        batches a writer tick apart (a fifth of ``flush_interval_s``, 0.1 s by default). The live
        Foxglove bridge (:mod:`ctm_mcp.server.foxglove_live`) is one. A sink must not block; what it raises is
        logged (once) and does not stop the log or the sink."""
        self._sinks = [*self._sinks, sink]

    def remove_sink(self, sink: Callable[[str, bytes, int], None]) -> None:
        self._sinks = [s for s in self._sinks if s is not sink]

    def log_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """An extra MCAP Metadata record (values serialised to strings like the ``session`` record)."""
        try:
            strings = S.metadata_to_strings(dict(data or {}))
        except Exception as exc:
            self._count_error(exc)
            return
        self._put(_K_META, str(name), strings, _F_KEEP)


__all__ = ["LogCalls"]
