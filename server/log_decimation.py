"""Idle decimation of the session log: while the robot is still, joint states and object snapshots are kept at
``idle_hz`` of sim time instead of the full rate (the user's guide is :mod:`ctm_mcp.server.mcap_log`).

A joint state is skipped when the robot is still and nothing changed: every velocity under idle_velocity, in
it and in the last logged one, every position (base included) within IDLE_POSITION_TOLERANCE of the last
logged one, and less than 1 / idle_hz of sim time since. So any two consecutive logged samples with skipped
ones between them are still by replay's own test (ctm_mcp.server.replay.motion_intervals): the rates measured
during motion are the full rate. The latest skipped sample is *held*: it is written after all as soon as
anything else is (a moving or drifting sample, a forced one, a call, a gate decision, a flush, metadata,
close), so the state just before any event is in the log even when the caller did not force it. Object
snapshots follow the same scheme, with IDLE_POSE_TOLERANCE on every frame.

:class:`Decimation` is a base of :class:`ctm_mcp.server.log_writer.SessionLog` and runs on its writer thread; it
writes what it keeps with the part writer's ``_write`` (:mod:`~ctm_mcp.server.log_parts`), which also says whether
telemetry has stopped at the total cap.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ctm_mcp.schemas import log as S
from ctm_mcp.server.log_encoding import JointSample, ObjectSnapshot, encode, rounded_joint_state
from ctm_mcp.server.log_queue import _F_FORCE

#: Joint velocities (rad/s, and m/s for the base) under this, all of them, mean the robot is still (the same
#: threshold as ``ctm_mcp.server.replay.MOTION_VEL_EPS``).
IDLE_VELOCITY = 1e-2
#: A joint state is decimated only if no position (rad, m; base included) moved by more than this since the last
#: logged one: half of replay's ``MOTION_POS_EPS``, so two logged samples on either side of a skipped run never
#: read as motion to replay, the 1e-6 rounding of periodic samples included (a slow creep is logged before it
#: adds up to what replay counts).
IDLE_POSITION_TOLERANCE = 5e-5
#: An object snapshot is decimated only if no frame in it moved by more than this (m, and quaternion components)
#: since the last logged one: a skipped snapshot holds nothing the last logged one does not.
IDLE_POSE_TOLERANCE = 1e-6


class Decimation:
    """Which joint states and object snapshots to skip while the robot is still, and the latest skipped ones."""

    def _init_decimation(self, idle_hz: float | None, idle_velocity: float) -> None:
        self._idle_period_s = 1.0 / float(idle_hz) if idle_hz is not None and float(idle_hz) > 0 else 0.0
        self._idle_velocity = float(idle_velocity)
        self._decimated = 0
        self._robot_still = False
        self._last_js: tuple | None = None  # (sim time, positions + base, still) of the last logged joint state
        self._last_obj: tuple[float, dict[str, tuple[float, ...]], list[tuple]] | None = None  # of the last written
        self._held_js: tuple | None = None  # the latest skipped joint state: (msg, log_ns, mono)
        self._held_obj: tuple | None = None  # the latest skipped snapshot: (ObjectSnapshot, log_ns, mono)

    def _still(self, msg: Any) -> bool:
        eps = self._idle_velocity
        if type(msg) is JointSample:
            if msg.still is not None:  # JointSample.prepare tested it with this log's idle velocity
                return msg.still
            v = msg.row("velocity")
            return v is not None and v.size > 0 and bool((np.abs(v) < eps).all())  # NaN compares False: moving
        v = getattr(msg, "velocity", None)
        if not v:
            return False
        for x in v:
            if x is None or not -eps < x < eps:  # NaN compares False: moving
                return False
        return True

    @staticmethod
    def _pose_of(msg: Any) -> Any:
        """What :meth:`_same_pose` compares: the positions and the base pose. A :class:`JointSample`'s as its
        arrays (compared vectorised), a model's as a tuple."""
        if type(msg) is JointSample:
            pos = msg.row("position")
            return (pos if pos is not None else _NO_POSITIONS, msg.base)
        return (*(getattr(msg, "position", None) or ()), getattr(msg, "base_x", None), getattr(msg, "base_y", None),
                getattr(msg, "base_yaw", None))

    @staticmethod
    def _same_pose(pose: Any, last: Any) -> bool:
        """No position (base included) moved by more than IDLE_POSITION_TOLERANCE; a None only equals a None."""
        tol = IDLE_POSITION_TOLERANCE
        if type(pose) is not tuple or type(last) is not tuple:
            return False
        if len(pose) == 2 and len(last) == 2 and type(pose[0]) is np.ndarray and type(last[0]) is np.ndarray:
            a, b = pose[0], last[0]
            if a.shape != b.shape or not bool((np.abs(a - b) <= tol).all()):  # NaN: moved
                return False
            pose, last = pose[1], last[1]
        else:
            pose, last = _flat_pose(pose), _flat_pose(last)
        return len(pose) == len(last) and all(
            (p is None and q is None) or (p is not None and q is not None and abs(p - q) <= tol)
            for p, q in zip(pose, last))

    def _joint_state(self, msg: Any, log_ns: int, mono: int, flags: int) -> None:
        force = bool(flags & _F_FORCE)
        still = self._still(msg)
        self._robot_still = still
        last = self._last_js
        unchanged = False
        if still and not force and self._idle_period_s > 0 and last is not None and last[2]:
            unchanged = self._same_pose(self._pose_of(msg), last[1])
        if unchanged:
            t = getattr(msg, "sim_time_s", None)
            if isinstance(t, float) and 0.0 <= t - last[0] < self._idle_period_s - 1e-6:
                self._decimated += 1
                self._held_js = (msg, log_ns, mono)  # the latest skipped one replaces the one before
                return
            self._held_js = None  # the idle rate's periodic sample: the held one stays skipped
        else:
            self._release_held(objects=False)  # something changed: first the last state before the change
        self._emit_joint_state(msg, log_ns, mono, force, still)

    def _emit_joint_state(self, msg: Any, log_ns: int, mono: int, force: bool, still: bool | None = None) -> None:
        if self._telemetry_stopped and not force:
            self._suppressed += 1
            return
        t = getattr(msg, "sim_time_s", None)
        if isinstance(t, float) and math.isfinite(t):
            self._last_js = (t, self._pose_of(msg), self._still(msg) if still is None else still)
        else:
            self._last_js = None
        if type(msg) is JointSample:
            try:
                data = msg.encode(log_ns, rounded=not force)
            except Exception:  # pragma: no cover - JointSample.of admits only what encodes
                data = encode(msg.to_model() if force else rounded_joint_state(msg.to_model()), log_ns,
                              self._count_error)
        else:
            data = encode(msg if force else rounded_joint_state(msg), log_ns, self._count_error)
        self._write(S.TOPIC_JOINT_STATES, data, log_ns, mono, False)

    def _release_held(self, *, joints: bool = True, objects: bool = True) -> None:
        """Write the held (skipped) samples after all: the stillness they belonged to has ended."""
        if joints and self._held_js is not None:
            msg, log_ns, mono = self._held_js
            self._held_js = None
            self._decimated -= 1
            self._emit_joint_state(msg, log_ns, mono, False, True)
        if objects and self._held_obj is not None:
            snap, log_ns, mono = self._held_obj
            self._held_obj = None
            self._decimated -= 2
            self._emit_objects(snap, log_ns, mono, False)

    def _objects_verdict(self, snap: ObjectSnapshot, flags: int) -> str:
        """"skip", "periodic" (kept: the idle rate's sample) or "keep" (moving, changed, forced, first)."""
        if flags & _F_FORCE or not self._robot_still or self._idle_period_s <= 0:
            return "keep"
        last = self._last_obj
        if last is None:
            return "keep"
        frames = snap.frames
        if (snap.objects != last[2] or frames.keys() != last[1].keys()
                or any(abs(p - q) > IDLE_POSE_TOLERANCE for k, v in frames.items() for p, q in zip(v, last[1][k]))):
            return "keep"
        t = snap.sim_time_s
        if isinstance(t, float) and 0.0 <= t - last[0] < self._idle_period_s - 1e-6:
            return "skip"
        return "periodic"

    def _emit_objects(self, snap: ObjectSnapshot, log_ns: int, mono: int, force: bool) -> None:
        if self._telemetry_stopped and not force:
            self._suppressed += 2
            return
        t = snap.sim_time_s
        self._last_obj = (t, snap.frames, snap.objects) if isinstance(t, float) and math.isfinite(t) else None
        tfs, info = snap.encode(log_ns, self._count_error)
        self._write(S.TOPIC_OBJECTS, tfs, log_ns, mono, False, pair=True)
        self._write(S.TOPIC_OBJECTS_INFO, info, log_ns, mono, False)

    def _object_snapshot(self, snap: ObjectSnapshot, log_ns: int, mono: int, flags: int) -> None:
        """Write one object snapshot (``/scene/objects`` and its ``/scene/objects_info``), hold it, or skip it."""
        force = bool(flags & _F_FORCE)
        verdict = self._objects_verdict(snap, flags)
        if verdict == "skip":
            self._decimated += 2  # both messages
            self._held_obj = (snap, log_ns, mono)
            return
        if verdict == "periodic":
            self._held_obj = None  # the idle rate's periodic snapshot: the held one stays skipped
        else:
            self._release_held(joints=False)  # something changed (or forced): first the last snapshot before it
        self._emit_objects(snap, log_ns, mono, force)


_NO_POSITIONS = np.zeros(0)


def _flat_pose(pose: Any) -> tuple:
    """A pose of either form as one tuple (positions, then base x, y, yaw)."""
    if len(pose) == 2 and type(pose[0]) is np.ndarray:
        return (*pose[0].tolist(), *pose[1])
    return pose


__all__ = ["Decimation", "IDLE_VELOCITY", "IDLE_POSITION_TOLERANCE", "IDLE_POSE_TOLERANCE"]
