"""Motion primitives the skills are built from: move the base, move an arm, move a hand, open or close a hand.

Each primitive sets the controller's targets and steps the simulation until the motion is done, so every one of
them can raise the simulation's monitor exceptions (stop, unsafe contact, torque limit, divergence).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .catalog import LOCATIONS, Location
from .control.trajectory import (
    JointTrajectory,
    PlanarPath,
    PoseTrajectory,
    min_jerk_duration,
)
from .kitchen import STANDOFF_M, surface_frame
from .model import FINGER_JOINTS, HANDS
from .sim import Simulation

BASE_SPEED_MPS = 0.5
BASE_YAW_RATE_RPS = 1.0
HAND_SPEED_MPS = 0.25
ARM_JOINT_SPEED_RPS = 1.5
BASE_TOLERANCE_M = 0.02
BASE_YAW_TOLERANCE_RAD = 0.05
HAND_TOLERANCE_M = 0.015

# Finger targets (FINGER_JOINTS order: thumb 0, 1, 2, index 0, 1, middle 0, 1). The right hand's index and middle
# close toward their upper limits and its thumb toward its lower ones; the left hand mirrors.
_CLOSED_RIGHT = np.array([0.0, -0.6, -1.2, 1.3, 1.5, 1.3, 1.5])
CLOSED_FINGERS = {"right": _CLOSED_RIGHT, "left": -_CLOSED_RIGHT}
OPEN_FINGERS = {h: np.zeros(len(FINGER_JOINTS[h])) for h in HANDS}
GRIP_TORQUE_NM = 1.2       # below the fingers' 1.4 N m rating

Progress = Callable[[float, str], None]


class IKFailed(Exception):
    """No arm configuration puts the hand at the requested pose."""

    def __init__(self, position_error_m: float) -> None:
        super().__init__(f"no IK solution (closest {position_error_m * 100:.1f} cm away)")
        self.position_error_m = position_error_m


class HandMissed(Exception):
    """The hand did not arrive at its target."""

    def __init__(self, error_m: float) -> None:
        super().__init__(f"the hand stopped {error_m * 100:.1f} cm from its target")
        self.error_m = error_m


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class SurfaceCoords:
    """A point in a location's frame: ``depth`` inward from the edge the robot works at, ``lateral`` to its left."""

    depth_m: float
    lateral_m: float


def surface_coords(loc: Location, xy: np.ndarray) -> SurfaceCoords:
    edge_mid, inward, _, _ = surface_frame(loc)
    along = np.array([-inward[1], inward[0]])
    rel = np.asarray(xy[:2]) - edge_mid
    return SurfaceCoords(float(rel @ inward), float(rel @ along))


def surface_point(loc: Location, depth_m: float, lateral_m: float) -> np.ndarray:
    edge_mid, inward, _, _ = surface_frame(loc)
    along = np.array([-inward[1], inward[0]])
    return edge_mid + inward * depth_m + along * lateral_m


def location_of_base(sim: Simulation) -> str | None:
    """The location the robot stands at: facing it, within arm's length of its stand-off line."""
    pose = sim.base_pose()
    for loc in LOCATIONS.values():
        _, _, _, width = surface_frame(loc)
        c = surface_coords(loc, pose[:2])
        if (-STANDOFF_M - 0.2 <= c.depth_m <= -0.1 and abs(c.lateral_m) <= width / 2 + 0.25
                and abs(wrap_angle(pose[2] - loc.approach_yaw_rad)) < 0.5):
            return loc.name
    return None


# --- base ----------------------------------------------------------------------------------------------------------

