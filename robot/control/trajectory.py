"""Time-parameterised trajectories: quintic (minimum-jerk) in joint space, in the plane and for a hand pose.

Each trajectory is stamped with its start time in simulated seconds and samples position, velocity and acceleration
at any time; before the start it holds the start, after the end it holds the goal with zero velocity.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
import pinocchio as pin


def min_jerk_scaling(t_s: float, duration_s: float) -> tuple[float, float, float]:
    """s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ for τ = t/T clipped to [0, 1], with ds/dt and d²s/dt²."""
    if duration_s <= 0.0:
        return 1.0, 0.0, 0.0
    tau = min(max(t_s / duration_s, 0.0), 1.0)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    ds = 30 * tau**2 * (1 - tau) ** 2 / duration_s
    dds = 60 * tau * (1 - tau) * (1 - 2 * tau) / duration_s**2
    return s, ds, dds


def min_jerk_duration(distance: float, max_speed: float, min_duration_s: float = 0.2) -> float:
    """The duration at which a minimum-jerk move of ``distance`` peaks at ``max_speed`` (peak = 1.875 d/T)."""
    return max(min_duration_s, 1.875 * abs(distance) / max_speed)


@dataclass(frozen=True)
class JointTrajectory:
    """A quintic move from ``q0`` to ``q1`` over ``duration_s`` starting at ``t0_s``."""

    q0: np.ndarray
    q1: np.ndarray
    t0_s: float
    duration_s: float

    def __post_init__(self) -> None:
        # The move, computed once rather than at every control step's sample.
        object.__setattr__(self, "_delta", self.q1 - self.q0)

    @property
    def t_end_s(self) -> float:
        return self.t0_s + self.duration_s

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, ds, dds = min_jerk_scaling(t_s - self.t0_s, self.duration_s)
        delta = self._delta
        return self.q0 + s * delta, ds * delta, dds * delta


class PoseTrajectory:
    """A hand pose moving from ``start`` to ``goal`` (world frame) along a straight line and a geodesic rotation.

    Position and rotation share one minimum-jerk time scaling, so the hand arrives in position and attitude at
    once. ``sample`` returns the rotation matrix and position, and the velocity and acceleration in the world frame
    (linear, then angular).
    """

    def __init__(self, start: pin.SE3, goal: pin.SE3, t0_s: float, duration_s: float) -> None:
        self.start = pin.SE3(start)
        self.goal = pin.SE3(goal)
        self.t0_s = t0_s
        self.duration_s = duration_s
        self._p0 = self.start.translation.copy()
        self._dp = self.goal.translation - self._p0
        self._R0 = self.start.rotation.copy()
        # Rotation axis-angle from start to goal, in the start frame and in the world frame.
        self._omega_local = pin.log3(self._R0.T @ self.goal.rotation)
        self._omega_world = self._R0 @ self._omega_local
        self._twist = np.concatenate([self._dp, self._omega_world])    # (linear; angular) per unit of s

    @property
    def t_end_s(self) -> float:
        return self.t0_s + self.duration_s

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(R, p, velocity, acceleration) at ``t_s``."""
        s, ds, dds = min_jerk_scaling(t_s - self.t0_s, self.duration_s)
        rotation = self._R0 @ pin.exp3(s * self._omega_local)
        return rotation, self._p0 + s * self._dp, ds * self._twist, dds * self._twist


@dataclass(frozen=True)
class PlanarPath:
    """A base path through waypoints (x, y, yaw), each segment a minimum-jerk move that stops at its waypoint.

    Stopping at each corner keeps the swept area of a holonomic base on the planned polyline, which is what the
    collision check of the planner assumed.
    """

    waypoints: np.ndarray        # (N, 3)
    times_s: np.ndarray          # (N,) arrival time at each waypoint; times_s[0] is the start

    @property
    def t_end_s(self) -> float:
        return float(self.times_s[-1])

    @classmethod
    def through(cls, waypoints: np.ndarray, t0_s: float, max_speed_mps: float, max_yaw_rate_rps: float
                ) -> "PlanarPath":
        wps = np.array(waypoints, dtype=float)
        # Unwrap yaw so each segment turns the short way.
        for i in range(1, len(wps)):
            wps[i, 2] = wps[i - 1, 2] + (wps[i, 2] - wps[i - 1, 2] + np.pi) % (2 * np.pi) - np.pi
        times = [t0_s]
        for a, b in zip(wps[:-1], wps[1:]):
            d = float(np.linalg.norm(b[:2] - a[:2]))
            times.append(times[-1] + max(min_jerk_duration(d, max_speed_mps),
                                         min_jerk_duration(b[2] - a[2], max_yaw_rate_rps)))
        return cls(wps, np.array(times))

    def __post_init__(self) -> None:
        # Per segment, computed once rather than at every control step's sample: the times as Python floats (for
        # bisect), each segment's start, move and duration.
        times = [float(t) for t in self.times_s]
        object.__setattr__(self, "_times", times)
        wps, ts = self.waypoints, self.times_s
        object.__setattr__(self, "_segments", [
            (wps[i], wps[i + 1] - wps[i], times[i], float(ts[i + 1] - ts[i])) for i in range(len(times) - 1)
        ])

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        times = self._times
        if t_s <= times[0]:
            return self.waypoints[0].copy(), np.zeros(3), np.zeros(3)
        if t_s >= times[-1]:
            return self.waypoints[-1].copy(), np.zeros(3), np.zeros(3)
        a, delta, t_i, dt_i = self._segments[bisect.bisect_right(times, t_s) - 1]
        s, ds, dds = min_jerk_scaling(t_s - t_i, dt_i)
        return a + s * delta, ds * delta, dds * delta
