"""Emotional state loop: the affect decoder and the certainty modulator.

    e = tanh(W2 tanh(W1 S)),    W1 ∈ R^{32×P}, W2 ∈ R^{8×32}          (affect, 8-dim)
    ε = min(ε0 (1 + α ‖e‖₂), ε_cap),  ε_cap < 1                        (halting threshold)

The paper's ε0(1 + α‖e‖) passes 1 once ‖e‖ > 2/3 with its own constants, and a certainty in [0, 1] can then never
reach it; the cap keeps halting possible.

What ‖e‖ means here: the risk of the call being decided. The paper gives the affect no target, and a decoder with
none is a random projection of the synchrony (as the first version was). Training (``training/train.py``) gives it
one: at the end of every slab, where the runtime reads it, e is decoded from the consensus synchrony
S_merged = Σ_k c_k S_k / Σ_k c_k, and ‖e‖ is regressed toward

    ‖e‖* = e_max · 1[outcome ≠ success],    e_max = (ε_cap/ε0 − 1)/α    (0.533 with ε0 0.75, α 0.5, cap 0.95)

with the loss term λ · mean_slabs (‖e‖ − ‖e‖*)². So ε stays at ε0 on a call that looks like it will succeed (it can
halt after one slab once a branch is ε0-certain) and reaches the cap on one that looks unsafe or doomed to fail, where
the gate thinks to the slab limit unless a branch is very certain. e_max is the smallest norm at which ε hits the
cap; a larger ‖e‖ changes nothing at run time. The target uses the ε0, α and cap the model was trained with; a gate
run with other runtime values keeps the same ‖e‖, and its ε moves accordingly.

W2 starts small so that an untrained decoder's ‖e‖ starts around 0.2 and ε between ε0 and the cap rather than pinned
at the cap.
"""

from __future__ import annotations

import torch
from torch import nn

from .config import CTMConfig


class AffectDecoder(nn.Module):
    """e = tanh(W2 tanh(W1 S))."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.W1 = nn.Linear(config.n_pairs, config.affect_hidden, bias=False)
        self.W2 = nn.Linear(config.affect_hidden, config.affect_dim, bias=False)
        nn.init.normal_(self.W2.weight, std=0.025)

    def forward(self, sync: torch.Tensor) -> torch.Tensor:
        """S (..., P) → e (..., 8)."""
        return torch.tanh(self.W2(torch.tanh(self.W1(sync))))


class CertaintyModulator(nn.Module):
    """ε = min(ε0 (1 + α‖e‖₂), ε_cap). No parameters; ε0, α and the cap are runtime settings."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.epsilon0, self.alpha, self.cap = config.epsilon0, config.epsilon_alpha, config.epsilon_cap

    def forward(self, affect: torch.Tensor) -> torch.Tensor:
        """e (..., 8) → ε (...)."""
        return (self.epsilon0 * (1.0 + self.alpha * affect.norm(dim=-1))).clamp(max=self.cap)
