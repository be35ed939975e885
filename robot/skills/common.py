"""What every skill shares: turning the monitors' exceptions into outcomes, and reading the world's state."""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from ctm_mcp.schemas.vocabulary import HAND_AUTO, HAND_FILL_ORDER

from ..catalog import LOCATIONS
from ..exceptions import SimulationDivergedError
from ..kitchen import STANDOFF_M, standoff_pose, surface_frame
from ..model import HANDS
from ..motion import HandMissed, IKFailed, hold_still, move_base, surface_coords
from ..outcome import Reason, SkillOutcome
from ..sim import (
    ContactPolicy,
    MotionStopped,
    ObjectDropped,
    Simulation,
    TorqueLimitExceeded,
    UnsafeContact,
)


class SkillFailed(Exception):
    """Raised inside a skill to end it with a given outcome (after the skill has tidied up)."""

    def __init__(self, reason: Reason, message: str, error: float = 0.0) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.error = error


#: The reasons a monitor ends a skill with; their outcomes carry ``details["halted_at_s"]``.
HALTED_REASONS = frozenset({Reason.STOPPED, Reason.COLLISION, Reason.SLIPPED, Reason.TORQUE_LIMIT, Reason.DIVERGED})


def run_skill(sim: Simulation, name: str, body: Callable[[], SkillOutcome]) -> SkillOutcome:
    """Run a skill's motion; the monitors' exceptions end it with the robot holding still where it stopped.

    A motion a monitor halted (a stop request or cancellation, unsafe contact, a dropped object, the torque limit,
    divergence) says in ``details["halted_at_s"]`` the sim time of the control step where the monitor fired: the
    skill's ``duration_s`` also counts the settling after it. A re-run of a log halts a stopped motion there.
    """
    t0 = sim.time_s
    sim.halted_at_s = None
    sim.mark_good()
    sim.arm_contact_baseline()
    try:
        try:
            outcome = body()
        except MotionStopped:
            come_to_rest(sim)
            outcome = SkillOutcome(name, False, Reason.STOPPED, "stopped on request; the robot holds still")
        except UnsafeContact as exc:
            come_to_rest(sim)
            outcome = SkillOutcome(name, False, Reason.COLLISION, f"stopped on contact: {exc.description}")
        except ObjectDropped as exc:
            for hand, held in sim.held.items():
                if held == exc.name:
                    sim.held[hand] = None
            come_to_rest(sim)
            outcome = SkillOutcome(name, False, Reason.SLIPPED, f"stopped: {exc}")
        except TorqueLimitExceeded:
            come_to_rest(sim)
            outcome = SkillOutcome(name, False, Reason.TORQUE_LIMIT,
                                   "stopped: the arm needed more torque than its motors are rated for")
        except IKFailed as exc:
            hold_still(sim)
            outcome = SkillOutcome(name, False, Reason.NO_IK, str(exc), final_error=exc.position_error_m)
        except HandMissed as exc:
            hold_still(sim)
            outcome = SkillOutcome(name, False, Reason.MISSED, str(exc), final_error=exc.error_m)
        except SkillFailed as exc:
            outcome = SkillOutcome(name, False, exc.reason, exc.message, final_error=exc.error)
        except SimulationDivergedError as exc:
            hold_still(sim)
            outcome = SkillOutcome(name, False, Reason.DIVERGED, str(exc))
        finally:
            sim.contact_policy = ContactPolicy()
    except SimulationDivergedError as exc:
        # Diverged while coming to rest after another failure: the state is already restored.
        hold_still(sim)
        outcome = SkillOutcome(name, False, Reason.DIVERGED, str(exc))
    refresh_held(sim)
    outcome.duration_s = sim.time_s - t0
    if sim.halted_at_s is not None and outcome.reason in HALTED_REASONS:
        outcome.details = {**outcome.details, "halted_at_s": sim.halted_at_s}
    return outcome


def refusal(skill: str, plan: Callable[..., object], *args: object) -> SkillOutcome | None:
    """Run a skill's read-only precondition check (its ``plan_*`` function): None when the call can be tried, else
    the infeasible outcome its :class:`SkillFailed` describes. Nothing moves either way."""
    try:
        plan(*args)
    except SkillFailed as exc:
        return SkillOutcome(skill, False, exc.reason, exc.message, final_error=exc.error)
    return None


REST_SETTLE_S = 0.3


def come_to_rest(sim: Simulation) -> None:
    """Drop the motion and damp the robot to rest where it is (the monitors are off: it is already stopping)."""
    hold_still(sim)
    sim.settle(REST_SETTLE_S, monitor=False)


def object_location(sim: Simulation, name: str) -> str | None:
    """The location an object rests on (or lies in, for the trash can), from where it is; None when it is not on
    one (held, on the floor, moving)."""
    if name in sim.held.values():
        return None
    pos = sim.object_position(name)
    for loc in LOCATIONS.values():
        hx, hy = loc.half_extents_m
        dx, dy = abs(pos[0] - loc.center_xy_m[0]), abs(pos[1] - loc.center_xy_m[1])
        if dx > hx + 0.01 or dy > hy + 0.01:
            continue
        if loc.is_bin:
            if pos[2] < loc.height_m:
                return loc.name
        elif loc.height_m - 0.005 < pos[2] - _resting_half_height(sim, name) < loc.height_m + 0.03:
            return loc.name
    return None


def _resting_half_height(sim: Simulation, name: str) -> float:
    # The height of the object's centre above whatever it rests on, from its current attitude.
    kind = sim.scene.objects[name].kind
    if kind.shape == "sphere":
        return kind.size_m[0]
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, sim.object_quat(name))
    up = R.reshape(3, 3)[2]          # world z in the object's frame
    if kind.shape == "box":
        return float(np.abs(up) @ np.array(kind.size_m))
    r, h = kind.size_m
    return float(abs(up[2]) * h + np.sqrt(max(0.0, 1 - up[2] ** 2)) * r)


def refresh_held(sim: Simulation) -> None:
    """Forget a held object that is no longer in the hand (it slipped, or the hand opened)."""
    for hand in HANDS:
        obj = sim.held[hand]
        if obj is not None and len(sim.hand_contacts(hand, obj)) < 2:
            sim.held[hand] = None


def free_hand(sim: Simulation, hand: str) -> str | None:
    """Resolve ``auto`` to a free hand (right first); None when the requested hand(s) are full."""
    order = HAND_FILL_ORDER if hand == HAND_AUTO else (hand,)
    return next((h for h in order if sim.held[h] is None), None)


def holding_hand(sim: Simulation, hand: str) -> str | None:
    order = HAND_FILL_ORDER if hand == HAND_AUTO else (hand,)
    return next((h for h in order if sim.held[h] is not None), None)


def lateral_limit(loc_name: str) -> float:
    _, _, _, width = surface_frame(LOCATIONS[loc_name])
    return width / 2


def base_coords(sim: Simulation, loc_name: str):
    return surface_coords(LOCATIONS[loc_name], sim.base_pose()[:2])


def back_to_standoff(sim: Simulation, loc_name: str) -> None:
    """Drive the base straight back (or forward) to the stand-off line of ``loc_name``, keeping its lateral place:
    how a grasp that failed, and a drive that starts stepped in, leave the surface."""
    c = base_coords(sim, loc_name)
    move_base(sim, [sim.base_pose(), standoff_pose(LOCATIONS[loc_name], c.lateral_m, STANDOFF_M).as_array()],
              speed_mps=0.25)
