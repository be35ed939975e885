"""``move_to``: walk the base to a named location, to the location an object rests on, or to a pose x, y (yaw)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from ctm_mcp.schemas.tools import MoveToArgs
from ctm_mcp.schemas.vocabulary import EFFECT_MOVE_BASE, TOOL_MOVE_TO, Reason

from ..catalog import LOCATIONS
from ..scene_spec import SceneSpecError, resolve_location
from .base import SUBJECT_LOCATION, SUBJECT_OBJECT, CallTarget, MotionCall, MotionTool, Progress
from .symbolic import ESTOP_LATCHED, INVALID_ARGUMENTS, OK, StepResult, SymbolicWorld, failed, invalid

if TYPE_CHECKING:
    from ..kitchen import Pose2D
    from ..floating_kitchen import FloatingKitchenRobot
    from ..kitchen_robot import KitchenRobot
    from ..outcome import SkillOutcome
    from ..sim import Simulation


@dataclass(frozen=True, eq=False)
class MoveToCall(MotionCall):
    """A ``move_to`` resolved to the base pose it means, or to the outcome that refuses it before moving (the
    object is in a hand, or on no surface the robot can stand at)."""

    args: MoveToArgs
    goal: Pose2D | None = None
    refusal: SkillOutcome | None = None


class MoveTo(MotionTool):
    name = TOOL_MOVE_TO
    args_model = MoveToArgs
    skill = "navigate"
    effect = EFFECT_MOVE_BASE
    subject = "target"
    subject_kinds = (SUBJECT_LOCATION, SUBJECT_OBJECT)
    title = "Move the base"
    description = ("Walk the robot's base to a named target (a location such as 'table' or 'user', or an object such "
                   "as 'coke': the robot stops at the location holding it) or to a pose x, y (m, world frame) with an "
                   "optional yaw (rad).")
    idempotent = True

    def bind(self, robot: KitchenRobot, args: MoveToArgs) -> MoveToCall:
        from ..outcome import SkillOutcome

        goal = robot.resolve_navigation_goal(args.target, args.x, args.y, args.yaw)
        if isinstance(goal, SkillOutcome):
            return MoveToCall(self, args, refusal=goal)
        return MoveToCall(self, args, goal=goal)

    def check(self, robot: KitchenRobot, call: MoveToCall) -> SkillOutcome | None:
        from ..outcome import SkillOutcome
        from ..skills.navigate import check_navigation

        if call.refusal is not None:
            return call.refusal
        assert call.goal is not None
        refusal = check_navigation(robot.sim, call.goal)
        if refusal is None and not robot.sim.floor.is_free(call.goal.as_array()[:2]):
            # The skill would drive toward it and stop at the first contact: a collision the check foresees exactly.
            return SkillOutcome("navigate", False, Reason.NO_PATH,
                                f"({call.goal.x_m:.2f}, {call.goal.y_m:.2f}) is inside or against the furniture; "
                                "the base cannot stand there. Pick a location by name, or a pose on free floor")
        return refusal

    def check_floating(self, robot: FloatingKitchenRobot, call: MoveToCall) -> SkillOutcome | None:
        return self.check(robot, call)        # the floor plan's checks: the same map for both bodies

    def run_floating(self, robot: FloatingKitchenRobot, call: MoveToCall, progress: Progress | None = None
                     ) -> SkillOutcome:
        from ..humanoid_skills import walk_to_pose

        assert call.goal is not None
        return walk_to_pose(robot.sim, call.goal, progress)

    def run(self, robot: KitchenRobot, call: MoveToCall, progress: Progress | None = None) -> SkillOutcome:
        from ..skills import navigate

        if call.refusal is not None:
            return call.refusal
        assert call.goal is not None
        return navigate(robot.sim, call.goal, progress)

    def encode(self, sim: Simulation, call: MoveToCall, f: dict[str, float]) -> CallTarget:
        import numpy as np

        from ..sensors import object_features
        from ..skills.common import object_location

        target = call.args.target
        location = None
        if target in LOCATIONS:
            f["target_is_location"], location = 1.0, target
        elif target is not None:
            f["target_is_object"] = 1.0
            location = object_location(sim, target) if target in sim.object_names else None
            object_features(sim, target, f)
        else:
            f["target_is_pose"] = 1.0
        if call.goal is None:
            return CallTarget(location=location)
        pose = call.goal.as_array()
        return CallTarget(np.array([pose[0], pose[1], 0.0]), float(pose[2]), location)

    def symbolic(self, state: SymbolicWorld, arguments: Mapping[str, Any]) -> tuple[SymbolicWorld, StepResult]:
        if "target" in arguments and arguments["target"] is not None:
            obj = state.object(str(arguments["target"]))
            try:
                target = resolve_location(str(arguments["target"])) if obj is None else obj.location
            except SceneSpecError:
                return state, invalid(Reason.UNKNOWN_TARGET.value)
            if state.estop_latched:
                return state, failed(ESTOP_LATCHED)
            if obj is not None and obj.held_by is not None:
                return state, failed(Reason.ALREADY_HELD.value)
            if obj is not None and (target is None or LOCATIONS[target].is_bin):
                return state, failed(Reason.UNREACHABLE.value)
            visited = state.visited if state.robot_at == target else (*state.visited, target)
            return replace(state, robot_at=target, visited=visited), OK
        if all(k in arguments for k in ("x", "y")):
            if state.estop_latched:
                return state, failed(ESTOP_LATCHED)
            return replace(state, robot_at=None), OK
        return state, invalid(INVALID_ARGUMENTS)

    def successors(self, state: SymbolicWorld) -> Iterator[tuple[dict[str, Any], SymbolicWorld]]:
        for name in LOCATIONS:
            if name != state.robot_at:
                yield {"target": name}, replace(state, robot_at=name, visited=(*state.visited, name))



MOVE_TO = MoveTo()

__all__ = ["MOVE_TO", "MoveTo", "MoveToCall"]
