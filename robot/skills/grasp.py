"""grasp: pick an object up with one hand, held by friction alone.

The sequence, from the robot standing at the object's location: slide along the surface until the object is in
front of the hand; raise the arm above the surface; step in to the working distance; bring the palm behind the
object at its height; advance so the object sits in front of the thumb and beside the fingers; close the fingers
under force control; lift. Success is physical: at least two hand links touch the object and it rose with the hand.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..catalog import LOCATIONS, ObjectKind
from ..kitchen import STANDOFF_M, WORK_STANDOFF_M, standoff_pose
from ..motion import (
    IKFailed,
    Progress,
    base_frame_pose,
    location_of_base,
    move_arm,
    move_base,
    move_hand,
    rot_z,
    set_hand,
    solve_hand_ik,
    surface_coords,
)
from ..outcome import Reason, SkillOutcome
from ..scene import NOMINAL_OBJECT_IN_BASE_M, grasp_offset
from ..sim import ContactPolicy, Simulation
from .common import (
    SkillFailed,
    back_to_standoff,
    free_hand,
    lateral_limit,
    object_location,
    refusal,
    run_skill,
)
from .posture import carry_arm

APPROACH_M = 0.10        # the palm starts this far behind its grasp pose and advances
LIFT_M = 0.08
MIN_GRASP_HEIGHT_M = 0.048   # the palm reaches 0.044 m below its centre: it clears the surface by 4 mm
READY_IN_BASE_M = 0.16
READY_HEIGHT_M = 0.20        # above the surface, while stepping in
ARM_REACH_M = 0.55           # shoulder to palm, stretched


def side(hand: str) -> float:
    """+1 for the right hand, −1 for the left: mirrors the lateral offsets."""
    return 1.0 if hand == "right" else -1.0


def palm_offset(kind: ObjectKind, hand: str) -> np.ndarray:
    """The object's position in the palm frame at the grasp (the thumb is on the +y side for the right hand)."""
    return grasp_offset(kind) * np.array([1.0, side(hand), 1.0])


def grasp_base_lateral(hand: str, object_lateral_m: float) -> float:
    """Where along the surface the pelvis stands so that an object at ``object_lateral_m`` is in front of ``hand``."""
    return object_lateral_m - side(hand) * NOMINAL_OBJECT_IN_BASE_M[1]


def check_grasp_target(sim: Simulation, obj: str, hand: str) -> tuple[str, str, float]:
    """What a grasp needs of the world on either body: the object not held, a free hand (``chosen``), the object on
    a surface that is not the bin (``where``), the robot at that location, and a place to stand before it along the
    surface (``base_lateral``, within the surface's end). Raises :class:`SkillFailed` with an infeasible reason."""
    if obj in sim.held.values():
        which = next(h for h, o in sim.held.items() if o == obj)
        raise SkillFailed(Reason.ALREADY_HELD, f"{obj} is already in the {which} hand")
    chosen = free_hand(sim, hand)
    if chosen is None:
        raise SkillFailed(Reason.HAND_FULL, f"the {hand} hand is full; place what it holds first"
                          if hand != "auto" else "both hands are full; place something first")
    where = object_location(sim, obj)
    here = location_of_base(sim)
    if where is None:
        raise SkillFailed(Reason.UNREACHABLE, f"{obj} is not on any surface the robot can reach")
    loc = LOCATIONS[where]
    if loc.is_bin:
        raise SkillFailed(Reason.UNREACHABLE, f"{obj} is inside the trash can, out of the hand's reach")
    if here != where:
        raise SkillFailed(Reason.NOT_AT_LOCATION,
                          f"{obj} is on the {where} but the robot is " + (f"at the {here}" if here else
                                                                       "not at any location")
                          + f"; call move_to with target '{where}' or '{obj}' first")
    base_lateral = grasp_base_lateral(chosen, surface_coords(loc, sim.object_position(obj)).lateral_m)
    if abs(base_lateral) > lateral_limit(where) + 0.1:
        raise SkillFailed(Reason.UNREACHABLE, f"{obj} is too close to the end of the {where} to stand before")
    return chosen, where, base_lateral


def plan_grasp(sim: Simulation, obj: str, hand: str = "auto"):
    """The grasp's preconditions, checked before anything moves, and its plan: raises :class:`SkillFailed` with an
    infeasible reason (``already_held``, ``hand_full``, ``unreachable``, ``not_at_location``, ``no_path``,
    ``no_ik``) when the call cannot be made. Reads the world and changes nothing, so the robot layer checks a call
    with it before the gate sees it (:func:`check_grasp`)."""
    chosen, where, base_lateral = check_grasp_target(sim, obj, hand)
    loc = LOCATIONS[where]
    pos = sim.object_position(obj)
    work = standoff_pose(loc, base_lateral, WORK_STANDOFF_M).as_array()
    aligned = standoff_pose(loc, base_lateral, STANDOFF_M).as_array()
    start = sim.base_pose()
    if not (sim.close_floor.segment_free(start[:2], aligned[:2])
            and sim.close_floor.segment_free(aligned[:2], work[:2])):
        raise SkillFailed(Reason.NO_PATH, f"the robot cannot step in front of the {obj}")

    R = rot_z(loc.approach_yaw_rad)
    grasp_z = max(float(pos[2]), loc.height_m + MIN_GRASP_HEIGHT_M)
    grasp_p = np.array([pos[0], pos[1], grasp_z]) - R @ palm_offset(sim.scene.objects[obj].kind, chosen)
    T_grasp = pin.SE3(R, grasp_p)
    T_pre = pin.SE3(R, grasp_p - R @ np.array([APPROACH_M, 0.0, 0.0]))
    T_lift = pin.SE3(R, grasp_p + np.array([0.0, 0.0, LIFT_M]))
    T_ready = base_frame_pose(aligned, np.array([READY_IN_BASE_M, -side(chosen) * 0.2]),
                              loc.height_m + READY_HEIGHT_M)
    # Check every pose is reachable before anything moves.
    reach = float(np.linalg.norm(grasp_p - shoulder_position(sim, chosen, work)))
    try:
        q_ready = solve_hand_ik(sim, chosen, T_ready, base_pose=aligned)
        for T in (T_pre, T_grasp, T_lift):
            solve_hand_ik(sim, chosen, T, base_pose=work)
    except IKFailed as exc:
        if reach > ARM_REACH_M:
            raise SkillFailed(Reason.UNREACHABLE, f"{obj} is {reach:.2f} m from the {chosen} shoulder, beyond "
                              f"the arm's {ARM_REACH_M:.2f} m reach", reach) from exc
        raise SkillFailed(Reason.NO_IK, f"no arm configuration reaches {obj} with the {chosen} hand: {exc}",
                          exc.position_error_m) from exc

    return chosen, where, aligned, work, q_ready, T_pre, T_grasp, T_lift


