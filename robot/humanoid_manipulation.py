"""Grasp and place on the floating G1, standing on the contact QP.

The same geometry as the planar body's skills (``skills/grasp.py``): the palm's grasp pose from the object's kind,
the stand-off line in front of the object, the approach from behind it. What differs is how the body gets there:
the robot walks to the stand-off pose, steps in toward the surface on the policy, raises the arm beside the body
and then over the surface by IK and the QP's posture task (a straight joint path from the hanging arm sweeps the
hand through the table's edge), and reaches, closes and lifts with the QP's hand task while the QP keeps the CoM
over the soles. Success is physical, as on the planar body: two hand links touch the object and it rose with the
hand; a placed object rests on the surface, out of the hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .catalog import LOCATIONS
from .humanoid import FloatingRobot
from .outcome import Reason
from .kitchen import standoff_pose, surface_frame
from .model import FINGER_JOINTS, HANDS
from .motion import (
    CLOSED_FINGERS,
    GRIP_TORQUE_NM,
    OPEN_FINGERS,
    base_frame_pose,
    rot_z,
    surface_coords,
    surface_point,
)
from .skills.grasp import APPROACH_M, LIFT_M, READY_HEIGHT_M, READY_IN_BASE_M, grasp_base_lateral, palm_offset, side
from .skills.place import spot_is_clear, spot_laterals, surface_neighbours
from .scene import NOMINAL_OBJECT_IN_BASE_M
from .skills.posture import CARRY_HEIGHT_M, CARRY_IN_BASE_M

STEP_IN_M = 0.22          # from the surface's edge, where the pelvis stands to work (the planar body: 0.17)
STEP_IN_TOLERANCE_M = 0.05
BIN_DROP_HEIGHT_M = 0.85
MAX_EXTRA_REACH_M = 0.06  # how much further than its usual grasp the hand reaches in to set an object down
BESIDE_IN_BASE_M = 0.30   # the arm first rises beside the body, this far out to the side
#: A set-down lets go with the fingers open and the thumb's middle joint swung out past its open zero, the other way
#: from where it closes. Opened only to zero, the thumb kept touching the 7 cm sponge, which the withdrawing hand
#: dragged along the user's tray (SayCan tasks 3, 28).
RELEASE_THUMB_RAD = 0.6


def _release_fingers(hand: str) -> np.ndarray:
    target = OPEN_FINGERS[hand].copy()
    i = FINGER_JOINTS[hand].index(f"{hand}_hand_thumb_1_joint")
    target[i] = -np.sign(CLOSED_FINGERS[hand][i]) * RELEASE_THUMB_RAD
    return target


RELEASE_FINGERS = {h: _release_fingers(h) for h in HANDS}


@dataclass
class ManipulationResult:
    success: bool
    message: str
    rise_m: float = 0.0
    reason: Reason | None = None     # the tools' reason for how it ended (None: GRASPED or PLACED on success)


def _in_base(robot: FloatingRobot, xy: np.ndarray | list[float], z: float) -> np.ndarray:
    """A world point at a pelvis-frame xy and a world height (the planar skills' ``base_frame_pose``)."""
    return base_frame_pose(robot.base_pose(), np.asarray(xy, dtype=float), z).translation.copy()


def _fingers(robot: FloatingRobot, hand: str, target: np.ndarray, grip_nm: float | None) -> None:
    bal = robot.balance
    n = len(FINGER_JOINTS[hand])
    sl = slice(HANDS.index(hand) * n, (HANDS.index(hand) + 1) * n)
    bal.finger_ref[sl] = target
    rated = robot.effort[bal.finger_idx[sl] - 6]
    bal.grip_limit[sl] = rated if grip_nm is None else np.minimum(rated, grip_nm)


def _raise_over(robot: FloatingRobot, hand: str, surface_height_m: float, yaw: float) -> None:
    """The arm up beside the body, then forward over the surface, both at READY_HEIGHT_M above it."""
    R = rot_z(yaw)
    z = surface_height_m + READY_HEIGHT_M
    for xy in ([0.0, -side(hand) * BESIDE_IN_BASE_M], [READY_IN_BASE_M, -side(hand) * 0.2]):
        robot.move_arm(hand, robot.solve_arm(hand, _in_base(robot, xy, z), R))


def _clear_of(robot: FloatingRobot, hand: str, surface_height_m: float, yaw: float) -> None:
    """An empty hand's way out after a set-down, :func:`_raise_over` backwards: straight up to READY_HEIGHT_M above
    the surface, then beside the body. The walk that follows hands a free arm to the policy, which swings it from
    wherever it is to its own pose: from over the surface, the arm swept the table and dragged the sponge just set
    down off it (SayCan task 22). An arm the IK cannot take there stays where it is."""
    R = rot_z(yaw)
    z = surface_height_m + READY_HEIGHT_M
    here = robot.balance.data.oMf[robot.balance.palm_ids[hand]].translation
    try:
        beside = robot.solve_arm(hand, _in_base(robot, [0.0, -side(hand) * BESIDE_IN_BASE_M], z), R)
    except ValueError:
        return
    robot.reach(hand, np.array([here[0], here[1], max(float(here[2]), z)]), R, duration_s=0.8)
    robot.move_arm(hand, beside)


def grasp(robot: FloatingRobot, obj: str, hand: str = "right", where: str | None = None) -> ManipulationResult:
    """Pick ``obj`` up from the surface it rests on (``where``; None: where the scene put it), from wherever the
    robot stands."""
    loc = LOCATIONS[where or robot.scene.objects[obj].location]
    d, m = robot.data, robot.model
    body = m.body(obj).id
    lateral = grasp_base_lateral(hand, surface_coords(loc, d.xpos[body]).lateral_m)
    robot.walk_to(standoff_pose(loc, lateral))
    step_in(robot, loc, lateral)
    _raise_over(robot, hand, loc.height_m, loc.approach_yaw_rad)
    R = rot_z(loc.approach_yaw_rad)
    pos = d.xpos[body].copy()
    grasp_p = np.array([pos[0], pos[1], max(pos[2], loc.height_m + 0.048)]) - R @ palm_offset(
        robot.scene.objects[obj].kind, hand)
    robot.reach(hand, grasp_p - R @ np.array([APPROACH_M, 0.0, 0.0]), R)
    robot.reach(hand, grasp_p, R, duration_s=1.0)
    _fingers(robot, hand, CLOSED_FINGERS[hand], GRIP_TORQUE_NM)
    robot.settle(0.7)
    if len(robot.hand_contacts(hand, obj)) < 2:
        return ManipulationResult(False, f"the fingers closed without holding {obj}", reason=Reason.NOT_HELD)
    z0 = float(d.xpos[body][2])
    robot.reach(hand, grasp_p + np.array([0.0, 0.0, LIFT_M]), R, duration_s=0.8)
    robot.settle(0.3)
    rise = float(d.xpos[body][2]) - z0
    if rise < 0.5 * LIFT_M or len(robot.hand_contacts(hand, obj)) < 2:
        return ManipulationResult(False, f"{obj} slipped out of the {hand} hand", rise, Reason.SLIPPED)
    robot.held[hand] = obj
    return ManipulationResult(True, f"holding {obj} in the {hand} hand", rise)


def carry_posture(robot: FloatingRobot, hand: str) -> None:
    """The arm to the planar body's carry pose (in front of the chest, above every surface) by IK. A walk then holds
    this arm there (with gravity compensation) and leaves the other to the policy."""
    robot.move_arm(hand, robot.solve_arm(hand, _in_base(robot, CARRY_IN_BASE_M[hand], CARRY_HEIGHT_M),
                                         rot_z(float(robot.base_pose()[2]))))


def place_lateral(robot: FloatingRobot, where: str, hand: str, obj: str) -> float:
    """Where along the surface ``where`` the pelvis stands to set ``obj`` down from ``hand``: in front of the
    stand-off pose (0) unless an object already there stands where ``obj`` would go down (the set-down spot,
    ``place_spot``, is where the hand holds an object it grasps); then the nearest place along the surface whose spot
    is clear (the planar place's test, ``skills/place.py`` ``spot_is_clear``), or 0 if none is. (Set down on a
    crowded surface, the user's tray, at the spot with the most room between the footprints, task 27's water bottle
    fell off the tray's edge; at 0 it stands on the apple already there.)"""
    loc = LOCATIONS[where]
    if loc.is_bin:
        return 0.0
    others = surface_neighbours(robot, where, obj)
    if not others:
        return 0.0
    _, _, depth, _ = surface_frame(loc)
    r = robot.scene.objects[obj].kind.footprint_radius_m
    margin = r + 0.02                                         # as place_spot keeps the spot in from the edges
    spot_depth = float(np.clip(NOMINAL_OBJECT_IN_BASE_M[0] - STEP_IN_M, margin, depth - margin))
    offset = side(hand) * NOMINAL_OBJECT_IN_BASE_M[1]        # the spot's lateral less the pelvis's
    for lateral in spot_laterals(loc, r, offset):
        if spot_is_clear(surface_point(loc, spot_depth, float(lateral)), r, others):
            return float(lateral) - offset
    return 0.0


def carry_to(robot: FloatingRobot, where: str, hand: str, lateral_m: float = 0.0) -> bool:
    """Walk to the surface ``where`` with what ``hand`` holds at the carry posture, ``lateral_m`` along it from the
    stand-off pose (:func:`place_lateral`), raise it over the surface's height and step in; False if the walk did
    not arrive at the location."""
    loc = LOCATIONS[where]
    carry_posture(robot, hand)
    if not robot.walk_to(standoff_pose(loc, lateral_m)).reached:
        return False
    # Over the bin's rim the hand holds the object high, to let it fall clear of the rim.
    height = max(loc.height_m + READY_HEIGHT_M, BIN_DROP_HEIGHT_M) if loc.is_bin else loc.height_m + READY_HEIGHT_M
    ready = _in_base(robot, [READY_IN_BASE_M, -side(hand) * 0.2], height)
    robot.move_arm(hand, robot.solve_arm(hand, ready, rot_z(float(robot.base_pose()[2]))))
    step_in(robot, loc, lateral_m)   # short of the tolerance, the place's own reach decides (place_spot)
    return True


def step_in(robot: FloatingRobot, loc, lateral_m: float) -> bool:
    """Step straight in to STEP_IN_M from the surface's edge."""
    return robot.walk_to(standoff_pose(loc, lateral_m, STEP_IN_M), direct=True, tolerance_m=STEP_IN_TOLERANCE_M,
                         attempts=3).reached


def place_spot(robot: FloatingRobot, hand: str, loc, footprint_m: float) -> np.ndarray | None:
    """Where on the surface the held object goes down: where the hand holds an object it grasps
    (``NOMINAL_OBJECT_IN_BASE_M`` in the pelvis frame, within the arm's easy reach), moved inside the surface by the
    object's footprint; None when that takes the hand more than MAX_EXTRA_REACH_M further (the robot stands too far
    back)."""
    spot = _in_base(robot, NOMINAL_OBJECT_IN_BASE_M * np.array([1.0, side(hand)]), 0.0)[:2]
    _, _, depth, width = surface_frame(loc)
    at = surface_coords(loc, spot)
    margin = footprint_m + 0.02
    if at.depth_m < margin - MAX_EXTRA_REACH_M:
        return None
    return surface_point(loc, float(np.clip(at.depth_m, margin, depth - margin)),
                         float(np.clip(at.lateral_m, -width / 2 + margin, width / 2 - margin)))


def _slipped(robot: FloatingRobot, obj: str, hand: str) -> ManipulationResult:
    """The carried object left the hand on the way (the set-down's reach would follow a hand that holds nothing)."""
    robot.held[hand] = None
    return ManipulationResult(False, f"{obj} slipped out of the {hand} hand on the way", reason=Reason.SLIPPED)


#: A held object tilted in the hand by more than UPRIGHT_TILT_DEG, and less than MAX_UPRIGHT_TILT_DEG (beyond, it
#: lies in the hand on its side), is turned upright (the palm turned by its tilt) before it goes down. Below 8
#: degrees a hold settles by itself: turning a 3.3 degree hold upright, the thin energy bar stood on its end at 0.7
#: degrees and toppled off the user's tray, where set down untouched it settled upright.
MAX_UPRIGHT_TILT_DEG = 45.0
UPRIGHT_TILT_DEG = 8.0


def standing_axis(robot: FloatingRobot, obj: str) -> np.ndarray | None:
    """The world direction of the axis of ``obj`` that points up when it stands on a face: a cylinder's axis, the
    box axis nearest the vertical (either way along it), oriented upward; None for a sphere, which stands any way."""
    shape = robot.scene.objects[obj].kind.shape
    if shape == "sphere":
        return None
    R = robot.data.xmat[robot.model.body(obj).id].reshape(3, 3)
    i = 2 if shape == "cylinder" else int(np.argmax(np.abs(R[2])))
    axis = R[:, i].copy()
    return axis if axis[2] >= 0 else -axis


def tilt_deg(axis: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(axis[2], -1.0, 1.0))))


