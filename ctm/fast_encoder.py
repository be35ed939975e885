"""The perception encoder of the gate's fast path (:mod:`.fast`): ``PerceptionEncoder.forward`` restated with
constants built once per set of weights.

* the convolutions run channels-last (PyTorch's NCHW path for a batch of one is two to three times slower at these
  sizes), GroupNorm + ReLU and the residual add in place;
* each ``nn.Linear`` as (bias, Wᵀ) for one ``torch.addmm``; the feature normalisers' mean, std and clamp as tensors;
* the audio latent of silence computed once: the simulation's microphone is silent, and that latent is a function
  of the weights alone.

A module of a type it does not know raises :class:`Unsupported`, and :class:`~.fast.InferencePlan` then calls the
perception module as it is.
"""

from __future__ import annotations

import torch
from torch import nn

from .encoders import (
    CallEncoder,
    FusionDense,
    JointAngleMLP,
    PerceptionEncoder,
    ResidualBlock,
    SpectroCNN,
    VisionBackbone,
    pool_views,
    vision_batch,
)
from .sensors import GateInputs


class Unsupported(Exception):
    """A module the fast path does not know; the plan falls back to calling it."""


def _exact(module: nn.Module, cls: type) -> None:
    if type(module) is not cls:
        raise Unsupported(f"{type(module).__name__} is not {cls.__name__}")


def _conv(conv: nn.Module) -> tuple:
    _exact(conv, nn.Conv2d)
    if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
        raise Unsupported("conv padding")
    weight = conv.weight.detach().contiguous(memory_format=torch.channels_last)
    bias = None if conv.bias is None else conv.bias.detach()
    return weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups


def _group_norm(norm: nn.Module) -> tuple:
    """The arguments of ``torch.group_norm`` (what ``F.group_norm`` calls, without its Python checks)."""
    _exact(norm, nn.GroupNorm)
    weight = None if norm.weight is None else norm.weight.detach()
    bias = None if norm.bias is None else norm.bias.detach()
    return norm.num_groups, weight, bias, norm.eps, False


class _ConvStack:
    """The ``_down`` blocks (conv, GroupNorm, ReLU) and ``ResidualBlock``s of an encoder, run channels-last with the
    GroupNorm output's ReLU and the residual add in place."""

    def __init__(self, features: nn.Sequential) -> None:
        self.steps: list[tuple] = []
        for block in features:
            if isinstance(block, ResidualBlock):
                _exact(block, ResidualBlock)
                self.steps.append((_conv(block.conv1), _group_norm(block.norm1),
                                   _conv(block.conv2), _group_norm(block.norm2)))
            elif type(block) is nn.Sequential and len(block) == 3 and type(block[2]) is nn.ReLU:
                self.steps.append((_conv(block[0]), _group_norm(block[1])))
            else:
                raise Unsupported(f"feature block {type(block).__name__}")

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        for step in self.steps:
            if len(step) == 2:                                   # relu(GN(conv(x)))
                conv, norm = step
                x = torch.group_norm(torch.conv2d(x, *conv), *norm).relu_()
            else:                                                # relu(x + GN(conv(relu(GN(conv(x))))))
                conv1, norm1, conv2, norm2 = step
                h = torch.group_norm(torch.conv2d(x, *conv1), *norm1).relu_()
                x = torch.group_norm(torch.conv2d(h, *conv2), *norm2).add_(x).relu_()
        return x


