"""The gate's inference fast path: the equations of the modules' ``forward``, restated for one CPU thread.

A gate decision is a few hundred tensor ops on tiny tensors, so what it costs is mostly per-op dispatch and Python,
not arithmetic. This module computes the same quantities as the module-by-module path (``ReferenceRun``:
``model.tick``, ``model.readout``, ``consensus_merge``, the equations as written) with fewer, fused ops:

* **constants built once per set of weights** (``InferencePlan``), not per decision or per tick: W_s split into its
  z- and f-halves and transposed, the neuron weights A Bᵀ laid out (M, D), the synchrony pairs as a one-hot (D, 2P)
  matrix (a product with it is exact and, at these sizes, much faster than ``index_select`` along the last
  dimension), the decay powers r^l of one slab, √β at every slab end, the certainty head and the affect decoder's
  first layer stacked into one matrix, channels-last conv weights, the audio latent of silence (the simulation's
  microphone is silent, and that latent is a function of the weights alone), and the Python scalars of the
  equations as 0-dim tensors (an op with a Python number converts it first, about 1 µs each);
* **append-only buffers** (``FastRun``): tick t writes z̃_t into column M − 1 + t of a history buffer, so H_t is a
  view (no FIFO copy), and z_t into row t of a state buffer; the synchrony recursion α ← rα + z_i z_j is only read
  after a slab, so it is summed once per slab from the buffered z, α_t = r^L α_{t−L} + Σ_l r^{L−1−l} z_{l,i} z_{l,j},
  instead of four ops per tick. A tick is the synapse's addmm and the neurons' weighted sum, each with its tanh;
* **linearity of the read-out**: the certainty head (s W_c S) and the affect decoder's first layer (W1 S) are linear
  without bias, so at S_merged = Σ_k w_k S_k they are Σ_k w_k (their value at S_k): one matrix product per slab
  gives the branch logits, and the consensus weights then give the merged logits and the affect's hidden layer
  (S_merged itself is never formed);
* **one conversion per slab**: the numbers the halting loop needs (branch certainties, consensus certainty, ε, ‖e‖)
  are gathered into one tensor and turned into Python floats at once; the merged neuron state of the gated carry
  is formed only for the slab the verdict is read from, and only when the decision commits;
* the perception encoder (:mod:`.fast_encoder`) runs the convolutions channels-last (PyTorch's NCHW path for a
  batch of one is two to three times slower at these sizes), GroupNorm + ReLU and the residual add in place.

The results differ from the reference path only by rounding (summation order: the channels-last convolutions
contribute most, about 1e-6 in f), well inside the 1e-5 that ``tests/ctm/test_fast_path.py`` checks, with the same
verdicts. Training does not use this module: it runs the modules' ``forward`` with autograd.

The plan snapshots the weights. ``InferencePlan.is_current`` notices an in-place change of any parameter or buffer
(``load_state_dict``, an optimiser step) and a replaced top-level module, and the gate then rebuilds its plan; a
module the plan does not know (a test's stand-in head, say) is called as a module instead. The buffers are per
thread and reused from one decision to the next.
"""

from __future__ import annotations

import math
import operator
import threading
from dataclasses import dataclass
from functools import partial

import torch
from torch import nn

from .affect import AffectDecoder, CertaintyModulator
from .branches import BranchStarts, ThoughtState
from .certainty import CertaintyHead, normalised_certainty
from .consensus import _EPS as _CONSENSUS_EPS
from .consensus import consensus_merge, consensus_weights
from .fast_encoder import FastEncoder, Unsupported
from .neuron_models import LowRankNeuronModels
from .sensors import GateInputs
from .synapse import Synapse
from .synchrony import Synchrony

_TOP_LEVEL = ("perception", "synapse", "neurons", "synchrony", "head", "affect", "starts")
_version = operator.attrgetter("_version")


