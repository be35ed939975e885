"""Weight initialisation for the layers that feed a tanh (every ``y = tanh(W x)`` of the paper)."""

from __future__ import annotations

from torch import nn


def tanh_layer_init(linear: nn.Linear) -> nn.Linear:
    """Xavier init with tanh's gain (5/3) for a layer feeding a tanh. PyTorch's default is ~3× smaller, and through
    the stack of tanh layers (encoder → fusion → synapse → neurons) the signal would then reach the synchrony vector
    at ~1 % of its range, so training would start from near-zero gradients."""
    nn.init.xavier_uniform_(linear.weight, gain=nn.init.calculate_gain("tanh"))
    if linear.bias is not None:
        nn.init.zeros_(linear.bias)
    return linear