def _uprighting(axis: np.ndarray) -> np.ndarray:
    """The rotation that turns ``axis`` (a unit vector) onto the vertical, about their common normal."""
    v = np.cross(axis, [0.0, 0.0, 1.0])
    s, c = float(np.linalg.norm(v)), float(axis[2])
    if s < 1e-9:
        return np.eye(3)
    k = v / s
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


class _SetDownGuard:
    """A set-down's guard: true once the held ``obj`` or a link of ``hand`` touches anything but the robot and the
    object: the surface, or an object already standing where this one goes down."""

    def __init__(self, robot: FloatingRobot, hand: str, obj: str) -> None:
        self.data = robot.data
        self.moving = robot.hand_geom[hand].copy()
        self.ours = robot.robot_geom.copy()
        self.moving[robot.object_geom[obj]] = self.ours[robot.object_geom[obj]] = True
        self.touched = False

    def __call__(self) -> bool:
        pairs = self.data.contact.geom[: self.data.ncon]
        a, b = pairs[:, 0], pairs[:, 1]
        self.touched = bool(((self.moving[a] & ~self.ours[b]) | (self.moving[b] & ~self.ours[a])).any())
        return self.touched


def place(robot: FloatingRobot, obj: str, where: str, hand: str = "right") -> ManipulationResult:
    """Set the held ``obj`` down on ``where``, the surface the robot stands at with the hand over it, open the hand
    and withdraw it."""
    d, m = robot.data, robot.model
    body = m.body(obj).id
    palm = robot.balance.data.oMf[robot.balance.palm_ids[hand]]
    kind = robot.scene.objects[obj].kind
    loc = LOCATIONS[where]
    R = palm.rotation.copy()
    back = R @ np.array([APPROACH_M, 0.0, 0.0])     # the hand withdraws the way it reached in
    if not robot.hand_contacts(hand, obj):
        return _slipped(robot, obj, hand)
    spot = place_spot(robot, hand, loc, kind.footprint_radius_m)
    if spot is None:
        return ManipulationResult(False, f"the robot stands too far from the {where} to set {obj} down on it",
                                  reason=Reason.MISSED)
    # Over the spot first (the raised arm holds the object short of the edge), then down onto the surface. An object
    # that sits tilted in the hand (a can grasped off-centre, or shifted on the way: 16-18 degrees after some carries)
    # is turned upright on the way there, the palm turned by the object's tilt about the palm: set down tilted, it
    # met the surface on its rim and fell over once let go.
    held = d.xpos[body] - palm.translation
    axis = standing_axis(robot, obj)
    if axis is not None and UPRIGHT_TILT_DEG < tilt_deg(axis) < MAX_UPRIGHT_TILT_DEG:
        turn = _uprighting(axis)
        R = turn @ R
        held_after = turn @ held
    else:
        held_after = held
    over = palm.translation + held - held_after + np.array([spot[0] - d.xpos[body][0], spot[1] - d.xpos[body][1],
                                                            0.0])
    robot.reach(hand, over, R, duration_s=1.0)
    down = robot.balance.data.oMf[robot.balance.palm_ids[hand]].translation.copy()
    down[2] -= float(d.xpos[body][2]) - (loc.height_m + kind.half_height_m) - 0.005
    # Down until the object, or a finger wrapped below it, touches the surface (or an object already there):
    # pressing on, the hand task (its integral action winding up against what it pressed on) pushed the body back
    # off its feet (the two-handed places at the user that fell).
    guard = _SetDownGuard(robot, hand, obj)
    robot.reach(hand, down, R, duration_s=1.2, until=guard)
    if guard.touched:                       # the hand withdraws from where it stopped
        down = robot.balance.data.oMf[robot.balance.palm_ids[hand]].translation.copy()
    _fingers(robot, hand, RELEASE_FINGERS[hand], GRIP_TORQUE_NM)
    robot.settle(0.6)
    _fingers(robot, hand, RELEASE_FINGERS[hand], None)
    robot.reach(hand, down - back, R, duration_s=1.0)
    _fingers(robot, hand, OPEN_FINGERS[hand], None)   # the thumb back: every grasp starts from the open hand
    robot.settle(0.5)
    if robot.hand_contacts(hand, obj):
        return ManipulationResult(False, f"{obj} is still in the {hand} hand", reason=Reason.NOT_PLACED)
    robot.held[hand] = None
    _clear_of(robot, hand, loc.height_m, loc.approach_yaw_rad)
    resting = abs(float(d.xpos[body][2]) - (loc.height_m + kind.half_height_m)) < 0.02
    return ManipulationResult(resting, f"{obj} {'rests' if resting else 'does not rest'} on the {where}",
                              reason=None if resting else Reason.NOT_PLACED)


