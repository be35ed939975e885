"""The gate's reported probabilities: the temperature and the monotone map of P(success), applied to the logits.

Two steps, both fitted after training on the validation scenes (``training/calibrate.py``) and both stored in the
weights as buffers of the model:

1. ``p = softmax(l / T)``: one temperature for all four outcomes (Guo et al. 2017).
2. ``p_s ← g(p_s)``: a strictly increasing, piecewise-linear map of P(success) through knots ``(x_k, y_k)`` from
   (0, 0) to (1, 1); the other outcomes keep their shares of what is left, ``p_o ← p_o (1 − g(p_s)) / (1 − p_s)``.
   A temperature has one degree of freedom and no intercept: it cannot lower a band of over-confident P(success)
   in the middle while leaving the ends, which is what the shipped gate's reliability diagram asked for.

Neither step moves what the gate decides on: the predicted class is the argmax of the raw logits, and the
certainty that halting and γ read is computed from the raw logits too (``runtime.py``). Because g is strictly
increasing, the order of P(success) over calls, and so its AUROC, is what step 1 left.

The identity knots ``[[0, 1], [0, 1]]`` are what a model that was never calibrated (or a weights file written
before the map existed) holds.
"""

from __future__ import annotations

import torch

from .config import OUTCOMES

SUCCESS = OUTCOMES.index("success")


def identity_knots() -> torch.Tensor:
    """The knots of g(p) = p: (2, 2), rows x and y."""
    return torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=torch.float32)


def check_knots(knots: torch.Tensor) -> None:
    """Raise ``ValueError`` unless ``knots`` is (2, K ≥ 2), from (0, 0) to (1, 1), strictly increasing in x and y."""
    if knots.ndim != 2 or knots.shape[0] != 2 or knots.shape[1] < 2:
        raise ValueError(f"success knots must have shape (2, K >= 2), not {tuple(knots.shape)}")
    x, y = knots[0].double(), knots[1].double()
    if not bool(torch.isfinite(knots).all()):
        raise ValueError("success knots must be finite")
    if float(x[0]) != 0.0 or float(x[-1]) != 1.0 or float(y[0]) != 0.0 or float(y[-1]) != 1.0:
        raise ValueError("success knots must run from (0, 0) to (1, 1)")
    if not bool((x[1:] > x[:-1]).all() and (y[1:] > y[:-1]).all()):
        raise ValueError("success knots must be strictly increasing in x and in y")


def interpolate(p: torch.Tensor, knots: torch.Tensor) -> torch.Tensor:
    """g(p): piecewise-linear through ``knots`` (2, K), for p in [0, 1] (any shape)."""
    x, y = knots[0].to(p.dtype), knots[1].to(p.dtype)
    p = p.clamp(0.0, 1.0)
    i = torch.searchsorted(x, p.contiguous(), right=True).clamp(1, x.numel() - 1)
    x0, x1, y0, y1 = x[i - 1], x[i], y[i - 1], y[i]
    return y0 + (p - x0) * (y1 - y0) / (x1 - x0)


def remap_success(probs: torch.Tensor, knots: torch.Tensor) -> torch.Tensor:
    """``probs`` (…, C) with P(success) replaced by g(P(success)) and the other outcomes rescaled to fill the rest
    in the same proportions (evenly when P(success) was 1)."""
    if knots.shape[1] == 2:  # (0, 0) and (1, 1) alone (check_knots): the identity
        return probs
    p_s = probs[..., SUCCESS]
    g = interpolate(p_s, knots)
    rest = 1.0 - p_s
    others = probs.clone()
    others[..., SUCCESS] = 0.0
    n_other = probs.shape[-1] - 1
    even = torch.full_like(others, 1.0 / n_other)
    even[..., SUCCESS] = 0.0
    share = torch.where((rest > 1e-12).unsqueeze(-1), others / rest.clamp_min(1e-12).unsqueeze(-1), even)
    out = share * (1.0 - g).unsqueeze(-1)
    out[..., SUCCESS] = g
    return out


def reported_probabilities(logits: torch.Tensor, temperature: torch.Tensor, knots: torch.Tensor) -> torch.Tensor:
    """softmax(logits / T) with P(success) mapped through g: what a verdict reports, (…, C)."""
    return remap_success(torch.softmax(logits / temperature, dim=-1), knots)
