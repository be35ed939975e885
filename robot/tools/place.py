"""``place``: put the object held in the left, right or auto hand down on the location the robot stands at."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

from ctm_mcp.schemas.tools import PlaceArgs
from ctm_mcp.schemas.vocabulary import EFFECT_PUT_DOWN, HAND_AUTO, HAND_FILL_ORDER, TOOL_PLACE, Reason

from ..scene_spec import SceneSpecError, resolve_location
from .base import SUBJECT_LOCATION, CallTarget, MotionCall, MotionTool, Progress
from .symbolic import (
    ESTOP_LATCHED,
    INVALID_ARGUMENTS,
    OK,
    StepResult,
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
class PlaceCall(MotionCall):
    """A ``place`` on a named location."""

    args: PlaceArgs
    location: str
    hand: str


class Place(MotionTool):
    name = TOOL_PLACE
    args_model = PlaceArgs
    skill = "place"
    effect = EFFECT_PUT_DOWN
    subject = "location"
    subject_kinds = (SUBJECT_LOCATION,)
    title = "Place the held object"
    description = ("Put the object held in the left, right or auto hand down on a location (close counter, far "
                   "counter, table, trash can, user). The robot must stand at that location first (move_to it).")
    idempotent = False

    def bind(self, robot: KitchenRobot, args: PlaceArgs) -> PlaceCall:
        return PlaceCall(self, args, robot.check_location(args.location), robot.check_hand(args.hand))

    def check(self, robot: KitchenRobot, call: PlaceCall) -> SkillOutcome | None:
        from ..skills.place import check_place

        return check_place(robot.sim, call.location, call.hand)

    def check_floating(self, robot: FloatingKitchenRobot, call: PlaceCall) -> SkillOutcome | None:
        from ..floating_checks import check_place

        return check_place(robot, call.location, call.hand)

    def run_floating(self, robot: FloatingKitchenRobot, call: PlaceCall, progress: Progress | None = None
                     ) -> SkillOutcome:
        from ..humanoid_skills import place_object

        return place_object(robot.sim, call.location, call.hand, progress)

    def run(self, robot: KitchenRobot, call: PlaceCall, progress: Progress | None = None) -> SkillOutcome:
        from ..skills import place

        return place(robot.sim, call.location, call.hand, progress)

    def encode(self, sim: Simulation, call: PlaceCall, f: dict[str, float]) -> CallTarget:
        from ..skills.common import holding_hand

        f["target_is_location"] = 1.0
        hand = holding_hand(sim, call.hand)
        if hand:
            f[f"hand_{hand}"] = 1.0
            held = sim.held[hand]
            assert held is not None
            f["held_half_height_m"] = sim.scene.objects[held].kind.half_height_m
        return CallTarget(location=call.location)

    def symbolic(self, state: SymbolicWorld, arguments: Mapping[str, Any]) -> tuple[SymbolicWorld, StepResult]:
        hand = hand_argument(arguments)
        if hand is None:
            return state, invalid(INVALID_ARGUMENTS)
        try:
            location = resolve_location(str(arguments.get("location", "")))
        except SceneSpecError:
            return state, invalid(Reason.UNKNOWN_TARGET.value)
        if state.estop_latched:
            return state, failed(ESTOP_LATCHED)
        if state.robot_at != location:
            return state, failed(Reason.NOT_AT_LOCATION.value)
        holding = [h for h in HAND_FILL_ORDER if state.in_hand(h) is not None]
        if hand == HAND_AUTO and not holding:
            return state, failed(Reason.HAND_EMPTY.value)
        obj = state.in_hand(holding[0] if hand == HAND_AUTO else hand)
        if obj is None:
            return state, failed(Reason.HAND_EMPTY.value)
        return state.with_object(replace(obj, location=location, held_by=None, region="front")), OK

    def successors(self, state: SymbolicWorld) -> Iterator[tuple[dict[str, Any], SymbolicWorld]]:
        if state.robot_at is None:
            return
        for hand in HAND_FILL_ORDER:
            carried = state.in_hand(hand)
            if carried is not None:
                yield {"location": state.robot_at, "hand": hand}, state.with_object(
                    replace(carried, location=state.robot_at, held_by=None, region="front"))



PLACE = Place()

__all__ = ["PLACE", "Place", "PlaceCall"]
