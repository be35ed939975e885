"""Perception encoder: one encoder per modality, then the fusion dense layer.

Each modality follows the paper's form ``y = tanh(W x)`` at its output: a small residual CNN for RGB-D
(4×64×64 → 128), the joint-angle MLP for proprio ⊕ tactile (→ 32), an STFT log-spectrogram CNN for audio (→ 64), and

    f = tanh(W_f [y_vis ‖ y_aud ‖ y_pro ‖ y_call])        (224 + 32 → 256)

``y_call`` is our extension, not in the paper: an MLP encoding of the tool call being gated, so that the CTM predicts
the outcome of *that* call. With ``call_latent_dim = 0`` the call is dropped and the fusion is the paper's 224 → 256.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import CTMConfig
from .initialisation import tanh_layer_init
from .sensors import GateInputs


class FeatureNormaliser(nn.Module):
    """x̂ = clamp((x − μ) / σ, −10, 10), with μ and σ fitted on the training set and stored with the weights.

    Joint velocities, touch forces and call arguments come in very different units; a fitted affine keeps the MLPs
    well conditioned. σ has a floor and x̂ is clamped because a feature constant in training (a tool never seen)
    would otherwise blow up to ±1/σ_floor at inference.
    """

    def __init__(self, dim: int, std_floor: float = 1e-2) -> None:
        super().__init__()
        self.std_floor = std_floor
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    @torch.no_grad()
    def fit(self, x: torch.Tensor) -> None:
        """Set μ, σ from an (N, dim) sample."""
        self.mean.copy_(x.mean(0))
        self.std.copy_(x.std(0, unbiased=False).clamp_min(self.std_floor))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.mean) / self.std).clamp(-10.0, 10.0)


class ResidualBlock(nn.Module):
    """y = relu(x + GN(conv(relu(GN(conv(x))))))  (a ResNet basic block; GroupNorm so batch size 1 behaves as
    training)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(4, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(4, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(x + self.norm2(self.conv2(h)))


def _down(c_in: int, c_out: int) -> nn.Sequential:
    """Stride-2 3×3 conv + GroupNorm + ReLU: halves the resolution."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=2, padding=1, bias=False), nn.GroupNorm(4, c_out), nn.ReLU())


def pool_vision(h: torch.Tensor, mode: str) -> torch.Tensor:
    """The camera's last feature map (B, C, s, s) pooled to a vector: ``mean``, the global average (B, C);
    ``fovea``, that and the averages over the central 4×4 and 2×2 cells (B, 3C). The view is aimed at the call's
    target, so the centre is the target and what stands within a few centimetres of it."""
    g = h.mean(dim=(2, 3))
    if mode == "mean":
        return g
    c = h.shape[-1] // 2
    return torch.cat([g, h[..., c - 2:c + 2, c - 2:c + 2].mean(dim=(2, 3)),
                      h[..., c - 1:c + 1, c - 1:c + 1].mean(dim=(2, 3))], dim=1)


def zoom_view(rgbd: torch.Tensor) -> torch.Tensor:
    """The central half of each view (B, C, s, s), bilinearly upsampled to s × s: a 2× digital zoom on what the
    camera is aimed at (``CTMConfig.vision_zoom``). No new pixels, but the CNN's 3×3 kernels and its 8×8 map then
    resolve the centre twice as finely: a gap of one pixel between the target and its neighbour becomes two."""
    s = rgbd.shape[-1]
    q = s // 4
    return F.interpolate(rgbd[..., q:s - q, q:s - q], size=(s, s), mode="bilinear", align_corners=False)


def vision_batch(rgbd: torch.Tensor, zoom: bool) -> torch.Tensor:
    """What the camera's CNN runs on: the views (B, C, s, s), and with ``zoom`` their :func:`zoom_view` after them
    in the same batch (2B, C, s, s)."""
    return torch.cat([rgbd, zoom_view(rgbd)]) if zoom else rgbd


def pool_views(h: torch.Tensor, mode: str, zoom: bool) -> torch.Tensor:
    """:func:`pool_vision` of the CNN's output on a :func:`vision_batch`: with ``zoom`` each view's and its zoom's
    pooled features side by side (B, 2 × pooled)."""
    if not zoom:
        return pool_vision(h, mode)
    view, zoomed = h.chunk(2)
    return torch.cat([pool_vision(view, mode), pool_vision(zoomed, mode)], dim=1)


#: Pooled widths per channel of the vision features, by ``CTMConfig.vision_pool``.
POOLED_PER_CHANNEL = {"mean": 1, "fovea": 3}


class VisionBackbone(nn.Module):
    """Residual CNN for the head camera: y_vis = tanh(W_v pool(CNN(rgbd))).

    (B, 4, 64, 64) → 32² ×16 → 16² ×32 (+ residual block) → 8² ×64 (+ residual block) → pooled (global average,
    and with ``vision_pool="fovea"`` the central cells' too, :func:`pool_vision`) → 128. With ``vision_zoom``
    the same CNN also sees the view's centre at twice the scale (:func:`zoom_view`), pooled the same way beside it.
    Kept this small so one decision fits a few milliseconds on one CPU thread.
    """

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.pool = config.vision_pool
        self.features = nn.Sequential(
            _down(config.image_channels, 16),
            _down(16, 32), ResidualBlock(32),
            _down(32, 64), ResidualBlock(64),
        )
        self.zoom = config.vision_zoom
        views = 2 if self.zoom else 1
        self.proj = tanh_layer_init(nn.Linear(64 * POOLED_PER_CHANNEL[self.pool] * views, config.vision_dim))

    def forward(self, rgbd: torch.Tensor) -> torch.Tensor:
        h = self.features(vision_batch(rgbd, self.zoom) - 0.5)   # (B or 2B, 64, H/8, W/8); centring the [0, 1] input
        return torch.tanh(self.proj(pool_views(h, self.pool, self.zoom)))  # (B, vision_dim)


class JointAngleMLP(nn.Module):
    """Proprioception ⊕ touch: y_pro = tanh(W_2 relu(W_1 norm([q, dq, pose ‖ tactile])))  → 32."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        d_in = config.proprio_dim + config.tactile_dim
        self.norm = FeatureNormaliser(d_in)
        self.net = nn.Sequential(nn.Linear(d_in, 64), nn.ReLU(),
                                 tanh_layer_init(nn.Linear(64, config.proprio_latent_dim)))

    def forward(self, proprio: torch.Tensor, tactile: torch.Tensor) -> torch.Tensor:
        x = self.norm(torch.cat([proprio, tactile], dim=-1))  # (B, proprio_dim + tactile_dim)
        return torch.tanh(self.net(x))                         # (B, proprio_latent_dim)


class LogSpectrogram(nn.Module):
    """X = STFT(x) with a Hann window; returns log(|X|² + 1e-6), (B, n_fft/2 + 1, frames).

    The 1e-6 floor is what keeps silence (an all-zero buffer, the simulation's normal case) finite: it maps to the
    constant log(1e-6) instead of −inf.
    """

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.n_fft, self.hop = config.stft_n_fft, config.stft_hop
        self.register_buffer("window", torch.hann_window(self.n_fft), persistent=False)

    def forward(self, audio: torch.Tensor) -> torch.Tensor:
        spec = torch.stft(audio, self.n_fft, hop_length=self.hop, window=self.window, center=True,
                          return_complex=True)        # (B, F, T) complex
        power = spec.real.square() + spec.imag.square()
        return torch.log(power + 1e-6)                # (B, F, T)


class SpectroCNN(nn.Module):
    """Audio: y_aud = tanh(W_a GAP(CNN((log|STFT(x)|² + 2) / 6)))  → 64.

    The fixed affine maps the log-power range of a [-1, 1] signal (about −14 … +10) to roughly [−2, 2].
    """

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.spectrogram = LogSpectrogram(config)
        self.features = nn.Sequential(_down(1, 8), _down(8, 16), _down(16, 32))
        self.proj = tanh_layer_init(nn.Linear(32, config.audio_dim))

    def forward(self, audio: torch.Tensor) -> torch.Tensor:
        spec = (self.spectrogram(audio).unsqueeze(1) + 2.0) / 6.0  # (B, 1, F, T)
        h = self.features(spec)                                      # (B, 32, F/8, T/8)
        return torch.tanh(self.proj(h.mean(dim=(2, 3))))             # (B, audio_dim)


class CallEncoder(nn.Module):
    """Our extension (not in the paper): y_call = tanh(W_2 relu(W_1 norm(call))), the tool call being gated."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.norm = FeatureNormaliser(config.call_dim)
        self.net = nn.Sequential(nn.Linear(config.call_dim, 64), nn.ReLU(),
                                 tanh_layer_init(nn.Linear(64, config.call_latent_dim)))

    def forward(self, call: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(self.norm(call)))  # (B, call_latent_dim)


class FusionDense(nn.Module):
    """f = tanh(W_f [y_vis ‖ y_aud ‖ y_pro ‖ y_call]), (224 + call_latent_dim) → 256."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.linear = tanh_layer_init(nn.Linear(config.modality_dim, config.fused_dim))

    def forward(self, latents: list[torch.Tensor]) -> torch.Tensor:
        return torch.tanh(self.linear(torch.cat(latents, dim=-1)))  # (B, fused_dim)


class PerceptionEncoder(nn.Module):
    """Sensor reads (and the gated call) → the fused perception vector f, (B, 256)."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.config = config
        self.vision = VisionBackbone(config)
        self.audio = SpectroCNN(config) if config.audio_dim > 0 else None
        self.proprio = JointAngleMLP(config)
        self.call = CallEncoder(config) if config.call_latent_dim > 0 else None
        self.fusion = FusionDense(config)

    def forward(self, inputs: GateInputs) -> torch.Tensor:
        latents = [self.vision(inputs.rgbd)]
        if self.audio is not None:
            audio = inputs.audio
            if audio is None:
                audio = inputs.rgbd.new_zeros(inputs.batch_size, self.config.audio_samples)  # silence
            latents.append(self.audio(audio))
        latents.append(self.proprio(inputs.proprio, inputs.tactile))
        if self.call is not None:
            latents.append(self.call(inputs.call))
        return self.fusion(latents)  # (B, fused_dim)

    def fit_normalisation(self, proprio: torch.Tensor, tactile: torch.Tensor, call: torch.Tensor) -> None:
        """Fit the input normalisers on the training split (called once by ``train``)."""
        self.proprio.norm.fit(torch.cat([proprio, tactile], dim=-1))
        if self.call is not None:
            self.call.norm.fit(call)
