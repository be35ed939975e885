"""The one configuration object of the thinking layer.

Defaults are the constants of the paper's own code (see ``architecture.md``): D = 128 neurons, P = 64 synchrony
pairs, memory M = 8, rank r = 8, C = 4 logits, 6 ticks per slab, at most 3 slabs, decay 0.999, β = 0.9, ε0 = 0.75,
α = 0.5, γ = 0.45, a 0.3 s timeout and 3 branches. The paper's numbers are not results; only these constants are kept.

Fields split into two kinds. *Model* fields decide the weights (their shapes or what they were trained to mean) and
must match a weights file exactly. *Runtime* fields (``RUNTIME_FIELDS``) only steer halting and gating at inference
and may differ from the values the weights were trained with.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ctm_mcp.schemas.vocabulary import OUTCOME_CLASSES

#: The outcome classes (the vocabulary's), in logit order. The CTM predicts what will happen if the gated tool call
#: runs.
OUTCOMES: tuple[str, ...] = OUTCOME_CLASSES

#: Fields that may differ between the weights file and the running gate (see ``weights.load_weights``).
RUNTIME_FIELDS: frozenset[str] = frozenset({"epsilon0", "epsilon_alpha", "epsilon_cap", "gamma", "timeout_s"})


class CTMConfig(BaseModel):
    """Every constant of the CTM gate: architecture, halting, gating and input shapes."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    # --- tick-slab core -------------------------------------------------------------------------------------------
    n_neurons: int = Field(128, ge=2, description="D, neurons of the CTM core")
    n_pairs: int = Field(64, ge=1, description="P, fixed neuron pairs of the synchrony vector")
    memory: int = Field(8, ge=1, description="M, pre-activations each neuron remembers (FIFO history length)")
    rank: int = Field(8, ge=1, description="r, rank of the neuron-level weight matrix A Bᵀ (D×M)")
    n_classes: int = Field(4, ge=2, description="C, certainty logits; must equal len(OUTCOMES) for the gate")
    ticks_per_slab: int = Field(6, ge=1, description="L, ticks between two halting checks")
    max_slabs: int = Field(3, ge=1, description="hard limit on slabs per decision, the extra slab included")
    decay_init: float = Field(0.999, gt=0.0, le=1.0, description="initial per-pair synchrony decay r = exp(-θ)")
    sync_norm: Literal["sqrt_beta", "raw"] = Field(
        "sqrt_beta", description="'sqrt_beta': S = α/√β (official CTM, bounded); 'raw': S = α (paper's decayed sum)")
    pairing: Literal["random", "paper"] = Field(
        "random", description="'random': seeded random fixed pairs (official CTM); 'paper': pairs (i, 7i mod D)")
    pair_seed: int = Field(0, description="seed of the random pair draw")
    logit_scale: float = Field(
        8.0, gt=0.0, description="logits = scale · W_c S; 8.0 is the paper text's LOGIT_SCALE")

    # --- branches, consensus, emotional state loop ---------------------------------------------------------------
    n_branches: int = Field(3, ge=1, description="K, parallel branches run as one batched tensor")
    branch_noise_std: float = Field(
        0.1, ge=0.0, description="std of the per-call Gaussian noise added to each branch's start state")
    carry_beta: float = Field(0.9, ge=0.0, le=1.0, description="β of the gated carry z ← βz + (1-β)z̃ across calls")
    affect_dim: int = Field(8, ge=1, description="affect vector e")
    affect_hidden: int = Field(32, ge=1, description="hidden width of the affect decoder (W1 is hidden×P)")
    epsilon0: float = Field(0.75, gt=0.0, lt=1.0, description="ε0, base halting threshold on certainty")
    epsilon_alpha: float = Field(0.5, ge=0.0, description="α, sensitivity of ε to the affect norm")
    epsilon_cap: float = Field(
        0.95, gt=0.0, lt=1.0, description="ε never exceeds this (< 1, or certainty could never reach ε)")
    gamma: float = Field(0.45, ge=0.0, le=1.0, description="γ, policy gate: execute only if certainty ≥ γ")
    timeout_s: float = Field(0.3, gt=0.0, description="wall-clock deadline of one decision (timeout safe-pass)")

    # --- perception -----------------------------------------------------------------------------------------------
    image_size: int = Field(64, ge=16, description="square RGB-D image side, pixels")
    image_channels: int = Field(4, ge=1, description="RGB + depth")
    vision_dim: int = Field(128, ge=1, description="y_vis")
    vision_pool: Literal["mean", "fovea"] = Field(
        "mean", description="how the camera's last feature map is pooled: 'mean' over the whole map; 'fovea' also "
                            "over its central 4×4 and 2×2 cells (the view is aimed at the call's target), so that "
                            "what stands right beside the target is not averaged away with the room")
    vision_zoom: bool = Field(
        False, description="also look at the central half of the view, upsampled to the full size (a 2× digital zoom "
                           "on the target and what stands beside it), through the same CNN, pooled the same way")
    audio_dim: int = Field(
        64, ge=0, description="y_aud; 0 drops the microphone branch (the simulation makes no sound: it only ever sees "
                              "silence, a constant)")
    proprio_latent_dim: int = Field(32, ge=1, description="y_pro (proprio ⊕ tactile)")
    fused_dim: int = Field(256, ge=1, description="f, the fused perception vector")
    proprio_dim: int = Field(93, ge=1, description="joint q (43) + dq (43) + base pose (7) of the G1 by default")
    tactile_dim: int = Field(16, ge=1, description="hand touch-sensor readings")
    audio_samples: int = Field(4000, ge=64, description="microphone buffer length (4000 = 0.25 s at 16 kHz)")
    audio_rate_hz: int = Field(16000, ge=1, description="microphone sample rate (documentation only)")
    stft_n_fft: int = Field(256, ge=8, description="STFT window length, samples")
    stft_hop: int = Field(128, ge=1, description="STFT hop, samples")
    # Our extension, not in the paper: the tool call being gated enters the fusion as a fourth modality.
    call_dim: int = Field(32, ge=1, description="gated tool-call feature vector (tool one-hot + robot-frame args)")
    call_latent_dim: int = Field(
        32, ge=0, description="y_call; 0 drops the call input and restores the paper's 224 → 256 fusion exactly")

    seed: int = Field(0, description="seed of weight initialisation, branch noise and training")

    @model_validator(mode="after")
    def _check(self) -> CTMConfig:
        if self.stft_n_fft > self.audio_samples:
            raise ValueError(f"stft_n_fft={self.stft_n_fft} exceeds audio_samples={self.audio_samples}")
        if self.n_classes != len(OUTCOMES):
            raise ValueError(f"n_classes={self.n_classes} but the gate predicts {len(OUTCOMES)} outcomes {OUTCOMES}")
        if self.pairing == "paper" and self.n_pairs > self.n_neurons:
            raise ValueError("pairing='paper' draws pairs (i, 7i mod D) for i < P, so n_pairs must be ≤ n_neurons")
        return self

    @property
    def total_ticks(self) -> int:
        """Ticks of the full unrolled run (max_slabs × ticks_per_slab), the horizon of the training loss."""
        return self.max_slabs * self.ticks_per_slab

    @property
    def modality_dim(self) -> int:
        """Width of the concatenated modality latents entering the fusion (224 in the paper, + y_call here)."""
        return self.vision_dim + self.audio_dim + self.proprio_latent_dim + self.call_latent_dim

    # --- construction ---------------------------------------------------------------------------------------------
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> CTMConfig:
        """A named preset: ``"paper"`` (the paper code's constants, the defaults) or ``"paper_experiment"``
        (its experiment file: LOGIT_SCALE 15, 4 ticks per slab, 6 branches, ε0 0.45, α 0.75)."""
        presets: dict[str, dict[str, Any]] = {
            "paper": {},
            "paper_experiment": {
                "logit_scale": 15.0, "ticks_per_slab": 4, "n_branches": 6, "epsilon0": 0.45, "epsilon_alpha": 0.75,
            },
        }
        if name not in presets:
            raise ValueError(f"unknown CTM preset {name!r}; known: {sorted(presets)}")
        return cls.model_validate({**presets[name], **overrides})

    @classmethod
    def from_file(cls, path: str | Path, **overrides: Any) -> CTMConfig:
        """Load a JSON or TOML file (by extension). A TOML file may hold the fields at top level or under ``[ctm]``;
        a ``preset = "name"`` key starts from that preset. Keyword overrides win over the file."""
        path = Path(path)
        text = path.read_text()
        data: dict[str, Any] = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        if "ctm" in data and isinstance(data["ctm"], dict):
            data = data["ctm"]
        preset = data.pop("preset", "paper")
        return cls.preset(preset, **{**data, **overrides})

    def with_overrides(self, changes: Mapping[str, Any]) -> CTMConfig:
        """A copy with some fields changed. Values may be strings (``{"n_branches": "6"}``, as a command line gives
        them): pydantic converts and validates them, and an unknown field name is an error."""
        return type(self).model_validate({**self.model_dump(), **dict(changes)})

    @staticmethod
    def parse_overrides(items: list[str]) -> dict[str, str]:
        """Turn ``["n_branches=6", "gamma=0.5"]`` into a mapping for ``with_overrides``."""
        out: dict[str, str] = {}
        for item in items:
            key, sep, value = item.partition("=")
            if not sep:
                raise ValueError(f"override {item!r} is not of the form field=value")
            out[key.strip()] = value.strip()
        return out

    def model_fields_differing(self, other: CTMConfig) -> dict[str, tuple[Any, Any]]:
        """Model (non-runtime) fields whose values differ: {field: (self's, other's)}."""
        a, b = self.model_dump(), other.model_dump()
        return {k: (a[k], b[k]) for k in a if k not in RUNTIME_FIELDS and a[k] != b[k]}

    def to_json(self) -> str:
        return self.model_dump_json(indent=2)
