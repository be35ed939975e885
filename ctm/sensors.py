"""Sensor ingestion: the raw reads of one gate decision, split by modality and shaped for the encoders.

The robot layer reads the simulation; this module fixes the format of what it hands over:

* ``rgbd``: head camera, (B, 4, H, W) float32 in [0, 1]: RGB / 255 and depth / ``max_depth_m`` (4 m), clipped.
  Datasets store it as uint8 (``pack_rgbd``), the same scaling times 255.
* ``proprio``: (B, proprio_dim) float32, joint q (rad), dq (rad/s) and base pose, as the robot layer orders them.
* ``tactile``: (B, tactile_dim) float32, hand touch-sensor readings (N).
* ``audio``: (B, audio_samples) float32 in [-1, 1], the microphone buffer; ``None`` means silence (the simulation
  has no sound source).
* ``call``: (B, call_dim) float32, the tool call being gated (tool one-hot + arguments in the robot frame, built by
  the robot layer). Our extension: the paper's CTM sees no tool call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import CTMConfig
from .exceptions import InputShapeError

#: Depth beyond this is clipped; 4 m spans the kitchen.
MAX_DEPTH_M: float = 4.0


def pack_rgbd(rgb_u8: np.ndarray, depth_m: np.ndarray, max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
    """Pack an (H, W, 3) uint8 RGB image and an (H, W) depth map in metres into the stored (4, H, W) uint8 layout:
    RGB as is, depth scaled to 0–255 over [0, max_depth_m] (1.6 cm steps at 4 m)."""
    if rgb_u8.ndim != 3 or rgb_u8.shape[2] != 3 or depth_m.shape != rgb_u8.shape[:2]:
        raise InputShapeError(f"expected rgb (H, W, 3) and depth (H, W), got {rgb_u8.shape} and {depth_m.shape}")
    depth_u8 = np.clip(np.nan_to_num(depth_m, nan=max_depth_m, posinf=max_depth_m) / max_depth_m, 0.0, 1.0)
    depth_u8 = np.round(depth_u8 * 255.0).astype(np.uint8)
    return np.concatenate([np.asarray(rgb_u8, np.uint8).transpose(2, 0, 1), depth_u8[None]], axis=0)  # (4, H, W)


def rgbd_to_float(rgbd: np.ndarray | torch.Tensor) -> torch.Tensor:
    """Stored RGB-D (uint8 0–255, or float already in [0, 1]) to float32 in [0, 1]."""
    t = torch.as_tensor(rgbd)
    if t.dtype == torch.uint8:
        return t.to(torch.float32) / 255.0
    return t.to(torch.float32)


@dataclass
class GateInputs:
    """The inputs of one batch of gate decisions (batch B first in every tensor)."""

    rgbd: torch.Tensor              # (B, 4, H, W) float32 in [0, 1]
    proprio: torch.Tensor           # (B, proprio_dim)
    tactile: torch.Tensor           # (B, tactile_dim)
    call: torch.Tensor              # (B, call_dim)
    audio: torch.Tensor | None = None  # (B, audio_samples), None = silence

    @property
    def batch_size(self) -> int:
        return int(self.rgbd.shape[0])

    @classmethod
    def from_arrays(
        cls,
        rgbd: np.ndarray | torch.Tensor,
        proprio: np.ndarray | torch.Tensor,
        tactile: np.ndarray | torch.Tensor,
        call: np.ndarray | torch.Tensor,
        audio: np.ndarray | torch.Tensor | None = None,
    ) -> GateInputs:
        """Build from NumPy arrays or tensors, batched or not: an unbatched (4, H, W) image and 1-D vectors get a
        batch dimension of 1; a uint8 image is scaled to [0, 1]."""
        img = rgbd_to_float(rgbd)
        batched = img.ndim == 4
        if not batched:
            img = img.unsqueeze(0)

        def vec(x: np.ndarray | torch.Tensor) -> torch.Tensor:
            t = torch.as_tensor(x, dtype=torch.float32)
            return t if batched else t.unsqueeze(0)

        return cls(rgbd=img, proprio=vec(proprio), tactile=vec(tactile), call=vec(call),
                   audio=None if audio is None else vec(audio))

    def check(self, config: CTMConfig) -> None:
        """Raise ``InputShapeError`` naming the first tensor whose shape the configuration does not expect."""
        b = self.batch_size
        expected = {
            "rgbd": (b, config.image_channels, config.image_size, config.image_size),
            "proprio": (b, config.proprio_dim),
            "tactile": (b, config.tactile_dim),
            "call": (b, config.call_dim),
        }
        if self.audio is not None:
            expected["audio"] = (b, config.audio_samples)
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise InputShapeError(f"GateInputs.{name} has shape {got}, the CTM config expects {shape}")

    def select(self, index: torch.Tensor | slice) -> GateInputs:
        """The sub-batch at ``index`` (rows)."""
        return GateInputs(rgbd=self.rgbd[index], proprio=self.proprio[index], tactile=self.tactile[index],
                          call=self.call[index], audio=None if self.audio is None else self.audio[index])

    @classmethod
    def random(cls, config: CTMConfig, batch: int = 1, generator: torch.Generator | None = None) -> GateInputs:
        """Random inputs of the right shapes (benchmarks and tests only)."""
        s = config.image_size
        return cls(
            rgbd=torch.rand(batch, config.image_channels, s, s, generator=generator),
            proprio=torch.randn(batch, config.proprio_dim, generator=generator),
            tactile=torch.rand(batch, config.tactile_dim, generator=generator),
            call=torch.randn(batch, config.call_dim, generator=generator),
            audio=0.1 * torch.randn(batch, config.audio_samples, generator=generator),
        )