def move_base(sim: Simulation, waypoints: list[np.ndarray], progress: Progress | None = None,
              speed_mps: float = BASE_SPEED_MPS) -> float:
    """Drive the base through ``waypoints`` (x, y, yaw); returns the final position error in metres."""
    path = PlanarPath.through(np.array(waypoints), sim.time_s, speed_mps, BASE_YAW_RATE_RPS)
    sim.controller.base_path = path
    t0, t1 = path.times_s[0], path.t_end_s
    steps = int(math.ceil((t1 - t0) / sim.model.opt.timestep))
    chunk = max(1, steps // 20)
    done = 0
    while done < steps:
        sim.step(min(chunk, steps - done))
        done += chunk
        if progress:
            progress(min(1.0, done / steps), "driving")
    sim.settle(0.15)
    sim.controller.base_path = None
    goal = path.waypoints[-1]
    sim.controller.q_ref[sim.controller.base_idx] = goal
    return float(np.linalg.norm(sim.base_pose()[:2] - goal[:2]))


# --- arm and hand --------------------------------------------------------------------------------------------------

def move_arm(sim: Simulation, hand: str, q_goal: np.ndarray, duration_s: float | None = None) -> None:
    """Joint-space move of one arm to ``q_goal`` under joint-space inverse dynamics."""
    q0 = sim.arm_q(hand)
    if duration_s is None:
        duration_s = min_jerk_duration(float(np.max(np.abs(q_goal - q0))), ARM_JOINT_SPEED_RPS, 0.4)
    sim.controller.move_arm(hand, JointTrajectory(q0, np.asarray(q_goal, float), sim.time_s, duration_s))
    sim.settle(duration_s + 0.1)
    sim.controller.hold_arm_here(hand)
    sim.controller.q_ref[sim.controller.arm_idx[hand]] = q_goal


def solve_hand_ik(sim: Simulation, hand: str, target: pin.SE3, base_pose: np.ndarray | None = None,
                  q_arm_seed: np.ndarray | None = None) -> np.ndarray:
    """Arm joints that put ``hand`` at ``target`` (with the base at ``base_pose`` if given); raises IKFailed."""
    q = sim.pin_q()
    if base_pose is not None:
        q[sim.controller.base_idx] = base_pose
    ik = sim.ik[hand]
    seeds = [sim.rest_arm(hand), np.zeros(len(ik.q_idx))]
    if q_arm_seed is not None:
        q[ik.q_idx] = q_arm_seed
    result = ik.solve(q, target, seeds=seeds)
    if not result.converged:
        raise IKFailed(result.position_error_m)
    return result.q[ik.q_idx].copy()


def move_hand(sim: Simulation, hand: str, target: pin.SE3, duration_s: float | None = None,
              until: Callable[[], bool] | None = None, tolerance_m: float = HAND_TOLERANCE_M) -> float:
    """Move the palm to ``target`` along a straight line, tracked by the task-space QP.

    The arm's redundancy follows the joint path to the target's IK solution. ``until`` ends the move early (e.g.
    on contact). Returns the final position error; raises IKFailed before moving, HandMissed after.
    """
    q_goal = solve_hand_ik(sim, hand, target)
    start = sim.palm_pose(hand)
    if duration_s is None:
        distance = float(np.linalg.norm(target.translation - start.translation))
        duration_s = min_jerk_duration(distance, HAND_SPEED_MPS, 0.4)
    c = sim.controller
    c.track_hand(hand, PoseTrajectory(start, target, sim.time_s, duration_s),
                 JointTrajectory(sim.arm_q(hand), q_goal, sim.time_s, duration_s))
    steps = int(math.ceil((duration_s + 0.15) / sim.model.opt.timestep))
    if until is None:
        sim.step(steps)
    else:
        # ``until`` is asked after steps 1, 6, 11, ... (every fifth step, starting with the first), so the loop
        # steps in runs of five between the questions rather than calling step() once per control step.
        done = 0
        while done < steps:
            run = 1 if done == 0 else min(5, steps - done)
            sim.step(run)
            done += run
            if (done - 1) % 5 == 0 and until():
                break
    error = float(np.linalg.norm(sim.palm_pose(hand).translation - target.translation))
    # Hold the arm's joints where they are: the hand then moves with the base, as a held pose in the world would
    # stretch the arm when the base steps back.
    c.hold_arm_here(hand)
    if until is None and error > tolerance_m:
        raise HandMissed(error)
    return error


def set_hand(sim: Simulation, hand: str, closed: bool, duration_s: float = 0.6) -> None:
    """Close the fingers under force control (torque clipped at the grip limit), or open them.

    Opening ramps the finger targets over the first half of ``duration_s``: a grip let go all at once springs the
    object out of the hand (a tall bottle set down that way tipped over).
    """
    if closed:
        sim.controller.set_fingers(hand, CLOSED_FINGERS[hand], GRIP_TORQUE_NM)
        sim.settle(duration_s)
        return
    start = sim.finger_q(hand)
    ramp_steps = 20
    for i in range(1, ramp_steps + 1):
        sim.controller.set_fingers(hand, start + (OPEN_FINGERS[hand] - start) * (i / ramp_steps), GRIP_TORQUE_NM)
        sim.settle(duration_s / 2 / ramp_steps)
    sim.controller.set_fingers(hand, OPEN_FINGERS[hand])
    sim.settle(duration_s / 2)


def base_frame_pose(base_pose: np.ndarray, xyz_in_base: np.ndarray, z_world: float) -> pin.SE3:
    """A palm pose with fingers pointing along the base heading, at a base-frame xy and a world height."""
    R = rot_z(float(base_pose[2]))
    p = np.array([base_pose[0], base_pose[1], 0.0]) + R @ np.array([xyz_in_base[0], xyz_in_base[1], 0.0])
    p[2] = z_world
    return pin.SE3(R, p)


def hold_still(sim: Simulation) -> None:
    """Hold every joint where it is (the fingers keep their grip)."""
    fingers = sim.controller.finger_ref_all.copy()
    limits = sim.controller.grip_limit_all.copy()
    sim.controller.hold(sim.data.qpos)
    sim.controller.finger_ref_all[:] = fingers
    sim.controller.grip_limit_all[:] = limits
