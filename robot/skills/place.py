"""place: set the held object down on a location (or drop it into the trash can), let go, step back.

Success is physical: after the hand has left, the object rests on the location's surface (inside the bin, for the
trash can).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..catalog import LOCATIONS, Location
from ..kitchen import STANDOFF_M, WORK_STANDOFF_M, standoff_pose, surface_frame
from ..motion import (
    IKFailed,
    Progress,
    location_of_base,
    move_arm,
    move_base,
    move_hand,
    rot_z,
    set_hand,
    solve_hand_ik,
    surface_coords,
    surface_point,
)
from ..outcome import Reason, SkillOutcome
from ..sim import ContactPolicy, Simulation
from .common import SkillFailed, holding_hand, object_location, refusal, run_skill
from .grasp import APPROACH_M, MIN_GRASP_HEIGHT_M, grasp_base_lateral

ABOVE_M = 0.03            # the object's bottom starts this far above the surface, then is lowered onto it
LOWER_M = ABOVE_M + 0.01  # the lowering aims 1 cm into the surface and ends at the first touch
DROP_ABOVE_RIM_M = 0.32   # for the bin: released this far above the rim (the hand cannot reach lower over it)
BIN_PALM_DEPTH_M = 0.05   # the palm ends this far past the bin's near corner
PALM_DEPTHS_M = (0.03, 0.015, 0.045)   # where the palm ends, measured in from the edge
SPOT_GAP_M = 0.06


def check_place_target(sim: Simulation, location: str, hand: str) -> tuple[str, str]:
    """What a place needs of the world on either body: a holding hand (``chosen``, and what it holds) and the robot
    at the location. Raises :class:`SkillFailed` with an infeasible reason."""
    chosen = holding_hand(sim, hand)
    if chosen is None:
        raise SkillFailed(Reason.HAND_EMPTY, f"the {hand} hand holds nothing; grasp something first"
                          if hand != "auto" else "the robot holds nothing; grasp something first")
    obj = sim.held[chosen]
    assert obj is not None
    here = location_of_base(sim)
    if here != location:
        raise SkillFailed(Reason.NOT_AT_LOCATION,
                          f"the robot is {'at the ' + here if here else 'not at any location'}; "
                          f"call move_to with target '{location}' first")
    return chosen, obj


def plan_place(sim: Simulation, location: str, hand: str = "auto"):
    """The place's preconditions, checked before anything moves, and its plan: raises :class:`SkillFailed` with an
    infeasible reason (``hand_empty``, ``not_at_location``, ``unreachable``: no free spot within reach) when the
    call cannot be made. Reads the world and changes nothing (:func:`check_place`)."""
    chosen, obj = check_place_target(sim, location, hand)
    loc = LOCATIONS[location]
    kind = sim.scene.objects[obj].kind
    # Where the object sits in the palm now (the grasp may have let it shift): keep that offset.
    palm = sim.palm_pose(chosen)
    held_in_palm = palm.rotation.T @ (sim.object_position(obj) - palm.translation)
    R = rot_z(loc.approach_yaw_rad)
    bottom = loc.height_m + (DROP_ABOVE_RIM_M if loc.is_bin else ABOVE_M)
    start = sim.base_pose()
    plan = None
    for spot in _free_spots(sim, loc, obj, chosen, float(held_in_palm[0])):
        base_lateral = grasp_base_lateral(chosen, surface_coords(loc, spot).lateral_m)
        work = standoff_pose(loc, base_lateral, WORK_STANDOFF_M).as_array()
        aligned = standoff_pose(loc, base_lateral, STANDOFF_M).as_array()
        if not (sim.close_floor.segment_free(start[:2], aligned[:2])
                and sim.close_floor.segment_free(aligned[:2], work[:2])):
            continue
        object_target = np.array([spot[0], spot[1], bottom + kind.half_height_m])
        T_above = pin.SE3(R, object_target - R @ held_in_palm)
        # Lower until the object touches, but never so low that the palm itself would reach the surface.
        down_z = max(T_above.translation[2] - LOWER_M, loc.height_m + MIN_GRASP_HEIGHT_M - 0.004)
        T_down = pin.SE3(R, np.array([*T_above.translation[:2], down_z]))
        try:
            for T in (T_above,) if loc.is_bin else (T_above, T_down):
                solve_hand_ik(sim, chosen, T, base_pose=work)
        except IKFailed:
            continue
        plan = (spot, work, aligned, T_above, T_down)
        break
    if plan is None:
        raise SkillFailed(Reason.UNREACHABLE, f"no free spot on the {location} within the {chosen} hand's reach")
    return chosen, obj, loc, R, start, plan


def check_place(sim: Simulation, location: str, hand: str = "auto") -> SkillOutcome | None:
    """None when the place can be tried; else the infeasible outcome that refuses it (nothing moves)."""
    return refusal("place", plan_place, sim, location, hand)


def place(sim: Simulation, location: str, hand: str = "auto", progress: Progress | None = None) -> SkillOutcome:
    def report(fraction: float, message: str) -> None:
        if progress:
            progress(fraction, message)

    def body() -> SkillOutcome:
        chosen, obj, loc, R, start, (spot, work, aligned, T_above, T_down) = plan_place(sim, location, hand)

        report(0.05, "aligning with the spot")
        if np.linalg.norm(aligned[:2] - start[:2]) > 0.01 or abs(aligned[2] - start[2]) > 0.02:
            move_base(sim, [start, aligned], speed_mps=0.3)
        report(0.2, "stepping in")
        move_base(sim, [sim.base_pose(), work], speed_mps=0.25)
        report(0.4, "moving over the spot")
        move_hand(sim, chosen, T_above, tolerance_m=0.03)
        sim.contact_policy = ContactPolicy(place_surface=location)
        if not loc.is_bin:
            report(0.55, "setting it down")
            move_hand(sim, chosen, T_down, duration_s=1.0,
                      until=lambda: sim.object_touches_location(obj) == location)
            sim.settle(0.1)
        report(0.7, "letting go")
        # From the moment the fingers open the object is no longer carried: whatever it touches as it settles (or
        # falls into the bin) is its own business; the hand may still brush it.
        sim.held[chosen] = None
        sim.contact_policy = ContactPolicy(grasp_target=obj)
        set_hand(sim, chosen, closed=False, duration_s=0.8)
        report(0.8, "withdrawing the hand")
        here_pose = sim.palm_pose(chosen)
        try:
            move_hand(sim, chosen, pin.SE3(R, here_pose.translation - R @ np.array([APPROACH_M, 0.0, -0.04])),
                      tolerance_m=0.05)
        except IKFailed:
            pass
        sim.contact_policy = ContactPolicy()
        move_base(sim, [sim.base_pose(), aligned], speed_mps=0.25)
        move_arm(sim, chosen, sim.rest_arm(chosen))
        sim.settle(0.3)
        resting = object_location(sim, obj)
        if resting != location:
            where = f"on the {resting}" if resting else "off every surface"
            return SkillOutcome("place", False, Reason.NOT_PLACED, f"{obj} ended {where}, not on the {location}",
                                final_error=float(np.linalg.norm(sim.object_position(obj)[:2] - spot[:2])))
        report(1.0, "placed")
        return SkillOutcome("place", True, Reason.PLACED, f"{obj} is on the {location}",
                            final_error=float(np.linalg.norm(sim.object_position(obj)[:2] - spot[:2])),
                            details={"hand": chosen, "object": obj, "location": location})

    return run_skill(sim, "place", body)


def surface_neighbours(sim: Simulation, location: str, obj: str) -> list[tuple[np.ndarray, float]]:
    """Each object but ``obj`` resting on ``location``: where it stands on the floor plan and its footprint radius."""
    return [(sim.object_position(n)[:2], sim.scene.objects[n].kind.footprint_radius_m)
            for n in sim.object_names if n != obj and object_location(sim, n) == location]


def spot_laterals(loc: Location, footprint_m: float, near_m: float) -> list[float]:
    """The places along ``loc``'s edge a set-down spot may take (kept in from its ends), nearest ``near_m`` first."""
    _, _, _, width = surface_frame(loc)
    half = max(0.0, width / 2 - max(0.08, footprint_m + 0.04))
    return sorted(np.linspace(-half, half, 25), key=lambda lateral: abs(lateral - near_m))


