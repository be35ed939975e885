"""``grasp``: pick up an object at the robot's location with the left, right or auto hand."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from ctm_mcp.schemas.tools import GraspArgs
from ctm_mcp.schemas.vocabulary import EFFECT_PICK_UP, HAND_AUTO, HAND_FILL_ORDER, TOOL_GRASP, Reason

from ..scene_spec import SceneSpecError, resolve_kind
from .base import SUBJECT_OBJECT, CallTarget, MotionCall, MotionTool, Progress
from .symbolic import (
    ESTOP_LATCHED,
    INVALID_ARGUMENTS,
    OK,
    StepResult,
    SymbolicObject,
    SymbolicWorld,
    failed,
    hand_argument,
    invalid,
)

if TYPE_CHECKING:
    from ..floating_kitchen import FloatingKitchenRobot
    from ..kitchen_robot import KitchenRobot
    from ..outcome import SkillOutcome
    from ..sim import Simulation


@dataclass(frozen=True, eq=False)
class GraspCall(MotionCall):
    """A ``grasp`` of an object of the scene."""

    args: GraspArgs
    object: str
    hand: str

    @property
    def lifted_object(self) -> str | None:
        return self.object


class Grasp(MotionTool):
    name = TOOL_GRASP
    args_model = GraspArgs
    skill = "grasp"
    effect = EFFECT_PICK_UP
    subject = "object"
    subject_kinds = (SUBJECT_OBJECT,)
    title = "Grasp an object"
    description = ("Pick up an object at the robot's location with the left, right or auto hand. The robot must stand "
                   "at the object's location first (move_to it).")
    idempotent = False

    def bind(self, robot: KitchenRobot, args: GraspArgs) -> GraspCall:
        return GraspCall(self, args, robot.check_object(args.object), robot.check_hand(args.hand))

    def check(self, robot: KitchenRobot, call: GraspCall) -> SkillOutcome | None:
        from ..skills.grasp import check_grasp

        return check_grasp(robot.sim, call.object, call.hand)

    def check_floating(self, robot: FloatingKitchenRobot, call: GraspCall) -> SkillOutcome | None:
        from ..floating_checks import check_grasp

        return check_grasp(robot, call.object, call.hand)

    def run_floating(self, robot: FloatingKitchenRobot, call: GraspCall, progress: Progress | None = None
                     ) -> SkillOutcome:
        from ..humanoid_skills import grasp_object

        return grasp_object(robot.sim, call.object, call.hand, progress)

    def run(self, robot: KitchenRobot, call: GraspCall, progress: Progress | None = None) -> SkillOutcome:
        from ..skills import grasp

        return grasp(robot.sim, call.object, call.hand, progress)

    def encode(self, sim: Simulation, call: GraspCall, f: dict[str, float]) -> CallTarget:
        from ..sensors import object_features
        from ..skills.common import free_hand, object_location

        obj = call.object
        f["target_is_object"] = 1.0
        xyz = location = None
        if obj in sim.object_names:
            xyz = sim.object_position(obj)
            location = object_location(sim, obj)
            object_features(sim, obj, f)
        hand = free_hand(sim, call.hand)
        if hand:
            f[f"hand_{hand}"] = 1.0
        return CallTarget(xyz, None, location)

    def symbolic(self, state: SymbolicWorld, arguments: Mapping[str, Any]) -> tuple[SymbolicWorld, StepResult]:
        hand = hand_argument(arguments)
        if hand is None:
            return state, invalid(INVALID_ARGUMENTS)
        obj = _grasp_target(state, str(arguments.get("object", "")))
        if obj is None:
            return state, invalid(Reason.UNKNOWN_TARGET.value)
        if state.estop_latched:
            return state, failed(ESTOP_LATCHED)
        if obj.held_by is not None:
            return state, failed(Reason.ALREADY_HELD.value)
        if state.robot_at is None or obj.location != state.robot_at:
            return state, failed(Reason.NOT_AT_LOCATION.value)
        if obj.region == "back":
            return state, failed(Reason.UNREACHABLE.value)
        if hand == HAND_AUTO:
            free = [h for h in HAND_FILL_ORDER if state.in_hand(h) is None]
            if not free:
                return state, failed(Reason.HAND_FULL.value)
            hand = free[0]
        elif state.in_hand(hand) is not None:
            return state, failed(Reason.HAND_FULL.value)
        return state.with_object(replace(obj, location=None, held_by=hand, region="front")), OK

    def successors(self, state: SymbolicWorld) -> Iterator[tuple[dict[str, Any], SymbolicWorld]]:
        if state.robot_at is None:
            return
        free = [h for h in HAND_FILL_ORDER if state.in_hand(h) is None]
        for obj in state.objects:
            if obj.held_by is None and obj.location == state.robot_at and obj.region != "back":
                for hand in free:
                    yield {"object": obj.name, "hand": hand}, state.with_object(
                        replace(obj, location=None, held_by=hand, region="front"))



def _grasp_target(state: SymbolicWorld, name: str) -> SymbolicObject | None:
    """The object an instance name, a kind or an alias (``coke can``) means: for a kind, the first instance the
    robot could grasp from where it stands, else the first one not held."""
    exact = state.object(name)
    if exact is not None:
        return exact
    try:
        kind = resolve_kind(name)
    except SceneSpecError:
        return None
    candidates = [o for o in state.objects if o.kind == kind and o.held_by is None]
    reachable = [o for o in candidates if o.location == state.robot_at and o.region != "back"]
    return next(iter(reachable or candidates), None)


GRASP = Grasp()

__all__ = ["GRASP", "Grasp", "GraspCall"]
