"""Slab builder's branches: K start states that really differ, run as one batched tensor.

Branch k of a decision starts from the carried thought state plus its own learned offset and its own noise:

    z_0^{(k)} = z + δ_k + σ ξ_k,       H_0^{(k)} = H + Δ_k + σ Ξ_k,      ξ, Ξ ~ N(0, 1)

The offsets δ_k, Δ_k are parameters (initialised apart, trained by the loss on every branch), so the branches differ
even with σ = 0; the noise keeps them exploring around those starts. All K branches then tick as a (B, K, D) tensor:
the branch dimension is a batch dimension, not a Python loop (the paper's "parallel" branches were sequential,
identical copies).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from .config import CTMConfig


@dataclass
class ThoughtState:
    """The CTM state carried from one decision to the next (the "continuous" thinking)."""

    z: torch.Tensor        # (B, D) post-activations
    history: torch.Tensor  # (B, D, M) pre-activation FIFO

    def clone(self) -> ThoughtState:
        return ThoughtState(self.z.clone(), self.history.clone())


class BranchStarts(nn.Module):
    """The learned start state (z*, H*) and the per-branch offsets (δ_k, Δ_k)."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        d, m, k = config.n_neurons, config.memory, config.n_branches
        self.noise_std = config.branch_noise_std
        bound = math.sqrt(1.0 / (d + m))  # the official CTM's start-state init range
        self.z_start = nn.Parameter(torch.empty(d).uniform_(-bound, bound))            # (D,)
        self.history_start = nn.Parameter(torch.empty(d, m).uniform_(-bound, bound))   # (D, M)
        self.z_offset = nn.Parameter(0.1 * torch.randn(k, d))                           # (K, D)
        self.history_offset = nn.Parameter(0.1 * torch.randn(k, d, m))                  # (K, D, M)

    def start_state(self, batch: int = 1) -> ThoughtState:
        """The learned start state (z*, H*), what ``reset()`` returns to. → z (B, D), history (B, D, M)."""
        return ThoughtState(self.z_start.expand(batch, -1).clone(),
                            self.history_start.expand(batch, -1, -1).clone())

    def forward(
        self,
        state: ThoughtState,
        branches: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Branch starts from a carried state. state.z (B, D) or (1, D) → z (B', K, D), history (B', K, D, M).

        ``branches`` selects a subset of branch indices (default all K; the benchmark runs them one at a time);
        ``generator`` makes the noise reproducible.
        """
        idx = torch.arange(self.z_offset.shape[0]) if branches is None else branches
        z = state.z.unsqueeze(1) + self.z_offset[idx]                      # (B, K, D)
        history = state.history.unsqueeze(1) + self.history_offset[idx]    # (B, K, D, M)
        if noise and self.noise_std > 0.0:
            z = z + self.noise_std * torch.randn(z.shape, generator=generator, dtype=z.dtype)
            history = history + self.noise_std * torch.randn(history.shape, generator=generator, dtype=z.dtype)
        return z, history
