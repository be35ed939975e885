"""The CTM configuration for this robot: the paper's constants with the input sizes of the G1's sensor layout.

The thinking layer's input sizes are what ``ctm_mcp.robot.sensors`` produces (its ``GATE_INPUT_SIZES``, named by
the configuration's fields); the trainer, the data generator and the benchmarks build their config here, the
server's gate from the same sizes.
"""

from __future__ import annotations

from typing import Any

from ..config import CTMConfig


def robot_input_dims() -> dict[str, int]:
    """The robot's sensor sizes, as configuration fields."""
    from ctm_mcp.robot.sensors import GATE_INPUT_SIZES

    return dict(GATE_INPUT_SIZES)


def robot_gate_config(preset: str = "paper", **overrides: Any) -> CTMConfig:
    """``CTMConfig.preset(preset)`` with the robot's input sizes (and any other overrides)."""
    return CTMConfig.preset(preset, **{**robot_input_dims(), **overrides})
