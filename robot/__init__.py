"""The robot layer: the Unitree G1 with hands in a headless MuJoCo kitchen, driven by Pinocchio inverse dynamics.

No MCP or thinking-layer code here. The server talks to :class:`KitchenRobot`; everything else is reachable for
tests, benchmarks and the training-data generator.

Importing this package is cheap: MuJoCo and Pinocchio load when :class:`KitchenRobot` (or a module that needs them)
is first used, so that the evaluation code can read the catalog and parse scene specs without them.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MUJOCO_GL", "egl")

from .catalog import LOCATIONS, OBJECT_KINDS  # noqa: E402
from .exceptions import (  # noqa: E402
    InvalidArgumentError,
    ModelNotFoundError,
    RenderError,
    ResetCancelledError,
    RobotError,
    SimulationDivergedError,
    UnknownTargetError,
)
from .outcome import OUTCOME_CLASSES, Reason, SkillOutcome  # noqa: E402
from .scene_spec import SceneSpec, SceneSpecError, parse_scene_spec  # noqa: E402

if TYPE_CHECKING:
    from .bodies import make_robot
    from .kitchen_robot import KitchenRobot
    from .skills.look import LookResult

__all__ = [
    "LOCATIONS", "OBJECT_KINDS", "OUTCOME_CLASSES", "InvalidArgumentError", "KitchenRobot", "LookResult",
    "ModelNotFoundError", "Reason", "RenderError", "ResetCancelledError", "RobotError", "SceneSpec", "SceneSpecError",
    "SimulationDivergedError", "SkillOutcome", "UnknownTargetError", "make_robot", "parse_scene_spec",
]


def __getattr__(name: str) -> Any:
    if name == "KitchenRobot":
        from .kitchen_robot import KitchenRobot

        return KitchenRobot
    if name == "make_robot":
        from .bodies import make_robot

        return make_robot
    if name == "LookResult":
        from .skills.look import LookResult

        return LookResult
    raise AttributeError(name)
