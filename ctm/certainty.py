"""Certainty estimator: the output head and its normalised-entropy certainty.

    logits = s · W_c S,   W_c ∈ R^{C×P},  s = logit_scale
    c = 1 − H(softmax(logits)) / log C,   H(p) = −Σ_i p_i log p_i

c is 1 for a one-hot prediction and 0 for the uniform one.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .config import CTMConfig


def normalised_certainty(logits: torch.Tensor) -> torch.Tensor:
    """c = 1 − H(softmax(logits))/log C over the last dimension; (..., C) → (...)."""
    log_p = torch.log_softmax(logits, dim=-1)
    entropy = -(log_p.exp() * log_p).sum(-1)
    return 1.0 - entropy / math.log(logits.shape[-1])


class CertaintyHead(nn.Module):
    """logits = s · W_c S (no bias, as the paper writes it)."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.scale = config.logit_scale
        self.W_c = nn.Linear(config.n_pairs, config.n_classes, bias=False)
        # With the scale in front, the default init would start at logits of several units and a confident, wrong
        # certainty; this one starts near logits ~ |S|.
        nn.init.normal_(self.W_c.weight, std=1.0 / (self.scale * math.sqrt(config.n_pairs)))

    def forward(self, sync: torch.Tensor) -> torch.Tensor:
        """S (..., P) → logits (..., C)."""
        return self.scale * self.W_c(sync)
