"""Synapse operator: the neurons' shared input layer.

    z̃_t = tanh(W_s [z_{t−1} ‖ f]),    W_s : R^{D+256} → R^D

z̃_t is the neurons' pre-activation at tick t; it is what enters each neuron's FIFO history.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import CTMConfig
from .initialisation import tanh_layer_init


class Synapse(nn.Module):
    """z̃_t = tanh(W_s [z_{t−1} ‖ f]).

    W_s is stored as one ``nn.Linear`` over the concatenation (so the equation is literally the layer), but a decision
    holds f fixed over all its ticks, so ``drive(f)`` computes the f-half once and ``forward`` adds only the z-half per
    tick: the same matrix product, split where it is cheaper.
    """

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.n_neurons = config.n_neurons
        self.linear = tanh_layer_init(nn.Linear(config.n_neurons + config.fused_dim, config.n_neurons))

    def drive(self, f: torch.Tensor) -> torch.Tensor:
        """The constant part W_s[:, D:] f + b of one decision. f: (B, 256) → (B, 1, D), broadcast over branches."""
        w_f = self.linear.weight[:, self.n_neurons:]            # (D, 256)
        return (f @ w_f.T + self.linear.bias).unsqueeze(1)     # (B, 1, D)

    def state_weight(self) -> torch.Tensor:
        """W_s[:, :D], the part applied to z_{t−1}; (D, D)."""
        return self.linear.weight[:, : self.n_neurons]

    def forward(self, z_prev: torch.Tensor, drive: torch.Tensor, w_z: torch.Tensor | None = None) -> torch.Tensor:
        """z_prev: (B, K, D) post-activations of tick t−1; drive: (B, 1, D) from ``drive(f)`` → z̃_t (B, K, D).
        Pass ``state_weight()`` once per decision as w_z to skip re-slicing W_s every tick."""
        w_z = self.state_weight() if w_z is None else w_z      # (D, D)
        return torch.tanh(F.linear(z_prev, w_z) + drive)        # (B, K, D)

    def reference(self, z_prev: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
        """The equation as written, tanh(W_s [z ‖ f]); z_prev (B, K, D), f (B, 256). For tests."""
        f_k = f.unsqueeze(1).expand(-1, z_prev.shape[1], -1)    # (B, K, 256)
        return torch.tanh(self.linear(torch.cat([z_prev, f_k], dim=-1)))
