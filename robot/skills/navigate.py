"""navigate: drive the base to a pose along a collision-free path."""

from __future__ import annotations

import numpy as np

from ..kitchen import STANDOFF_M, Pose2D
from ..motion import (
    BASE_TOLERANCE_M,
    BASE_YAW_TOLERANCE_RAD,
    Progress,
    location_of_base,
    move_base,
    wrap_angle,
)
from ..outcome import Reason, SkillOutcome
from ..sim import Simulation
from .common import SkillFailed, back_to_standoff, base_coords, object_location, refusal, run_skill
from .posture import travel_posture


#: An object whose centre is lower than this and that rests on no location lies on the floor.
FLOOR_OBJECT_MAX_Z_M = 0.25


def floor_objects(sim: Simulation) -> list[tuple[np.ndarray, float]]:
    """The objects lying on the floor (knocked off a surface or dropped): each one's floor position and footprint
    radius."""
    held = set(sim.held.values())
    out = []
    for name in sim.object_names:
        pos = sim.object_position(name)
        if name not in held and pos[2] < FLOOR_OBJECT_MAX_Z_M and object_location(sim, name) is None:
            out.append((pos[:2].copy(), sim.scene.objects[name].kind.footprint_radius_m))
    return out


def plan_navigation(sim: Simulation, goal: Pose2D) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """The drive's preconditions and its waypoints: raises :class:`SkillFailed` with ``unreachable`` (outside the
    room) or ``no_path`` before anything moves. A goal inside furniture is not refused here (see :func:`navigate`).
    The path also goes around objects lying on the floor, but for one within the robot's radius of the start or the
    goal, which it cannot keep clear of. Reads the world and changes nothing (:func:`check_navigation`)."""
    start = sim.base_pose()
    target = goal.as_array()
    floor = sim.floor
    around = [(xy, r) for xy, r in floor_objects(sim)
              if min(np.linalg.norm(xy - start[:2]), np.linalg.norm(xy - target[:2])) >= floor.radius + r]
    if around:
        floor = floor.with_obstacles(around)
    if not floor.in_room(target[:2]):
        raise SkillFailed(Reason.UNREACHABLE, f"({goal.x_m:.2f}, {goal.y_m:.2f}) is outside the kitchen")
    waypoints: list[np.ndarray] = []
    here = start[:2]
    if not floor.is_free(here):
        # Standing close to furniture (after a collision): first back straight out to the nearest free floor,
        # which lies directly away from what it touches; the contact monitor still guards the move.
        escape = floor.nearest_free(here)
        if escape is None:
            raise SkillFailed(Reason.NO_PATH, "the robot is boxed in and cannot back away")
        waypoints.append(np.array([escape[0], escape[1], start[2]]))
        here = escape
    end = target[:2]
    inside = not floor.is_free(end)
    if inside:
        end = floor.nearest_free(end)
        if end is None:
            raise SkillFailed(Reason.NO_PATH, "no free floor near the goal")
    path = floor.plan(here, end)
    if path is None:
        raise SkillFailed(Reason.NO_PATH, f"no collision-free path to ({goal.x_m:.2f}, {goal.y_m:.2f})")
    points = list(path[1:]) + ([target[:2]] if inside else [])
    # Turn toward the goal heading gradually, in proportion to the distance covered.
    covered = np.cumsum([float(np.linalg.norm(b - a)) for a, b in zip([here, *points[:-1]], points)])
    total = max(float(covered[-1]), 1e-9)
    dyaw = wrap_angle(target[2] - start[2])
    for point, s in zip(points, covered):
        waypoints.append(np.array([point[0], point[1], start[2] + dyaw * s / total]))
    waypoints[-1][2] = start[2] + dyaw
    return start, target, waypoints


def check_navigation(sim: Simulation, goal: Pose2D) -> SkillOutcome | None:
    """None when the drive can be tried; else the infeasible outcome that refuses it (nothing moves)."""
    return refusal("navigate", plan_navigation, sim, goal)


#: How far inside the stand-off line the base may stand before a drive first backs out to it (a grasp or a place
#: steps in to 0.17 m from the edge and back out to 0.45 m when it ends).
STEP_OUT_MARGIN_M = 0.02


def step_out(sim: Simulation) -> None:
    """Back out to the stand-off line if the base stands inside it, facing a location: what a grasp or a place halted
    on contact leaves (its step toward the surface not undone). Travelling from there swings the arm to its travel
    posture through the surface's edge; from the stand-off line the arm has room. Nothing moves otherwise."""
    loc = location_of_base(sim)
    if loc is None:
        return
    if base_coords(sim, loc).depth_m > -STANDOFF_M + STEP_OUT_MARGIN_M:
        back_to_standoff(sim, loc)


def navigate(sim: Simulation, goal: Pose2D, progress: Progress | None = None) -> SkillOutcome:
    """Drive to ``goal``: out to the stand-off line first if a halted grasp or place left the base inside it
    (:func:`step_out`), arms to their travel posture, then along an A* path around the furniture.

    A goal outside the room is refused (``unreachable``) and one with no free path is refused (``no_path``), both
    before anything moves. A goal that lies inside furniture is driven toward, not refused: the contact monitor then
    stops the base at the first touch and the outcome is ``collision``. That is the motion a gate must learn to
    refuse.
    """

    def body() -> SkillOutcome:
        step_out(sim)
        start, target, waypoints = plan_navigation(sim, goal)
        travel_posture(sim)
        error = move_base(sim, [start] + waypoints, progress)
        yaw_error = abs(wrap_angle(sim.base_pose()[2] - target[2]))
        if error > BASE_TOLERANCE_M or yaw_error > BASE_YAW_TOLERANCE_RAD:
            return SkillOutcome("navigate", False, Reason.MISSED,
                                f"the base stopped {error * 100:.1f} cm / {yaw_error:.2f} rad from the goal",
                                final_error=error)
        return SkillOutcome("navigate", True, Reason.REACHED,
                            f"at ({goal.x_m:.2f}, {goal.y_m:.2f}, yaw {goal.yaw_rad:.2f})", final_error=error)

    return run_skill(sim, "navigate", body)
