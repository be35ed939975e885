"""Named exceptions of the robot layer.

Every bad input raises one of these *before* anything in the simulation changes, with a message a person can act on.
"""

from __future__ import annotations


class RobotError(Exception):
    """Base class of every error the robot layer raises on purpose."""


class ModelNotFoundError(RobotError):
    """The G1 model files (from the ``example-robot-data`` package) are not installed."""


class InvalidArgumentError(RobotError, ValueError):
    """An argument is malformed: NaN or infinite numbers, a hand that is not left/right/auto, a wrong type."""


class UnknownTargetError(RobotError, KeyError):
    """A name that is neither a known object nor a known location."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class SimulationDivergedError(RobotError):
    """The physics produced NaN or MuJoCo warned of instability; the state was restored to the last good snapshot."""


class RenderError(RobotError):
    """Offscreen rendering failed or is not available (no EGL, no framebuffer); nothing in the world changed."""


class ResetCancelledError(RobotError):
    """A scene rebuild was halted (a cancellation or its time budget) before it finished; the old world stays."""