def _linear(linear: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """(bias, Wᵀ) of an nn.Linear with a bias, for ``torch.addmm``."""
    _exact(linear, nn.Linear)
    if linear.bias is None:
        raise Unsupported("linear without bias")
    return linear.bias.detach(), linear.weight.detach().T.contiguous()


def _mlp(net: nn.Module) -> tuple[tuple, tuple]:
    """Linear, ReLU, Linear."""
    if type(net) is not nn.Sequential or len(net) != 3 or type(net[1]) is not nn.ReLU:
        raise Unsupported("MLP layout")
    return _linear(net[0]), _linear(net[2])


class FastEncoder:
    """``PerceptionEncoder.forward`` with the constants above; the audio latent of silence is computed once."""

    def __init__(self, perception: nn.Module) -> None:
        _exact(perception, PerceptionEncoder)
        _exact(perception.vision, VisionBackbone)
        if perception.audio is not None:
            _exact(perception.audio, SpectroCNN)
        _exact(perception.proprio, JointAngleMLP)
        _exact(perception.fusion, FusionDense)
        self.audio_samples = perception.config.audio_samples
        self.vision = _ConvStack(perception.vision.features)
        self.vision_proj = _linear(perception.vision.proj)
        self.vision_pool = perception.vision.pool
        self.vision_zoom = perception.vision.zoom
        self.audio = self.spectrogram = self.audio_proj = self.silence = None
        if perception.audio is not None:  # audio_dim 0: no microphone branch
            self.spectrogram = perception.audio.spectrogram
            self.audio = _ConvStack(perception.audio.features)
            self.audio_proj = _linear(perception.audio.proj)
            # y_aud of an all-zero buffer, exactly as the module computes it
            self.silence = perception.audio(perception.vision.proj.weight.new_zeros(1, self.audio_samples)).detach()
        p = perception.proprio
        self.proprio_norm = (p.norm.mean.detach(), p.norm.std.detach())
        self.proprio_mlp = _mlp(p.net)
        self.call_norm = self.call_mlp = None
        if perception.call is not None:
            _exact(perception.call, CallEncoder)
            self.call_norm = (perception.call.norm.mean.detach(), perception.call.norm.std.detach())
            self.call_mlp = _mlp(perception.call.net)
        self.fusion = _linear(perception.fusion.linear)
        self.half, self.two, self.six = (torch.tensor(v) for v in (0.5, 2.0, 6.0))
        self.low, self.high = torch.tensor(-10.0), torch.tensor(10.0)              # FeatureNormaliser's clamp

    def _normalised_mlp(self, x: torch.Tensor, norm: tuple, mlp: tuple) -> torch.Tensor:
        """tanh(W_2 relu(W_1 clamp((x − μ)/σ, −10, 10))); x is a fresh tensor (modified in place)."""
        (b1, w1), (b2, w2) = mlp
        x = x.sub_(norm[0]).div_(norm[1]).clamp_(self.low, self.high)
        return torch.addmm(b2, torch.addmm(b1, x, w1).relu_(), w2).tanh_()

    def __call__(self, inputs: GateInputs) -> torch.Tensor:
        rgbd = inputs.rgbd
        view = vision_batch(rgbd, self.vision_zoom)
        x = torch.empty_like(view, memory_format=torch.channels_last).copy_(view).sub_(self.half)  # centred
        h = self.vision(x)
        pooled = pool_views(h, self.vision_pool, self.vision_zoom)
        y_vis = torch.addmm(self.vision_proj[0], pooled, self.vision_proj[1]).tanh_()
        latents = [y_vis]
        if self.audio is not None and inputs.audio is None:
            latents.append(self.silence.expand(rgbd.shape[0], -1))
        elif self.audio is not None:
            spec = self.spectrogram(inputs.audio).unsqueeze(1).add_(self.two).div_(self.six)
            h = self.audio(spec.contiguous(memory_format=torch.channels_last))
            latents.append(torch.addmm(self.audio_proj[0], h.mean(dim=(2, 3)), self.audio_proj[1]).tanh_())
        latents.append(self._normalised_mlp(torch.cat([inputs.proprio, inputs.tactile], dim=-1), self.proprio_norm,
                                            self.proprio_mlp))
        if self.call_mlp is not None:
            latents.append(self._normalised_mlp(inputs.call.clone(), self.call_norm, self.call_mlp))
        return torch.addmm(self.fusion[0], torch.cat(latents, dim=-1), self.fusion[1]).tanh_()


__all__ = ["FastEncoder", "Unsupported"]
