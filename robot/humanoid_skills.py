"""The motion tools on the floating G1 (``MotionTool.run_floating``): walk, grasp and place as the tools run them,
each one motion that ends as a :class:`~.outcome.SkillOutcome`. A fall, an e-stop, an unreachable arm pose or a
blocked path ends it with the matching reason, the body standing still (:func:`run_floating_skill`). The motions
themselves are :mod:`.humanoid_manipulation`'s; the preconditions were checked before
(``floating_kitchen.check_grasp`` and ``check_place``, the floor plan for a walk).
"""

from __future__ import annotations

from collections.abc import Callable

from .catalog import LOCATIONS
from .humanoid import Fell, FloatingRobot
from .humanoid_manipulation import ManipulationResult, carry_posture, carry_to, drop_in, grasp, place, place_lateral
from .kitchen import Pose2D, standoff_pose
from .model import HANDS
from .motion import Progress
from .outcome import Reason, SkillOutcome
from .sim import MotionStopped


def run_floating_skill(body: FloatingRobot, name: str, fn: Callable[[], SkillOutcome]) -> SkillOutcome:
    """Run one motion on the floating body; a fall, an e-stop, an unreachable arm pose or a blocked path ends it
    with the matching outcome, the body standing still (after a fall: at its last standing snapshot)."""
    t0 = body.time_s
    body.halted_at_s = None
    body.mark_standing()
    try:
        outcome = fn()
    except Fell as exc:
        body.hold_still()
        outcome = SkillOutcome(name, False, Reason.FELL, f"fell ({exc}); restored to the last standing pose")
    except MotionStopped:
        body.hold_still()
        outcome = SkillOutcome(name, False, Reason.STOPPED, "stopped on request; the robot stands still")
    except ValueError as exc:            # no arm configuration reaches a pose, or no path (else: a bug, raised)
        text = str(exc)
        if "arm configuration" in text:
            reason = Reason.NO_IK
        elif "path" in text or "boxed" in text:
            reason = Reason.NO_PATH
        else:
            raise
        body.hold_still()
        outcome = SkillOutcome(name, False, reason, text)
    finally:
        body.walk_progress = None
    outcome.duration_s = body.time_s - t0
    if body.halted_at_s is not None and outcome.reason is Reason.STOPPED:
        outcome.details = {**outcome.details, "halted_at_s": body.halted_at_s}
    elif outcome.reason is Reason.STOPPED and body.stopped_at_s is not None:
        outcome.details = {**outcome.details, "halted_at_s": body.stopped_at_s}
    return outcome


def _outcome(skill: str, result: ManipulationResult, success_reason: Reason) -> SkillOutcome:
    if result.success:
        return SkillOutcome(skill, True, success_reason, result.message)
    return SkillOutcome(skill, False, result.reason or Reason.MISSED, result.message)


def _reporting(robot: FloatingRobot, progress: Progress | None, start: float, end: float, message: str) -> None:
    """Report the walks that follow as the fraction ``start`` to ``end`` of the motion."""
    robot.walk_progress = None if progress is None else (lambda f: progress(start + f * (end - start), message))


def walk_to_pose(robot: FloatingRobot, goal: Pose2D, progress: Progress | None = None) -> SkillOutcome:
    """Walk to a base pose, what the hands hold at the carry posture (the e-stop: ``stopped``; a fall: ``fell``)."""

    def motion() -> SkillOutcome:
        for h in HANDS:
            if robot.held[h] is not None:
                carry_posture(robot, h)
        _reporting(robot, progress, 0.0, 0.95, "walking")
        result = robot.walk_to(goal)
        message = f"{100 * result.final_error_m:.0f} cm and {result.final_yaw_error_rad:.2f} rad from the goal"
        if result.fell:
            return SkillOutcome("navigate", False, Reason.FELL, f"fell ({result.fall}); restored to the last "
                                "standing pose", final_error=result.final_error_m)
        if result.stopped:
            return SkillOutcome("navigate", False, Reason.STOPPED, f"stopped on request, standing; {message}",
                                final_error=result.final_error_m)
        lost = [(h, robot.held[h]) for h in HANDS if robot.held[h] is not None
                and not robot.hand_contacts(h, robot.held[h])]
        if lost:
            # What a hand carried left it on the way: the walk did not do what was asked, whatever its arrival.
            for h, _ in lost:
                robot.held[h] = None
            what = " and ".join(f"{obj} slipped out of the {h} hand" for h, obj in lost)
            return SkillOutcome("navigate", False, Reason.SLIPPED, f"{what} on the way; {message}",
                                final_error=result.final_error_m)
        return SkillOutcome("navigate", bool(result.reached), Reason.REACHED if result.reached else Reason.MISSED,
                            ("arrived, " if result.reached else "did not arrive: ") + message,
                            final_error=result.final_error_m)

    return run_floating_skill(robot, "navigate", motion)


def walk_to_location(robot: FloatingRobot, where: str, progress: Progress | None = None) -> SkillOutcome:
    """Walk to a location's stand-off pose."""
    return walk_to_pose(robot, standoff_pose(LOCATIONS[where]), progress)


def grasp_object(robot: FloatingRobot, obj: str, hand: str = "auto", progress: Progress | None = None
                 ) -> SkillOutcome:
    """Grasp ``obj`` with ``hand`` (``auto``: a free one, right first) from the surface it rests on."""
    from .skills.common import free_hand, object_location

    chosen = free_hand(robot, hand)
    where = object_location(robot, obj)
    if chosen is None or where is None or obj in robot.held.values():
        return SkillOutcome("grasp", False, Reason.HAND_FULL if chosen is None else Reason.UNREACHABLE,
                            f"{obj} cannot be grasped with the {hand} hand now")
    _reporting(robot, progress, 0.0, 0.3, "stepping in")
    return run_floating_skill(robot, "grasp", lambda: _outcome("grasp", grasp(robot, obj, chosen, where),
                                                               Reason.GRASPED))


def place_object(robot: FloatingRobot, where: str, hand: str = "auto", progress: Progress | None = None
                 ) -> SkillOutcome:
    """Set what ``hand`` holds (``auto``: a holding hand, right first) down at ``where``, or drop it into the
    trash can."""
    from .skills.common import holding_hand

    chosen = holding_hand(robot, hand)
    if chosen is None:
        return SkillOutcome("place", False, Reason.HAND_EMPTY, f"the {hand} hand holds nothing")
    obj = robot.held[chosen]
    assert obj is not None

    def motion() -> SkillOutcome:
        _reporting(robot, progress, 0.0, 0.4, "stepping in")
        if not carry_to(robot, where, chosen, place_lateral(robot, where, chosen, obj)):
            return SkillOutcome("place", False, Reason.MISSED, f"did not arrive at the {where}")
        result = drop_in(robot, obj, where, chosen) if LOCATIONS[where].is_bin else place(robot, obj, where, chosen)
        return _outcome("place", result, Reason.PLACED)

    return run_floating_skill(robot, "place", motion)
