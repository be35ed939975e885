"""The Continuous Thought Machine of the gate: every paper module, composed.

One tick, for all branches at once (B examples, K branches, D neurons, M memory, P pairs):

    z̃_t = tanh(W_s [z_{t−1} ‖ f])                                 synapse                  (B, K, D)
    H_t = FIFO(H_{t−1}, z̃_t)                                        pre-activation history   (B, K, D, M)
    z_t^{(d)} = tanh(b0_d + Σ_m (A Bᵀ)_{d,m} H_{t,m}^{(d)})          neuron-level models      (B, K, D)
    α ← rα + z_i z_j,  β ← rβ + 1,  S = α/√β                        synchrony                (B, K, P)
    logits = s W_c S,  c = 1 − H(softmax(logits))/log C              certainty head           (B, K, C), (B, K)

The official CTM always runs every tick; here the runtime (``runtime.CTMGate``) reads the certainty after every slab
of L ticks and stops early. Training (``unroll``) runs the full max_slabs × L ticks, as the official loss needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .affect import AffectDecoder, CertaintyModulator
from .branches import BranchStarts, ThoughtState
from .calibration import check_knots, identity_knots, reported_probabilities
from .certainty import CertaintyHead, normalised_certainty
from .config import CTMConfig
from .encoders import PerceptionEncoder
from .neuron_models import LowRankNeuronModels, push_history
from .sensors import GateInputs
from .synapse import Synapse
from .synchrony import Synchrony, SyncState


@dataclass
class TickContext:
    """What stays fixed over the ticks of one decision, computed once."""

    drive: torch.Tensor           # (B, 1, D) synapse input from f
    synapse_weight: torch.Tensor  # (D, D) W_s[:, :D]
    neuron_weights: torch.Tensor  # (D, M) A Bᵀ
    decay: torch.Tensor           # (P,) r


@dataclass
class Unroll:
    """Every tick of a full run (training)."""

    logits: torch.Tensor     # (B, K, T, C)
    certainty: torch.Tensor  # (B, K, T)
    z: torch.Tensor          # (B, K, D) after the last tick
    history: torch.Tensor    # (B, K, D, M)


class ContinuousThoughtMachine(nn.Module):
    """Perception encoder + tick-slab core + certainty head + affect decoder, with learned branch starts."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__()
        self.config = config
        self.trained_config = config      # the config its weights were trained with (a weights file's, once loaded)
        # The initial weights are a function of the config alone, without touching the caller's global RNG.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.perception = PerceptionEncoder(config)
            self.synapse = Synapse(config)
            self.neurons = LowRankNeuronModels(config)
            self.synchrony = Synchrony(config)
            self.head = CertaintyHead(config)
            self.affect = AffectDecoder(config)
            # ε for the model's own config; a CTMGate builds its own from its runtime config (ε0, α, cap may differ)
            self.modulator = CertaintyModulator(config)
            self.starts = BranchStarts(config)
        # T of the reported probabilities, softmax(logits / T): fitted after training on the validation split
        # (``training.calibrate``), 1 until then. It changes neither the predicted class nor the certainty that
        # halting and γ read, only how far P(success) and its siblings trust the logits.
        self.register_buffer("output_temperature", torch.ones(()))
        # g of P(success), knots (2, K) from (0, 0) to (1, 1), fitted on validation after T (``calibration.py``);
        # the identity until then. Strictly increasing, so it keeps the order of P(success) over calls.
        self.register_buffer("success_knots", identity_knots())

    def reported_probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        """What a verdict reports for these logits (…, C): softmax(l / T) with P(success) through g."""
        return reported_probabilities(logits, self.output_temperature, self.success_knots)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[no-untyped-def]
        # g's knot count is the fitted map's: take the incoming shape, so any load_state_dict (a weights file, a
        # copy of a calibrated model) fits
        knots = state_dict.get(prefix + "success_knots")
        if isinstance(knots, torch.Tensor) and knots.shape != self.success_knots.shape:
            self.success_knots = torch.empty(knots.shape, dtype=self.success_knots.dtype,
                                             device=self.success_knots.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def set_calibration(self, temperature: float = 1.0, knots: torch.Tensor | None = None) -> None:
        """Set T and g's knots (default: T = 1 and the identity, i.e. uncalibrated)."""
        knots = identity_knots() if knots is None else torch.as_tensor(knots, dtype=torch.float32)
        check_knots(knots)
        self.output_temperature.fill_(float(temperature))
        self.success_knots = knots.to(self.output_temperature.device).clone()   # K may differ: a new buffer

    # --- one decision, step by step (used by the runtime) ---------------------------------------------------------
    def encode(self, inputs: GateInputs) -> torch.Tensor:
        """Sensor reads and gated call → f, (B, 256)."""
        return self.perception(inputs)

    def context(self, f: torch.Tensor) -> TickContext:
        return TickContext(drive=self.synapse.drive(f), synapse_weight=self.synapse.state_weight(),
                           neuron_weights=self.neurons.weights(), decay=self.synchrony.decay())

    def tick(
        self, z: torch.Tensor, history: torch.Tensor, sync: SyncState, ctx: TickContext
    ) -> tuple[torch.Tensor, torch.Tensor, SyncState]:
        """One internal tick for every example and branch. z (B, K, D), history (B, K, D, M)."""
        # .forward directly: this is the hot loop, and nn.Module.__call__'s hook dispatch costs more than the maths
        pre = self.synapse.forward(z, ctx.drive, ctx.synapse_weight)   # (B, K, D)   z̃_t
        history = push_history(history, pre)                           # (B, K, D, M)
        z = self.neurons.forward(history, ctx.neuron_weights)          # (B, K, D)   z_t
        sync = self.synchrony.update(sync, z, ctx.decay)               # α (B, K, P)
        return z, history, sync

    def readout(self, sync_vector: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """S (..., P) → logits (..., C), certainty (...)."""
        logits = self.head(sync_vector)
        return logits, normalised_certainty(logits)

    # --- the full run (training) ----------------------------------------------------------------------------------
    def unroll(self, f: torch.Tensor, z: torch.Tensor, history: torch.Tensor, n_ticks: int | None = None) -> Unroll:
        """Run ``n_ticks`` (default max_slabs × L) ticks from branch starts z (B, K, D), history (B, K, D, M),
        reading logits and certainty at every tick."""
        n_ticks = self.config.total_ticks if n_ticks is None else n_ticks
        ctx = self.context(f)
        sync = self.synchrony.init_state(z.shape[0], z.shape[1])
        logits = []
        for _ in range(n_ticks):
            z, history, sync = self.tick(z, history, sync, ctx)
            logits.append(self.head(self.synchrony.read(sync)))  # (B, K, C)
        stacked = torch.stack(logits, dim=2)                     # (B, K, T, C)
        return Unroll(logits=stacked, certainty=normalised_certainty(stacked), z=z, history=history)

    def start_state(self, batch: int = 1) -> ThoughtState:
        return self.starts.start_state(batch)
