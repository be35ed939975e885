"""The CTM configuration for this robot: the paper's constants with the input sizes of the G1's sensor layout.

The thinking layer's input sizes follow what ``ctm_mcp.robot.sensors`` produces; this is the one place that
ties the two together (the server, the data generator and the trainer all build their config here).
"""

from __future__ import annotations

from typing import Any

from .config import CTMConfig


def robot_input_dims() -> dict[str, int]:
    from ctm_mcp.robot.sensors import AUDIO_SAMPLES, CALL_DIM, IMAGE_SIZE, PROPRIO_DIM, TACTILE_DIM

    return {"proprio_dim": PROPRIO_DIM, "tactile_dim": TACTILE_DIM, "call_dim": CALL_DIM,
            "audio_samples": AUDIO_SAMPLES, "image_size": IMAGE_SIZE}


def robot_gate_config(preset: str = "paper", **overrides: Any) -> CTMConfig:
    """``CTMConfig.preset(preset)`` with the robot's input sizes (and any other overrides)."""
    return CTMConfig.preset(preset, **{**robot_input_dims(), **overrides})
