"""place: set the held object down on a location (or drop it into the trash can), let go, step back.

Success is physical: after the hand has left, the object rests on the location's surface (inside the bin, for the
trash can).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..catalog import LOCATIONS, Location
from ..kitchen import STANDOFF_M, WORK_STANDOFF_M, standoff_pose, surface_frame
from ..motion import (IKFailed, Progress, location_of_base, move_arm, move_base, move_hand, rot_z, set_hand,
                      solve_hand_ik, surface_coords, surface_point)
from ..outcome import Reason, SkillOutcome
from ..sim import ContactPolicy, Simulation
from .common import SkillFailed, holding_hand, object_location, run_skill
from .grasp import APPROACH_M, grasp_base_lateral

ABOVE_M = 0.03            # the object's bottom starts this far above the surface, then is lowered onto it
LOWER_M = 0.05
DROP_ABOVE_RIM_M = 0.12   # for the bin: released this far above the rim
SPOT_DEPTHS_M = (0.11, 0.09, 0.13)
SPOT_GAP_M = 0.06


def place(sim: Simulation, location: str, hand: str = "auto", progress: Progress | None = None) -> SkillOutcome:
    def report(fraction: float, message: str) -> None:
        if progress:
            progress(fraction, message)

    def body() -> SkillOutcome:
        chosen = holding_hand(sim, hand)
        if chosen is None:
            raise SkillFailed(Reason.HAND_EMPTY, f"the {hand} hand holds nothing; grasp something first"
                              if hand != "auto" else "the robot holds nothing; grasp something first")
        obj = sim.held[chosen]
        assert obj is not None
        loc = LOCATIONS[location]
        here = location_of_base(sim)
        if here != location:
            raise SkillFailed(Reason.NOT_AT_LOCATION,
                              f"the robot is {'at the ' + here if here else 'not at any location'}; "
                              f"call move_to with target '{location}' first")
        kind = sim.scene.objects[obj].kind
        spot = _free_spot(sim, loc, obj, chosen)
        if spot is None:
            raise SkillFailed(Reason.NO_PATH, f"no free spot on the {location} for the {obj}")
        coords = surface_coords(loc, spot)
        base_lateral = grasp_base_lateral(chosen, coords.lateral_m)
        work = standoff_pose(loc, base_lateral, WORK_STANDOFF_M).as_array()
        aligned = standoff_pose(loc, base_lateral, STANDOFF_M).as_array()
        start = sim.base_pose()
        if not (sim.close_floor.segment_free(start[:2], aligned[:2])
                and sim.close_floor.segment_free(aligned[:2], work[:2])):
            raise SkillFailed(Reason.NO_PATH, f"the robot cannot step in front of that spot on the {location}")

        # Where the object sits in the palm now (the grasp may have let it shift): keep that offset.
        palm = sim.palm_pose(chosen)
        held_in_palm = palm.rotation.T @ (sim.object_position(obj) - palm.translation)
        R = rot_z(loc.approach_yaw_rad)
        if loc.is_bin:
            bottom = loc.height_m + DROP_ABOVE_RIM_M
        else:
            bottom = loc.height_m + ABOVE_M
        object_target = np.array([spot[0], spot[1], bottom + kind.half_height_m])
        T_above = pin.SE3(R, object_target - R @ held_in_palm)
        T_down = pin.SE3(R, T_above.translation - np.array([0.0, 0.0, LOWER_M]))
        try:
            for T in (T_above,) if loc.is_bin else (T_above, T_down):
                solve_hand_ik(sim, chosen, T, base_pose=work)
        except IKFailed as exc:
            raise SkillFailed(Reason.UNREACHABLE, f"the {location} spot is out of the {chosen} hand's reach: {exc}",
                              exc.position_error_m) from exc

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
        set_hand(sim, chosen, closed=False, duration_s=0.5)
        sim.held[chosen] = None
        sim.contact_policy = ContactPolicy(grasp_target=obj)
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


def _free_spot(sim: Simulation, loc: Location, obj: str, hand: str) -> np.ndarray | None:
    """A point on the surface in the hand's reach, clear of the objects already there, nearest the hand now."""
    _, _, depth, width = surface_frame(loc)
    kind = sim.scene.objects[obj].kind
    if loc.is_bin:
        return surface_point(loc, depth / 2, 0.0)
    others = [(sim.object_position(n)[:2], sim.scene.objects[n].kind.footprint_radius_m)
              for n in sim.object_names if n != obj and object_location(sim, n) == loc.name]
    now = surface_coords(loc, sim.palm_pose(hand).translation).lateral_m
    half = max(0.0, width / 2 - max(0.08, kind.footprint_radius_m + 0.04))
    laterals = sorted(np.linspace(-half, half, 25), key=lambda lateral: abs(lateral - now))
    for lateral in laterals:
        for d in SPOT_DEPTHS_M:
            if d + kind.footprint_radius_m > depth - 0.02:
                continue
            p = surface_point(loc, d, float(lateral))
            if all(np.linalg.norm(p - q) >= r + kind.footprint_radius_m + SPOT_GAP_M for q, r in others):
                return p
    return None
