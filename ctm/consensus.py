"""Consensus aggregator: confidence-weighted vote of the branches.

    S_merged = Σ_i c_i s_i / Σ_i c_i,    c_i = 1 − H(softmax(h_i)) / log C

s_i is branch i's synchrony vector and h_i its logits. The same weights merge the branches' neuron states for the
gated carry, so the state carried to the next decision is the one the verdict was read from.
"""

from __future__ import annotations

import torch

#: Guards Σ c_i when every branch is at the uniform prediction (all c_i = 0): the merge is then the plain mean.
_EPS: float = 1e-8


def consensus_weights(certainty: torch.Tensor) -> torch.Tensor:
    """w_i = c_i / Σ_j c_j over the branch dimension. certainty (B, K) → (B, K), rows summing to 1."""
    c = certainty.clamp_min(0.0) + _EPS
    return c / c.sum(dim=-1, keepdim=True)


def consensus_merge(values: torch.Tensor, certainty: torch.Tensor) -> torch.Tensor:
    """Σ_i c_i v_i / Σ_i c_i. values (B, K, ...) (synchrony (B, K, P), state (B, K, D) or history (B, K, D, M)),
    certainty (B, K) → (B, ...)."""
    w = consensus_weights(certainty)                                    # (B, K)
    w = w.reshape(w.shape + (1,) * (values.ndim - 2))                    # (B, K, 1, …)
    return (w * values).sum(dim=1)
