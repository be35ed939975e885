"""Walking the floating G1 along a path: the path follower that turns today's A* path into the walking policy's
velocity commands, and the hand-over to standing when a walk ends (:class:`WalkingMixin`, part of
:class:`~.humanoid.FloatingRobot`).

A walk ends by commanding zero velocity until both feet are flat and still; standing then takes over on the QP and
rises from the policy's crouch to the stance. Short corrections follow when the stop carried the robot out of
tolerance. The e-stop zeroes the command at the next 20 ms policy step and ends standing; a fall ends the walk as
``fell``, the robot restored to its last standing snapshot (by :meth:`~.humanoid.FloatingRobot.step`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kitchen import Pose2D
from .model import HANDS
from .motion import wrap_angle

GOAL_TOLERANCE_M = 0.06          # the walk stops here ...
GOAL_YAW_TOLERANCE_RAD = 0.08
FINAL_TOLERANCE_M = 0.15         # ... and counts as arrived once standing within this (the gait's last steps
FINAL_YAW_TOLERANCE_RAD = 0.2    # after the stop carry the pelvis 5-10 cm on)
APPROACH_SPEED_M_S = 0.3         # within 0.5 m of the goal
BACKWARD_SPEED_M_S = 0.12        # stepping back (faster, with a load held forward, it sat down)
SETTLE_SPEED_M_S = 0.02          # a walk hands over to standing once the pelvis moves slower than this
WALK_TIMEOUT_S = 60.0


class Fell(Exception):
    """The robot fell: the pelvis dropped below the fall height or a link other than a sole touched the floor."""


@dataclass
class WalkResult:
    reached: bool
    stopped: bool
    fell: bool
    distance_m: float
    duration_s: float
    final_error_m: float
    final_yaw_error_rad: float
    min_com_margin_m: float | None  # None unless the robot's ``track_com_margin`` is set
    fall: str | None = None        # why it fell, if it did


class WalkingMixin:
    """The walking half of :class:`~.humanoid.FloatingRobot` (its state, stepping and standing are there)."""

    #: Track how far the CoM strays from the support polygon while walking (``WalkResult.min_com_margin_m``), at
    #: every policy step: a figure for the benchmark, which costs the walk a full dynamics update and a hull each
    #: time (it was 40 % of a walk's time), so off unless asked for.
    track_com_margin: bool = False

    def walk_to(self, goal: Pose2D, max_s: float = WALK_TIMEOUT_S, direct: bool = False,
                tolerance_m: float = FINAL_TOLERANCE_M, attempts: int = 2) -> WalkResult:
        """Walk along an A* path to ``goal`` (pelvis x, y, yaw), then stand; arrived within ``tolerance_m`` after at
        most ``attempts`` walks (the first, then corrections). The e-stop ends it early. ``direct`` walks straight
        there (a step toward or back from a surface, closer than the planner's clearance)."""
        self.stopped_at_s = None
        start = self.base_pose()
        goal_xy = np.array([goal.x_m, goal.y_m])
        if direct:
            waypoints = [goal_xy]
        else:
            # Standing closer to furniture than the planner's clearance (after working at a surface): first step
            # straight out to the nearest free floor, as the planar body's navigate does.
            here = start[:2]
            escape = [] if self.floor.is_free(here) else [self.floor.nearest_free(here)]
            if escape and escape[0] is None:
                raise ValueError("the robot is boxed in and cannot step away")
            path = self.floor.plan(escape[0] if escape else here, goal_xy)
            if path is None:
                raise ValueError(f"no collision-free path to ({goal.x_m:.2f}, {goal.y_m:.2f})")
            waypoints = [np.asarray(p) for p in escape + list(path[1:])] or [goal_xy]
        self.mark_standing()
        self.mode = "walking"
        w = self.walker
        w.reset()
        # An arm that holds something keeps its carry posture; the policy swings a free arm, as it was trained to
        # (held still, both arms cost the gait its heading: 0.2 rad of yaw drift in 2 s against 0.04).
        for h in HANDS:
            idx = self.balance.arm_idx[h]
            w.hold_arms(h, self.data.qpos[self.jmap.mj_q[idx - 6]] if self.held[h] else None)
        t0 = self.time_s
        self._walked_m, self._last_xy = 0.0, start[:2].copy()
        self._min_margin = float("inf") if self.track_com_margin else None
        reached = fell = stopped = False
        why = None
        try:
            # The stop after a walk drifts 5-10 cm; short corrections may follow it.
            for _ in range(attempts):
                self.mode = "walking"
                stopped = self._follow(waypoints, goal, t0 + max_s)
                self._stand_still(stopped)
                pose = self.base_pose()
                reached = (float(np.linalg.norm(pose[:2] - goal_xy)) < tolerance_m
                           and abs(wrap_angle(goal.yaw_rad - pose[2])) < FINAL_YAW_TOLERANCE_RAD)
                if reached or stopped or self.time_s - t0 >= max_s:
                    break
                waypoints = [goal_xy]
        except Fell as exc:
            fell, stopped, why = True, self._stop, str(exc)
        pose = self.base_pose()
        return WalkResult(reached, stopped, fell, self._walked_m, self.time_s - t0,
                          float(np.linalg.norm(pose[:2] - goal_xy)), abs(wrap_angle(goal.yaw_rad - pose[2])),
                          self._min_margin, why)

    def _follow(self, waypoints: list[np.ndarray], goal: Pose2D, deadline_s: float) -> bool:
        """Velocity commands along the waypoints until the goal pose is within tolerance (False) or the e-stop
        (True), one command per policy step."""
        w = self.walker
        goal_xy = np.array([goal.x_m, goal.y_m])
        d0 = max(float(np.linalg.norm(goal_xy - self.base_pose()[:2])), 1e-6)
        i = 0
        while self.time_s < deadline_s:
            if self._stop_at_s is not None and self.time_s >= self._stop_at_s - 1e-9:
                self._stop, self._stop_at_s = True, None
            if self._stop:
                return True
            pose = self.base_pose()
            self._walked_m += float(np.linalg.norm(pose[:2] - self._last_xy))
            self._last_xy = pose[:2].copy()
            while i < len(waypoints) - 1 and np.linalg.norm(waypoints[i] - pose[:2]) < 0.25:
                i += 1
            to = waypoints[i] - pose[:2]
            d_goal = float(np.linalg.norm(goal_xy - pose[:2]))
            if self.walk_progress is not None:
                self.walk_progress(min(max(1.0 - d_goal / d0, 0.0), 1.0))
            yaw_err = wrap_angle(goal.yaw_rad - pose[2])
            if i == len(waypoints) - 1 and d_goal < GOAL_TOLERANCE_M:
                if abs(yaw_err) < GOAL_YAW_TOLERANCE_RAD:
                    return False
                w.set_command(0.0, 0.0, float(np.clip(1.5 * yaw_err, -0.6, 0.6)))
            else:
                c, s = math.cos(pose[2]), math.sin(pose[2])
                local = np.array([c * to[0] + s * to[1], -s * to[0] + c * to[1]])
                heading = math.atan2(local[1], local[0])
                if i == len(waypoints) - 1 and d_goal < 0.5:
                    # Close to the goal: step forward and sideways in the pelvis frame, turn toward its yaw.
                    speed = np.clip(1.2 * local, -APPROACH_SPEED_M_S, APPROACH_SPEED_M_S)
                    speed[0] = max(speed[0], -BACKWARD_SPEED_M_S)
                    speed = np.where(np.abs(speed) < 0.08, np.sign(speed) * 0.08 * (np.abs(local) > 0.02), speed)
                    w.set_command(speed[0], speed[1], 1.0 * yaw_err)
                else:
                    forward = 0.5 * max(0.0, math.cos(heading)) ** 2
                    w.set_command(max(forward, 0.1 if abs(heading) < 0.6 else 0.0), 0.0,
                                  float(np.clip(1.5 * heading, -0.8, 0.8)))
            self.step(10)
            if self.track_com_margin:
                self._min_margin = min(self._min_margin, self.com_margin_walking())
        return False

    def _stand_still(self, stopped: bool) -> None:
        """Zero command until the pelvis is still on both feet, then stand on the QP."""
        self.walker.set_command(0.0, 0.0, 0.0)
        if stopped:
            self.stopped_at_s = self.time_s
        with self.through_stop():           # a stopped walk still comes to stand before anything halts
            for _ in range(300):
                self.step(10)
                if np.linalg.norm(self.data.qvel[self.jmap.base_dadr:self.jmap.base_dadr + 3]) < SETTLE_SPEED_M_S \
                        and (self.foot_forces() > 50.0).all():
                    break
            self.stand(rise_s=1.0)
            self.settle(0.2)
        self.mark_standing()

    def com_margin_walking(self) -> float:
        """How far the CoM's ground projection lies inside the support polygon of the feet in contact now (m)."""
        self.balance.update(self.data.qpos, self.data.qvel)
        return self.balance.support_polygon_margin(self.foot_forces() > 20.0)