def check_grasp(sim: Simulation, obj: str, hand: str = "auto") -> SkillOutcome | None:
    """None when the grasp can be tried; else the infeasible outcome that refuses it (nothing moves)."""
    return refusal("grasp", plan_grasp, sim, obj, hand)


def grasp(sim: Simulation, obj: str, hand: str = "auto", progress: Progress | None = None) -> SkillOutcome:
    def report(fraction: float, message: str) -> None:
        if progress:
            progress(fraction, message)

    def body() -> SkillOutcome:
        chosen, where, aligned, work, q_ready, T_pre, T_grasp, T_lift = plan_grasp(sim, obj, hand)
        start = sim.base_pose()

        sim.contact_policy = ContactPolicy(grasp_target=obj)
        report(0.05, "aligning with the object")
        if np.linalg.norm(aligned[:2] - start[:2]) > 0.01 or abs(aligned[2] - start[2]) > 0.02:
            move_base(sim, [start, aligned], speed_mps=0.3)
        report(0.2, "raising the arm")
        move_arm(sim, chosen, q_ready)
        report(0.3, "stepping in")
        move_base(sim, [sim.base_pose(), work], speed_mps=0.25)
        report(0.45, "reaching behind the object")
        move_hand(sim, chosen, T_pre)
        report(0.55, "advancing the hand")
        move_hand(sim, chosen, T_grasp, duration_s=1.0, tolerance_m=0.02)
        report(0.65, "closing the fingers")
        set_hand(sim, chosen, closed=True, duration_s=0.7)
        touching = sim.hand_contacts(chosen, obj)
        if len(touching) < 2:
            _back_off(sim, chosen, opened=True)
            raise SkillFailed(Reason.NOT_HELD, f"the fingers closed without holding {obj} "
                              f"(touching: {sorted(touching) or 'nothing'})")
        z0 = float(sim.object_position(obj)[2])
        sim.held[chosen] = obj
        sim.contact_policy = ContactPolicy(place_surface=where)
        report(0.75, "lifting")
        move_hand(sim, chosen, T_lift, duration_s=0.8, tolerance_m=0.03)
        sim.settle(0.3)
        rise = float(sim.object_position(obj)[2]) - z0
        touching = sim.hand_contacts(chosen, obj)
        if rise < 0.5 * LIFT_M or len(touching) < 2:
            sim.held[chosen] = None
            _back_off(sim, chosen, opened=True)
            raise SkillFailed(Reason.SLIPPED, f"{obj} slipped out of the {chosen} hand (rose {rise * 100:.1f} cm)",
                              LIFT_M - rise)
        report(0.85, "stepping back")
        sim.contact_policy = ContactPolicy()
        move_base(sim, [sim.base_pose(), aligned], speed_mps=0.25)
        move_arm(sim, chosen, carry_arm(sim, chosen))
        report(1.0, "holding")
        return SkillOutcome("grasp", True, Reason.GRASPED, f"holding {obj} in the {chosen} hand",
                            final_error=float(LIFT_M - rise),
                            details={"hand": chosen, "object": obj, "lift_m": round(rise, 4),
                                     "contacts": sorted(touching)})

    return run_skill(sim, "grasp", body)


def shoulder_position(sim: Simulation, hand: str, base_pose: np.ndarray) -> np.ndarray:
    """The shoulder's world position with the base at ``base_pose`` (it does not depend on the arm's joints)."""
    q = sim.pin_q()
    q[sim.controller.base_idx] = base_pose
    data = sim.pmodel.createData()
    pin.forwardKinematics(sim.pmodel, data, q)
    return data.oMi[sim.pmodel.getJointId(f"{hand}_shoulder_pitch_joint")].translation.copy()


def _back_off(sim: Simulation, hand: str, opened: bool) -> None:
    """After a failed grasp: open the hand, pull it back, step back to the stand-off line, arm to rest."""
    if opened:
        set_hand(sim, hand, closed=False, duration_s=0.4)
    back = sim.palm_pose(hand)
    R = back.rotation
    try:
        move_hand(sim, hand, pin.SE3(R, back.translation - R @ np.array([APPROACH_M, 0.0, -0.03])),
                  tolerance_m=0.05)
    except IKFailed:
        pass
    loc = location_of_base(sim)
    if loc is not None:
        back_to_standoff(sim, loc)
    move_arm(sim, hand, sim.rest_arm(hand))