def drop_in(robot: FloatingRobot, obj: str, where: str, hand: str = "right") -> ManipulationResult:
    """Let the held ``obj`` go over the opening of the bin ``where`` and withdraw the hand; success is the object
    inside the bin, below its rim."""
    d, m = robot.data, robot.model
    body = m.body(obj).id
    loc = LOCATIONS[where]
    palm = robot.balance.data.oMf[robot.balance.palm_ids[hand]]
    R = palm.rotation.copy()
    if not robot.hand_contacts(hand, obj):
        return _slipped(robot, obj, hand)
    spot = place_spot(robot, hand, loc, robot.scene.objects[obj].kind.footprint_radius_m)
    if spot is None:
        return ManipulationResult(False, f"the robot stands too far from the {where} to drop {obj} in",
                                  reason=Reason.MISSED)
    # The robot faces the bin's corner (it is approached on the diagonal): off the diagonal, near the corner, a drop
    # lands on the rim. Over the diagonal instead, as deep as the spot.
    spot = surface_point(loc, surface_coords(loc, spot).depth_m, 0.0)
    over = palm.translation + np.array([spot[0] - d.xpos[body][0], spot[1] - d.xpos[body][1], 0.0])
    robot.reach(hand, over, R, duration_s=1.0)
    _fingers(robot, hand, OPEN_FINGERS[hand], None)
    robot.settle(0.8)
    robot.held[hand] = None
    robot.reach(hand, over - R @ np.array([APPROACH_M, 0.0, 0.0]), R, duration_s=0.8)
    robot.settle(0.5)
    pos = d.xpos[body]
    hx, hy = loc.half_extents_m
    inside = (abs(pos[0] - loc.center_xy_m[0]) < hx and abs(pos[1] - loc.center_xy_m[1]) < hy
              and pos[2] < loc.height_m)
    return ManipulationResult(bool(inside), f"{obj} {'is' if inside else 'is not'} in the {where}",
                              reason=None if inside else Reason.NOT_PLACED)