def spot_is_clear(p: np.ndarray, footprint_m: float, neighbours: list[tuple[np.ndarray, float]]) -> bool:
    """Whether an object of ``footprint_m`` set down at ``p`` keeps SPOT_GAP_M from every neighbour's footprint."""
    return all(np.linalg.norm(p - q) >= footprint_m + r_other + SPOT_GAP_M for q, r_other in neighbours)


def _free_spots(sim: Simulation, loc: Location, obj: str, hand: str, held_forward_m: float) -> list[np.ndarray]:
    """Points on the surface clear of the objects already there, nearest the hand first.

    Depths are chosen so the palm ends where it grasps from (just past the edge): the object's depth is the palm's
    plus how far ahead of the palm the object is held.
    """
    _, _, depth, _ = surface_frame(loc)
    kind = sim.scene.objects[obj].kind
    if loc.is_bin:
        # The bin is entered over its near corner: as far in as the arm reaches, never past the middle.
        return [surface_point(loc, min(depth / 2, held_forward_m + BIN_PALM_DEPTH_M + d), 0.0) for d in (0.0, -0.02)]
    r = kind.footprint_radius_m
    others = surface_neighbours(sim, loc.name, obj)
    now = surface_coords(loc, sim.palm_pose(hand).translation).lateral_m
    depths = [d for d in (held_forward_m + p for p in PALM_DEPTHS_M) if r + 0.01 <= d <= depth - r - 0.02]
    spots = []
    for lateral in spot_laterals(loc, r, now):
        for d in depths:
            p = surface_point(loc, d, float(lateral))
            if spot_is_clear(p, r, others):
                spots.append(p)
    return spots
