"""Neuron-level models: each neuron reads its own FIFO history of pre-activations with private weights.

    H_t^{(d)} = [z̃_{t−M+1}^{(d)}, …, z̃_t^{(d)}]                       (FIFO, last M pre-activations of neuron d)
    z_t^{(d)} = tanh(b0_d + Σ_m (A Bᵀ)_{d,m} H_{t,m}^{(d)}),   A ∈ R^{D×r}, B ∈ R^{M×r}

Neuron d's weight vector over its history is row d of the D×M matrix A Bᵀ: private to the neuron, but the D rows
are parameterised with rank r, so the layer has (D + M) r + D parameters instead of D M + D (the paper's "low-rank
μ-MLP"). The paper writes the factors the other way round (A ∈ R^{M×r}, B ∈ R^{D×r}); the product is the same.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import CTMConfig


def push_history(history: torch.Tensor, pre_activation: torch.Tensor) -> torch.Tensor:
    """FIFO update: drop the oldest pre-activation, append the newest.
    history (B, K, D, M), pre_activation (B, K, D) → (B, K, D, M); index M−1 is the newest."""
    return torch.cat([history[..., 1:], pre_activation.unsqueeze(-1)], dim=-1)


class LowRankNeuronModels(nn.Module):
    """z_t^{(d)} = tanh(b0_d + Σ_m (A Bᵀ)_{d,m} H_{t,m}^{(d)})."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        d, m, r = config.n_neurons, config.memory, config.rank
        # Each entry of A Bᵀ starts with variance 1/M, so a neuron's weighted sum over its M history entries has
        # about the spread of a single entry: the neuron starts neither saturated nor dead.
        self.A = nn.Parameter(torch.randn(d, r) / math.sqrt(r))         # (D, r)
        self.B = nn.Parameter(torch.randn(m, r) / math.sqrt(m))         # (M, r)
        self.b0 = nn.Parameter(torch.zeros(d))                          # (D,)

    def weights(self) -> torch.Tensor:
        """W = A Bᵀ, (D, M): row d is neuron d's private weights over its history."""
        return self.A @ self.B.T

    def forward(self, history: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """history (B, K, D, M) → post-activations z_t (B, K, D). Pass ``weights()`` once per decision to skip
        rebuilding A Bᵀ every tick."""
        w = self.weights() if weights is None else weights              # (D, M)
        return torch.tanh(self.b0 + (history * w).sum(-1))              # (B, K, D)
