"""Shared fixtures of the thinking-layer tests: a small config (fast on 2 cores) and a synthetic dataset.

The synthetic dataset is a unit test of the training code, not a result: its labels are a learnable function of the
call vector only.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctm_mcp.ctm import CTMConfig, GateInputs
from ctm_mcp.ctm.training import GateDataset


def small_config(**overrides: object) -> CTMConfig:
    base = dict(n_neurons=32, n_pairs=16, memory=4, rank=4, image_size=16, proprio_dim=6, tactile_dim=4,
                call_dim=8, audio_samples=512, stft_n_fft=64, stft_hop=32, vision_dim=16, audio_dim=8,
                proprio_latent_dim=8, call_latent_dim=8, fused_dim=32, affect_hidden=8)
    return CTMConfig(**{**base, **overrides})


@pytest.fixture
def config() -> CTMConfig:
    return small_config()


@pytest.fixture
def inputs(config: CTMConfig) -> GateInputs:
    return GateInputs.random(config, 1, torch.Generator().manual_seed(1))


def synthetic_dataset(config: CTMConfig, n: int, seed: int = 0) -> GateDataset:
    """Labels from the call vector: success if c0 > 0, else infeasible if c1 > 0, else unsafe if c2 > 0, else fail
    (so every class occurs); images, proprioception and touch are noise."""
    rng = np.random.default_rng(seed)
    call = rng.normal(size=(n, config.call_dim)).astype(np.float32)
    label = np.where(call[:, 0] > 0, 0, np.where(call[:, 1] > 0, 1, np.where(call[:, 2] > 0, 2, 3))).astype(np.int64)
    s = config.image_size
    return GateDataset(
        rgbd=rng.integers(0, 256, (n, config.image_channels, s, s), dtype=np.uint8),
        proprio=rng.normal(size=(n, config.proprio_dim)).astype(np.float32),
        tactile=rng.random((n, config.tactile_dim)).astype(np.float32),
        call=call, label=label, scene_id=np.arange(n, dtype=np.int64) // 8,
    )


@pytest.fixture
def make_config():
    """Factory of small configs: ``make_config(n_branches=5)``."""
    return small_config


@pytest.fixture
def make_dataset():
    """Factory of synthetic datasets: ``make_dataset(config, n, seed)``."""
    return synthetic_dataset