@dataclass
class SlabRead:
    """What the halting loop needs after one slab, for B examples."""

    values: list[list[float]]  # per example: K branch certainties, then consensus certainty, ε, ‖e‖
    logits: torch.Tensor       # (B, C) merged logits
    affect: torch.Tensor       # (B, affect_dim)
    certainty: torch.Tensor    # (B, K) branch certainties c_k
    weights: torch.Tensor      # (B, K) their consensus weights c_k / Σ c_j, which merge the branches
    ticks: int                 # ticks run when it was read


# --- the plan -----------------------------------------------------------------------------------------------------

class InferencePlan:
    """Everything of one decision that depends on the weights alone, computed once (see the module docstring).
    ``fast=False`` runs every part module by module (the reference path)."""

    def __init__(self, model: nn.Module, modulator: CertaintyModulator, fast: bool = True) -> None:
        self.model, self.modulator, self.fast = model, modulator, fast
        cfg = self.config = model.config
        # what ``is_current`` compares: the top-level modules, and every parameter and buffer with its version
        self._modules = [getattr(model, name) for name in _TOP_LEVEL]
        self._tensors = list(model.parameters()) + list(model.buffers())
        self._versions = list(map(_version, self._tensors))
        self.n_classes = cfg.n_classes
        # Scalars as 0-dim float32 tensors: an op with a Python number first converts it (about 1 µs each), and the
        # value is the same float32 either way.
        scalar = partial(torch.tensor, dtype=torch.float32)
        with torch.inference_mode():
            self.one, self.log_classes = scalar(1.0), scalar(math.log(cfg.n_classes))
            self.consensus_eps = scalar(_CONSENSUS_EPS)
            self.epsilon0, self.epsilon_alpha = scalar(modulator.epsilon0), scalar(modulator.alpha)
            self.epsilon_cap = scalar(modulator.cap)
        self._local = threading.local()   # buffers per thread: two threads may decide at once, on their own
        self.encoder: FastEncoder | None = None
        self.fast_core = self.linear_readout = False
        if not fast:
            return
        with torch.inference_mode():
            try:
                self.encoder = FastEncoder(model.perception)
            except Unsupported:
                pass
            self.fast_core = all(type(getattr(model, name)) is cls for name, cls in (
                ("synapse", Synapse), ("neurons", LowRankNeuronModels), ("synchrony", Synchrony),
                ("starts", BranchStarts)))
            if self.fast_core:
                self._build_core(model, cfg)
            self.linear_readout = type(model.head) is CertaintyHead and type(model.affect) is AffectDecoder
            if self.linear_readout:
                # [s W_c ; W1] (C + hidden, P): both read S linearly
                stacked = torch.cat([model.head.scale * model.head.W_c.weight, model.affect.W1.weight])
                self.readout_t = stacked.T.contiguous()                            # (P, C + hidden)
                self.affect_w2_t = model.affect.W2.weight.T.contiguous()           # (hidden, affect_dim)

    def _build_core(self, model: nn.Module, cfg) -> None:
        d, m, ticks, length = cfg.n_neurons, cfg.memory, cfg.total_ticks, cfg.ticks_per_slab
        w = model.synapse.linear.weight
        self.w_state_t = w[:, :d].T.contiguous()                                # (D, D)  W_s[:, :D]ᵀ
        self.w_drive_t = w[:, d:].T.contiguous()                                # (256, D)
        self.b_synapse = model.synapse.linear.bias
        self.neuron_w = model.neurons.weights().T.contiguous()                  # (M, D)  (A Bᵀ)ᵀ
        self.b0 = model.neurons.b0
        sync = model.synchrony
        self.n_pairs = p = sync.left.shape[0]
        # [z_i ‖ z_j] = z @ one-hot (D, 2P): exact (one product by 1, the rest by 0) and, at these sizes, several
        # times faster than index_select along the last dimension
        self.pair_select = torch.zeros(d, 2 * p)
        self.pair_select[torch.cat([sync.left, sync.right]), torch.arange(2 * p)] = 1.0
        r = sync.decay()                                                         # (P,)
        powers = [torch.ones_like(r)]
        for _ in range(length):
            powers.append(powers[-1] * r)                                        # r^0 … r^L, as the recursion
        self.slab_decay = powers[length]                                         # r^L
        self.tick_weights = torch.stack(powers[length - 1::-1]).unsqueeze(1)     # (L, 1, P): r^{L−1−l}
        # √β after t ticks, at every slab end (None for the raw sum)
        self.sqrt_beta = ({t: sync.beta(t).sqrt() for t in range(length, ticks + 1, length)}
                          if sync.normalise else None)
        self.z_offset, self.history_offset = model.starts.z_offset, model.starts.history_offset  # δ_k, Δ_k
        self.noise_std = model.starts.noise_std
        self.memory, self.ticks, self.length = m, ticks, length

    def is_current(self, model: nn.Module, modulator: CertaintyModulator) -> bool:
        """False once a parameter or buffer of the model changed in place (``load_state_dict``, an optimiser step)
        or a top-level module was replaced."""
        modules = model._modules
        return (model is self.model and modulator is self.modulator
                and all(modules.get(name) is m for name, m in zip(_TOP_LEVEL, self._modules, strict=True))
                and list(map(_version, self._tensors)) == self._versions)

    # --- a decision -----------------------------------------------------------------------------------------------
    def encode(self, inputs: GateInputs) -> torch.Tensor:
        """f, (B, fused_dim)."""
        return self.model.encode(inputs) if self.encoder is None else self.encoder(inputs)

    def start(self, state: ThoughtState, f: torch.Tensor, generator: torch.Generator | None,
              branches: torch.Tensor | None = None, noise: bool = True) -> FastRun | ReferenceRun:
        """Branch starts from the carried state (with this decision's noise), ready to tick. ``branches`` selects a
        subset of the K branches, ``noise=False`` leaves the noise out (as ``BranchStarts.forward``)."""
        if not self.fast_core:
            z, history = self.model.starts(state, branches=branches, generator=generator, noise=noise)
            return ReferenceRun(self, f, z, history)
        return FastRun(self, f, state, generator, branches, noise)

    def workspace(self, batch: int, branches: int) -> _Workspace:
        """This thread's buffers for B examples of K branches (the last few sizes are kept)."""
        cache: dict[tuple[int, int], _Workspace] | None = getattr(self._local, "workspaces", None)
        if cache is None:
            cache = self._local.workspaces = {}
        ws = cache.get((batch, branches))
        if ws is None:
            if len(cache) >= 4:
                cache.pop(next(iter(cache)))
            ws = cache[batch, branches] = _Workspace(self, batch * branches)
        return ws


