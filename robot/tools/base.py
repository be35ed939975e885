"""What a motion tool is: one object that knows everything about one tool, so nothing else branches on its name.

A :class:`MotionTool` has

* its names: the tool (the vocabulary's), the skill it runs, its argument model (``schemas/tool_args.py``), the argument
  that names what it acts on (its *subject*) and the kinds of names that argument takes, its *effect* on the world
  (move the base, pick up, put down), its MCP title and description;
* :meth:`~MotionTool.bind`: the arguments validated against the world, once, into a typed :class:`MotionCall`
  (unknown names raise ``UnknownTargetError`` here, before anything asks the gate);
* :meth:`~MotionTool.check`: the call's preconditions (hand, location, reach, room), checked exactly before the
  gate sees the call; an infeasible call is refused by them and never reaches the gate;
* :meth:`~MotionTool.run`: the call's skill on the robot;
* :meth:`~MotionTool.check_floating` and :meth:`~MotionTool.run_floating`: the same on the floating body
  (:class:`~ctm_mcp.robot.floating_kitchen.FloatingKitchenRobot`);
* :meth:`~MotionTool.encode`: its part of the gate's call encoding (``robot/sensors.py``, :func:`call_features`);
* :meth:`~MotionTool.symbolic` and :meth:`~MotionTool.successors`: what it does in the symbolic world of the
  evaluation's executor and plan search (:mod:`ctm_mcp.robot.tools.symbolic`);

The dispatcher, the sensors, the re-run of a log, the data generator and the symbolic executor go through the
registry (:data:`ctm_mcp.robot.tools.REGISTRY`). Adding a motion tool: its name in the vocabulary
(``MotionToolName``), its argument model in ``schemas/tool_args.py``, one file here and one line in the registry.

Modules here import nothing heavy at import time (no MuJoCo, no Pinocchio): the evaluation reads the tools without a
simulation; what runs on one is imported when it runs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

from pydantic import BaseModel

from ctm_mcp.schemas.vocabulary import ToolEffect

if TYPE_CHECKING:
    import numpy as np

    from ..floating_kitchen import FloatingKitchenRobot
    from ..kitchen_robot import KitchenRobot
    from ..outcome import SkillOutcome
    from ..sim import Simulation
    from .symbolic import StepResult, SymbolicWorld

#: A skill's progress callback: fraction done in [0, 1] and a message.
Progress = Callable[[float, str], None]

#: The kinds of name a subject argument may take.
SUBJECT_LOCATION = "location"
SUBJECT_OBJECT = "object"


@dataclass(frozen=True, eq=False)
class MotionCall:
    """One call of a motion tool, its arguments validated against the world: what the gate encodes and the skill
    runs, unchanged from the MCP boundary to the robot."""

    tool: MotionTool
    args: BaseModel          # the tool's argument model, as validated at the boundary

    @property
    def name(self) -> str:
        return self.tool.name

    def arguments(self) -> dict[str, Any]:
        """The arguments as logged (every field, defaults included)."""
        return self.args.model_dump()

    @property
    def lifted_object(self) -> str | None:
        """The object this call lifts off its surface, if any (the data generator makes it heavier sometimes)."""
        return None


@dataclass(frozen=True)
class CallTarget:
    """Where a call's target is, for the call encoding: a world point (m), a heading (rad) and the named location
    it is at, where the call has them."""

    xyz: np.ndarray | None = None
    yaw: float | None = None
    location: str | None = None


class MotionTool(ABC):
    """One motion tool. Subclasses set the class attributes and implement the methods; one instance of each is in
    the registry."""

    name: ClassVar[str]
    args_model: ClassVar[type[BaseModel]]
    skill: ClassVar[str]
    effect: ClassVar[ToolEffect]
    subject: ClassVar[str]                      # the argument naming what the call acts on
    subject_kinds: ClassVar[tuple[str, ...]]    # SUBJECT_LOCATION and/or SUBJECT_OBJECT
    title: ClassVar[str]
    description: ClassVar[str]
    idempotent: ClassVar[bool]

    def __repr__(self) -> str:
        return f"<motion tool {self.name}>"

    def parse(self, arguments: Mapping[str, Any] | BaseModel) -> BaseModel:
        """The arguments as this tool's argument model (pydantic's ``ValidationError`` when they do not fit)."""
        if isinstance(arguments, self.args_model):
            return arguments
        return self.args_model.model_validate(dict(arguments) if isinstance(arguments, Mapping) else arguments)

    def subject_names(self, locations: list[str], objects: list[str]) -> list[str]:
        """The names the subject argument may take, of those given: locations first, then objects."""
        return [*(locations if SUBJECT_LOCATION in self.subject_kinds else ()),
                *(objects if SUBJECT_OBJECT in self.subject_kinds else ())]

    # --- on the robot ------------------------------------------------------------------------------------------

    @abstractmethod
    def bind(self, robot: KitchenRobot, args: BaseModel) -> MotionCall:
        """Validate ``args`` (this tool's model) against the world; raises ``UnknownTargetError`` or
        ``InvalidArgumentError`` before anything changes."""

    @abstractmethod
    def check(self, robot: KitchenRobot, call: Any) -> SkillOutcome | None:
        """The call's preconditions, exactly as its skill checks them before moving: None when it can be tried,
        else the ``infeasible`` outcome that refuses it. Changes nothing."""

    @abstractmethod
    def run(self, robot: KitchenRobot, call: Any, progress: Progress | None = None) -> SkillOutcome:
        """Run the call's skill."""

    @abstractmethod
    def check_floating(self, robot: FloatingKitchenRobot, call: Any) -> SkillOutcome | None:
        """:meth:`check` on the floating body."""

    @abstractmethod
    def run_floating(self, robot: FloatingKitchenRobot, call: Any, progress: Progress | None = None) -> SkillOutcome:
        """Run the call on the floating body (its preconditions checked by :meth:`check_floating`)."""

    @abstractmethod
    def encode(self, sim: Simulation, call: Any, f: dict[str, float]) -> CallTarget:
        """Set this tool's entries of the call features ``f`` (named as ``robot.sensors.CALL_FEATURES``) and say
        where its target is; :func:`~ctm_mcp.robot.sensors.call_features` does the rest."""

    # --- in the symbolic world -------------------------------------------------------------------------------

    @abstractmethod
    def symbolic(self, state: SymbolicWorld, arguments: Mapping[str, Any]) -> tuple[SymbolicWorld, StepResult]:
        """The call in the symbolic world: the next state (``state`` itself unless it succeeds) and how it went."""

    @abstractmethod
    def successors(self, state: SymbolicWorld) -> Iterator[tuple[dict[str, Any], SymbolicWorld]]:
        """Every call of this tool that succeeds from ``state`` (explicit hands), with the state it leads to."""



__all__ = ["CallTarget", "MotionCall", "MotionTool", "Progress", "SUBJECT_LOCATION", "SUBJECT_OBJECT"]
