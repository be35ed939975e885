"""The gate at run time: halting over slabs, consensus, the persistent thought state, and the timeout safe-pass.

One decision (``CTMGate.decide``):

1. encode the sensors and the gated call into f; start K branches from the carried state (``branches.py``);
2. tick in slabs of L ticks; after each slab read every branch's certainty c_k and the consensus
   S_merged = Σ c_k s_k / Σ c_k, decode the affect e from S_merged and set ε = min(ε0(1 + α‖e‖), ε_cap);
3. the first branch with c_k ≥ ε wins; one extra slab runs so the runner-up can finish; the verdict is read from
   S_merged of that last slab. Without a winner the thinking stops at the slab limit (the extra slab counts against
   the limit, which is hard);
4. a wall-clock deadline is checked before every tick; on expiry the verdict comes from the last completed slab's
   S_merged of *this* call, flagged ``timed_out`` and ``safe_pass``; if no slab completed there is no evidence
   about this call at all, and the verdict says so (``source="none"``, uniform probabilities, certainty 0), which
   the policy refuses with reason ``timeout``: the robot holds still rather than act on another call's thinking;
5. with ``commit=True`` the gated carry advances the session's thought state in neuron space,
   z ← β z + (1 − β) z_merged and H ← β H + (1 − β) H_merged, with the consensus weights of the verdict's slab.

Synchrony restarts at zero each decision: it is the evidence for *this* call, and with r = 0.999 a carried
accumulator would let the previous call's evidence outvote the current one. What persists is the neuron state and
its history. ``commit=False`` (the SayCan affordance query) touches nothing, so asking is free of side effects; it
draws the same branch noise the next committed decision will, so a query and the decision that follows agree.

The arithmetic of steps 1, 2 and 5 runs on the fast path of ``fast.py`` (weight-derived constants computed once,
fused ops, one conversion to Python per slab); ``CTMGate(fast=False)`` runs it module by module, the reference the
fast path is tested against (``tests/ctm/test_fast_path.py``). The loop here, the deadline and the halting rule are
the same for both.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from .affect import CertaintyModulator
from .branches import ThoughtState
from .config import OUTCOMES, CTMConfig
from .fast import FastRun, InferencePlan, ReferenceRun, SlabRead
from .model import ContinuousThoughtMachine
from .sensors import GateInputs
from .verdict import SlabTrace, Verdict


@dataclass
class _SlabRecord:
    """The consensus of one completed slab for one example."""

    slab: int
    ticks: int
    read: SlabRead          # the slab's read-out (the merged neuron state is formed from it only when committed)
    index: int              # the example's row in it
    certainty: float
    epsilon: float
    best_branch: int

    @property
    def logits(self) -> torch.Tensor:   # (C,)
        return self.read.logits[self.index]

    @property
    def affect(self) -> torch.Tensor:   # (8,)
        return self.read.affect[self.index]


class CTMGate:
    """A session's thinking layer: one CTM, its persistent thought state and its timeout cache."""

    def __init__(self, model: ContinuousThoughtMachine | None = None, config: CTMConfig | None = None, *,
                 fast: bool = True) -> None:
        """``model`` defaults to an untrained one built from ``config``. ``config`` may change the runtime fields
        (ε0, α, ε_cap, γ, timeout) of the model's config, nothing else. ``fast=False`` computes every decision
        module by module (``fast.ReferenceRun``), the reference the fast path is tested against."""
        if model is None:
            model = ContinuousThoughtMachine(config or CTMConfig())
        if config is not None:
            differing = model.config.model_fields_differing(config)
            if differing:
                raise ValueError(f"config differs from the model's in model fields {differing}; only "
                                 "ε0, α, ε_cap, γ and the timeout may change at run time")
        self.model = model.eval()
        self.config = config or model.config
        self.modulator = CertaintyModulator(self.config)
        self._fast = fast
        self._plan: InferencePlan | None = None
        self._warm_up()
        self.reset()

    @classmethod
    def from_weights(cls, path: str | Path, config: CTMConfig | None = None, *, fast: bool = True) -> CTMGate:
        """Load a weights file (``weights.load_weights``: refuses a missing, corrupted or mismatched file)."""
        from .weights import load_weights

        return cls(load_weights(path, config), config, fast=fast)

    def _warm_up(self) -> None:
        """One throw-away dry run: PyTorch's first call of each operator costs some 0.3 s of one-off setup, which
        would otherwise make the session's first real decision miss its deadline. It also builds the inference
        plan (the weight-derived constants) and the batch-1 buffers."""
        self.reset()
        self.affordance(GateInputs.random(self.config, 1, torch.Generator().manual_seed(0)), deadline_s=float("inf"))

    # --- persistent state -----------------------------------------------------------------------------------------
    @torch.inference_mode()
    def reset(self) -> None:
        """Return to the learned start state (call when the scene resets)."""
        self._state = self.model.start_state(1)                               # z (1, D), history (1, D, M)
        self._committed = 0

    @property
    def state(self) -> ThoughtState:
        """A copy of the carried thought state."""
        return self._state.clone()

    @property
    def committed_decisions(self) -> int:
        return self._committed

    # --- decisions ------------------------------------------------------------------------------------------------
    @torch.inference_mode()
    def decide(self, inputs: GateInputs, deadline_s: float | None = None, commit: bool = True) -> Verdict:
        """Decide one tool call (batch of 1). ``deadline_s`` defaults to the config's timeout (0.3 s);
        ``commit=False`` is a dry run that leaves the session state untouched."""
        if inputs.batch_size != 1:
            raise ValueError(f"decide() takes one call (batch 1), got {inputs.batch_size}; use affordance() for a "
                             "batch of dry runs")
        return self._think(inputs, deadline_s, commit)[0]

    @torch.inference_mode()
    def affordance(self, inputs: GateInputs, deadline_s: float | None = None) -> list[Verdict]:
        """Dry-run verdicts for a batch of candidate calls, all from the current session state (SayCan's "how likely
        would this succeed"), without advancing anything. Each example halts on its own."""
        return self._think(inputs, deadline_s, commit=False)

    def plan(self) -> InferencePlan:
        """The weight-derived constants of a decision (``fast.InferencePlan``), rebuilt when the weights changed."""
        plan = self._plan
        if plan is None or not plan.is_current(self.model, self.modulator):
            plan = self._plan = InferencePlan(self.model, self.modulator, fast=self._fast)
        return plan

    def _think(self, inputs: GateInputs, deadline_s: float | None, commit: bool) -> list[Verdict]:
        t0 = time.perf_counter()
        t_end = t0 + (self.config.timeout_s if deadline_s is None else deadline_s)
        cfg = self.config
        inputs.check(cfg)
        n, k, length = inputs.batch_size, cfg.n_branches, cfg.ticks_per_slab
        plan = self.plan()

        f = plan.encode(inputs)                                              # (B, 256)
        # Noise seeded by the count of committed decisions: reproducible, and shared by a dry run and the decision
        # that follows it.
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self._committed)
        run = plan.start(self._state, f, generator)                          # branch starts (B, K, …), ready

        traces: list[list[SlabTrace]] = [[] for _ in range(n)]
        last: list[_SlabRecord | None] = [None] * n
        final: list[_SlabRecord | None] = [None] * n
        win_slab, winner = [-1] * n, [-1] * n
        ticks, timed_out = 0, False

        for slab in range(cfg.max_slabs):
            for _ in range(length):
                if time.perf_counter() >= t_end:
                    timed_out = True
                    break
                run.tick()                                                   # z, H, for all B × K
                ticks += 1
            if timed_out:
                break
            # S_k, c_k, S_merged's logits and certainty, e, ε: one read-out, its numbers converted to Python once
            read = run.read()

            for b in range(n):
                if final[b] is not None:
                    continue
                values = read.values[b]                                      # c_1 … c_K, c_merged, ε, ‖e‖
                cb, cm, eps, affect_norm = values[:k], values[k], values[k + 1], values[k + 2]
                traces[b].append(SlabTrace(slab=slab + 1, ticks=ticks, branch_certainty=cb,
                                           consensus_certainty=cm, epsilon=eps, affect_norm=affect_norm))
                crossed = [i for i in range(k) if cb[i] >= eps]
                if win_slab[b] < 0 and crossed:
                    win_slab[b], winner[b] = slab, max(crossed, key=lambda i: cb[i])
                record = _SlabRecord(slab=slab + 1, ticks=ticks, read=read, index=b, certainty=cm, epsilon=eps,
                                     best_branch=max(range(k), key=lambda i: cb[i]))
                last[b] = record
                if (win_slab[b] >= 0 and slab >= win_slab[b] + 1) or slab == cfg.max_slabs - 1:
                    final[b] = record
            if all(r is not None for r in final):
                break

        latency_ms = (time.perf_counter() - t0) * 1e3
        verdicts = [self._verdict(final[b], last[b], traces[b], win_slab[b], winner[b], ticks, latency_ms)
                    for b in range(n)]
        if commit:
            self._commit(run, final[0] or last[0])
            verdicts[0] = verdicts[0].model_copy(update={"committed": (final[0] or last[0]) is not None})
        return verdicts

    def _verdict(self, final: _SlabRecord | None, last: _SlabRecord | None, trace: list[SlabTrace],
                 win_slab: int, winner: int, ticks_run: int, latency_ms: float) -> Verdict:
        # An example that finished used its own slabs' ticks (in a batch others may have run on); a timed-out one
        # used every tick run before the deadline.
        ticks = final.ticks if final is not None else ticks_run
        record = final or last
        if record is not None:
            source = "consensus" if final is not None else "slab_cache"
            logits, certainty = record.logits, record.certainty
            epsilon, affect, slabs = record.epsilon, record.affect, record.slab
            chosen: int | None = winner if win_slab >= 0 else record.best_branch
        else:  # the deadline expired before the first slab: nothing is known about this call
            source = "none"
            logits, certainty = torch.zeros(len(OUTCOMES)), 0.0
            affect = torch.zeros(self.config.affect_dim)
            epsilon, slabs, chosen = float(self.modulator.epsilon0), 0, None   # no affect read: the base ε0
        probs = self.model.reported_probabilities(logits).tolist()   # calibrated (calibration.py)
        timed_out = final is None
        return Verdict(
            predicted=OUTCOMES[int(torch.argmax(logits))],
            probabilities=dict(zip(OUTCOMES, probs, strict=True)),
            certainty=certainty, epsilon=epsilon, slabs=slabs, ticks=ticks, branches=self.config.n_branches,
            winner=chosen, halted=win_slab >= 0, halt_slab=win_slab + 1 if win_slab >= 0 else None,
            latency_ms=latency_ms, timed_out=timed_out, safe_pass=timed_out and record is not None, source=source,
            committed=False,
            affect=affect.tolist(), trace=trace,
        )

    def _commit(self, run: FastRun | ReferenceRun, record: _SlabRecord | None) -> None:
        """Gated carry z ← βz + (1 − β) z_merged (and the same for the history), merged with the consensus weights
        of the verdict's slab. A decision that completed no slab has nothing to carry and leaves the state as it
        was."""
        if record is None:
            return
        z_m, h_m = run.merged_state(record.read, record.index)               # (D,), (D, M)
        beta = self.config.carry_beta
        self._state = ThoughtState(                     # lerp(a, b, β) = a + β(b − a) = βb + (1 − β)a
            z=torch.lerp(z_m.unsqueeze(0), self._state.z, beta),
            history=torch.lerp(h_m.unsqueeze(0), self._state.history, beta),
        )
        self._committed += 1