class _Workspace:
    """Preallocated buffers of one decision and their per-tick views (reused from one decision to the next)."""

    def __init__(self, plan: InferencePlan, rows: int) -> None:
        m, t, d = plan.memory, plan.ticks, plan.config.n_neurons
        self.history = plan.w_state_t.new_empty(rows, m + t, d)     # column m−1+t: z̃_t; H_t = columns t … t+m−1
        self.z = plan.w_state_t.new_empty(t + 1, rows, d)           # row t: z_t (row 0: the start)
        self.columns = [self.history[:, m - 1 + i] for i in range(t + 1)]
        self.windows = [self.history[:, i:i + m] for i in range(t + 1)]
        self.states = list(self.z.unbind(0))


# --- one decision -------------------------------------------------------------------------------------------------

def _certainty(logits: torch.Tensor, plan: InferencePlan) -> torch.Tensor:
    """c = 1 − H(softmax(l))/log C, as ``normalised_certainty`` (−H = Σ p log p)."""
    log_p = torch.log_softmax(logits, dim=-1)
    return (log_p.exp() * log_p).sum(-1).div_(plan.log_classes).add_(plan.one)


class FastRun:
    """The ticks and slab reads of one decision on the plan's buffers, for f (B, fused_dim) and the carried state
    (1, D), (1, D, M)."""

    def __init__(self, plan: InferencePlan, f: torch.Tensor, state: ThoughtState, generator: torch.Generator | None,
                 branches: torch.Tensor | None, noise: bool) -> None:
        self.plan = plan
        z_offset, history_offset = plan.z_offset, plan.history_offset
        if branches is not None:
            z_offset, history_offset = z_offset[branches], history_offset[branches]
        batch, (k, d), m = f.shape[0], z_offset.shape, plan.memory
        self.batch, self.branches = batch, k
        ws = self.ws = plan.workspace(batch, k)
        drive = torch.addmm(plan.b_synapse, f, plan.w_drive_t)                   # (B, D)  W_s[:, D:] f + b
        self.drive = drive if batch == 1 else drive.repeat_interleave(k, dim=0)  # (B K, D)
        # BranchStarts.forward: z + δ_k + σξ, H + Δ_k + σΞ, the same draws (shapes (1, K, D), (1, K, D, M)) in the
        # same order, written into the buffers' first slots (broadcast over the B examples)
        z = torch.add(z_offset, state.z)                                         # (K, D)
        history = torch.add(history_offset, state.history)                       # (K, D, M)
        z_start = ws.states[0].view(batch, k, d)
        history_start = ws.history[:, :m].view(batch, k, m, d).transpose(-1, -2)  # (B, K, D, M)
        if noise and plan.noise_std > 0.0:
            z_noise = torch.randn((1, k, d), generator=generator, dtype=z.dtype)
            history_noise = torch.randn((1, k, d, m), generator=generator, dtype=z.dtype)
            if batch == 1:
                torch.add(z, z_noise, alpha=plan.noise_std, out=z_start)
                torch.add(history, history_noise, alpha=plan.noise_std, out=history_start)
            else:
                z_start.copy_(torch.add(z, z_noise, alpha=plan.noise_std))
                history_start.copy_(torch.add(history, history_noise, alpha=plan.noise_std))
        else:
            z_start.copy_(z)
            history_start.copy_(history)
        self.t = 0
        self.alpha: torch.Tensor | None = None

    def tick(self) -> None:
        """z̃_t = tanh(W_s [z_{t−1} ‖ f]),  H_t = FIFO(H_{t−1}, z̃_t),  z_t = tanh(b0 + Σ_m (A Bᵀ)_{d,m} H_{t,m})."""
        plan, ws = self.plan, self.ws
        t = self.t = self.t + 1
        torch.tanh(torch.addmm(self.drive, ws.states[t - 1], plan.w_state_t), out=ws.columns[t])
        torch.tanh((ws.windows[t] * plan.neuron_w).sum(1).add_(plan.b0), out=ws.states[t])

    def read(self) -> SlabRead:
        """After a completed slab: S of every branch, certainties, consensus, affect and ε."""
        plan, ws, t = self.plan, self.ws, self.t
        length, p = plan.length, plan.n_pairs
        batch, k = self.batch, self.branches
        # α_t = r^L α_{t−L} + Σ_l r^{L−1−l} z_{l,i} z_{l,j} over this slab's L ticks   (B K, P)
        zs = ws.z[t - length + 1 : t + 1]                                        # (L, B K, D)
        zz = torch.mm(zs.view(-1, zs.shape[-1]), plan.pair_select).view(length, -1, 2 * p)  # (L, B K, 2P)
        slab = (zz[..., :p] * zz[..., p:]).mul_(plan.tick_weights).sum(0)
        self.alpha = slab if self.alpha is None else torch.addcmul(slab, self.alpha, plan.slab_decay)
        s = self.alpha if plan.sqrt_beta is None else self.alpha / plan.sqrt_beta[t]    # S = α/√β
        if plan.linear_readout:
            g = torch.mm(s, plan.readout_t)                                      # (B K, C + hidden)
            c_branch = _certainty(g[:, : plan.n_classes], plan).view(batch, k)
            w = c_branch.clamp_min(0.0).add_(plan.consensus_eps)                 # consensus_weights
            w = w.div_(w.sum(-1, keepdim=True))                                  # (B, K)
            # Σ_k w_k (s W_c S_k ‖ W1 S_k) = (s W_c S_merged ‖ W1 S_merged)
            merged = torch.bmm(w.unsqueeze(1), g.view(batch, k, -1)).squeeze(1)  # (B, C + hidden)
            logits = merged[:, : plan.n_classes]
            affect = torch.mm(merged[:, plan.n_classes :].tanh(), plan.affect_w2_t).tanh_()
        else:
            model = plan.model
            s_branch = s.view(batch, k, -1)
            c_branch = normalised_certainty(model.head(s_branch))
            w = consensus_weights(c_branch)
            s_merged = consensus_merge(s_branch, c_branch)
            logits = model.head(s_merged)
            affect = model.affect(s_merged)
        c_merged = _certainty(logits, plan)
        norm = affect.norm(dim=-1)
        # ε = min(ε0(1 + α‖e‖), ε_cap), as CertaintyModulator
        epsilon = torch.minimum(plan.epsilon0 * (plan.one + plan.epsilon_alpha * norm), plan.epsilon_cap)
        values = torch.cat([c_branch, torch.stack([c_merged, epsilon, norm], dim=1)], dim=1)
        return SlabRead(values=values.tolist(), logits=logits, affect=affect, certainty=c_branch, weights=w, ticks=t)

    def merged_state(self, read: SlabRead, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Example b's neuron state and history at that slab, merged with its consensus weights: (D,), (D, M)."""
        k, ws = self.branches, self.ws
        rows = slice(b * k, (b + 1) * k)
        w = read.weights[b : b + 1]                                                      # (1, K)
        z = torch.mm(w, ws.states[read.ticks][rows])[0]                                  # (D,)
        window = ws.windows[read.ticks][rows]                                            # (K, M, D)
        history = torch.mm(w, window.reshape(k, -1)).view(window.shape[1:]).T           # (D, M)
        return z, history


class ReferenceRun:
    """The same interface, module by module as the equations are written (``model.tick``, ``model.readout``,
    ``consensus_merge``): the fallback for modules the fast path does not know, and the tests' reference."""

    def __init__(self, plan: InferencePlan, f: torch.Tensor, z: torch.Tensor, history: torch.Tensor) -> None:
        model = self.model = plan.model
        self.modulator = plan.modulator
        batch = f.shape[0]
        if z.shape[0] != batch:
            z, history = z.expand(batch, -1, -1), history.expand(batch, -1, -1, -1)
        self.z, self.history = z, history
        self.ctx = model.context(f)
        self.sync = model.synchrony.init_state(batch, z.shape[1])
        self.t = 0
        self._states: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def tick(self) -> None:
        self.z, self.history, self.sync = self.model.tick(self.z, self.history, self.sync, self.ctx)
        self.t += 1

    def read(self) -> SlabRead:
        model = self.model
        s_branch = model.synchrony.read(self.sync)                        # (B, K, P)
        _, c_branch = model.readout(s_branch)                             # (B, K)
        s_merged = consensus_merge(s_branch, c_branch)                    # (B, P)
        logits, c_merged = model.readout(s_merged)                        # (B, C), (B,)
        affect = model.affect(s_merged)                                   # (B, 8)
        epsilon = self.modulator(affect)                                  # (B,)
        self._states[self.t] = (self.z, self.history)
        values = [cb + [cm, e, a] for cb, cm, e, a in zip(c_branch.tolist(), c_merged.tolist(), epsilon.tolist(),
                                                          affect.norm(dim=-1).tolist(), strict=True)]
        return SlabRead(values=values, logits=logits, affect=affect, certainty=c_branch,
                        weights=consensus_weights(c_branch), ticks=self.t)

    def merged_state(self, read: SlabRead, b: int) -> tuple[torch.Tensor, torch.Tensor]:
        z, history = self._states[read.ticks]
        c = read.certainty[b : b + 1]
        return consensus_merge(z[b : b + 1], c)[0], consensus_merge(history[b : b + 1], c)[0]


__all__ = ["FastRun", "InferencePlan", "ReferenceRun", "SlabRead"]
