"""Neural synchronisation over fixed neuron pairs, with a learnable decay per pair (the paper's "sync rank-1
updater", in the official CTM's recursive form).

For pair k = (i_k, j_k) and decay r_k = exp(−θ_k), θ_k clamped to [0, 15]:

    α_k ← r_k α_k + z_{i_k} z_{j_k}
    β_k ← r_k β_k + 1
    S_k = α_k / √β_k          ("sqrt_beta", official CTM: stays bounded as ticks accumulate)
    S_k = α_k                 ("raw", the paper's decayed sum  S_k ← r^L S_k + Σ_j r^{L−j} z_{j,i_k} z_{j,j_k})

β does not depend on z, so it is not accumulated: after t ticks β_k = Σ_{τ<t} r_k^τ = (1 − r_k^t)/(1 − r_k), read in
that closed form (one accumulator fewer per tick).

Over one slab of L ticks the recursion is exactly the paper's slab form; it is run tick by tick so that the
certainty can be read at any tick (the training loss needs every tick).

Pairs: ``pairing="random"`` (the default, as the official CTM) draws P pairs uniformly with a fixed seed;
``pairing="paper"`` uses the paper code's (i, 7i mod D), i = 0 … P−1. Either way they are buffers, saved with the
weights, so a loaded model reads the pairs it was trained with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .config import CTMConfig

THETA_MAX: float = 15.0


def neuron_pairs(config: CTMConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The P fixed pairs (left, right), two (P,) int64 tensors of neuron indices."""
    d, p = config.n_neurons, config.n_pairs
    if config.pairing == "paper":
        left = np.arange(p)
        right = (7 * left) % d
    else:
        rng = np.random.default_rng(config.pair_seed)
        left = rng.integers(0, d, size=p)
        right = rng.integers(0, d, size=p)
    return torch.as_tensor(left, dtype=torch.int64), torch.as_tensor(right, dtype=torch.int64)


@dataclass
class SyncState:
    """The running sums of one decision."""

    alpha: torch.Tensor  # (B, K, P) decayed Σ z_i z_j
    ticks: int           # t, which fixes β = Σ_{τ<t} r^τ


class Synchrony(nn.Module):
    """S = α/√β (or α) over fixed pairs with a learnable decay r = exp(−θ), θ ∈ [0, 15]."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.normalise = config.sync_norm == "sqrt_beta"
        left, right = neuron_pairs(config)
        self.register_buffer("left", left)
        self.register_buffer("right", right)
        theta0 = -math.log(config.decay_init)
        self.theta = nn.Parameter(torch.full((config.n_pairs,), theta0))  # (P,)

    def decay(self) -> torch.Tensor:
        """r = exp(−clamp(θ, 0, 15)), (P,)."""
        return torch.exp(-self.theta.clamp(0.0, THETA_MAX))

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep θ itself inside [0, 15] after an optimiser step (as the official CTM does), so a θ pushed past a bound
        is not stuck where the clamp's gradient is zero."""
        self.theta.clamp_(0.0, THETA_MAX)

    def init_state(self, batch: int, branches: int) -> SyncState:
        """α = 0, t = 0: no evidence yet."""
        return SyncState(alpha=self.theta.new_zeros(batch, branches, self.theta.shape[0]), ticks=0)

    def update(self, state: SyncState, z: torch.Tensor, r: torch.Tensor | None = None) -> SyncState:
        """One tick: α ← rα + z_i z_j (and t ← t + 1). z (B, K, D); pass ``decay()`` once per decision as r."""
        r = self.decay() if r is None else r                                     # (P,)
        z_i, z_j = z.index_select(-1, self.left), z.index_select(-1, self.right)  # (B, K, P) each
        return SyncState(alpha=torch.addcmul(r * state.alpha, z_i, z_j), ticks=state.ticks + 1)

    def beta(self, ticks: int) -> torch.Tensor:
        """β after t ticks, Σ_{τ<t} r^τ = (1 − r^t)/(1 − r) = expm1(−θt)/expm1(−θ), and t where θ = 0 (r = 1). (P,)"""
        theta = self.theta.clamp(0.0, THETA_MAX)
        flat = theta < 1e-7
        safe = torch.where(flat, torch.ones_like(theta), theta)  # keeps the unused branch (and its gradient) finite
        return torch.where(flat, torch.full_like(theta, float(ticks)), torch.expm1(-safe * ticks) / torch.expm1(-safe))

    def read(self, state: SyncState) -> torch.Tensor:
        """S, (B, K, P). Undefined before the first tick (β = 0)."""
        if self.normalise:
            return state.alpha / self.beta(state.ticks).sqrt()
        return state.alpha

    def of_state(self, z: torch.Tensor) -> torch.Tensor:
        """S after a single tick at z (α = z_i z_j, β = 1: both normalisations agree). z (..., D) → (..., P).
        Seeds the timeout cache from the start state before any decision has run."""
        return z[..., self.left] * z[..., self.right]
