"""The gate at run time: verdicts, halting, branches, the persistent state, the timeout safe-pass, the policy."""

from __future__ import annotations

import time

import pytest
import torch
from torch import nn

from ctm_mcp.ctm import (
    OUTCOMES,
    ContinuousThoughtMachine,
    CTMGate,
    GateInputs,
    policy_gate,
)


class ConstantHead(nn.Module):
    """A certainty head that ignores S: fixed logits for every branch."""

    def __init__(self, logits: list[float]) -> None:
        super().__init__()
        self.register_buffer("logits", torch.tensor(logits))

    def forward(self, sync: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(*sync.shape[:-1], -1)


def gate_with_head(config, logits: list[float]) -> CTMGate:
    model = ContinuousThoughtMachine(config)
    model.head = ConstantHead(logits)
    return CTMGate(model)


def test_verdict_fields(config, inputs) -> None:
    v = CTMGate(config=config).decide(inputs, deadline_s=10.0)
    assert v.predicted in OUTCOMES
    assert list(v.probabilities) == list(OUTCOMES) and abs(sum(v.probabilities.values()) - 1) < 1e-5
    assert 0.0 <= v.certainty <= 1.0 and config.epsilon0 <= v.epsilon <= config.epsilon_cap
    assert v.branches == config.n_branches and 1 <= v.slabs <= config.max_slabs
    assert v.ticks == v.slabs * config.ticks_per_slab and len(v.trace) == v.slabs
    assert not v.timed_out and not v.safe_pass and v.source == "consensus" and v.committed
    assert len(v.trace[0].branch_certainty) == config.n_branches and len(v.affect) == config.affect_dim
    assert v.latency_ms > 0
    v.model_dump_json()  # serialisable for the tool result and the log


def test_halts_early_when_certain(config, inputs) -> None:
    v = gate_with_head(config, [30.0, 0.0, 0.0, 0.0]).decide(inputs, deadline_s=10.0)
    # a branch crosses ε after slab 1; one extra slab for the runner-up; then stop
    assert v.halted and v.halt_slab == 1 and v.slabs == 2 and v.ticks == 2 * config.ticks_per_slab
    assert v.predicted == "success" and v.certainty > 0.99 and v.winner in range(config.n_branches)


def test_runs_to_the_slab_limit_when_uncertain(config, inputs) -> None:
    v = gate_with_head(config, [0.0, 0.0, 0.0, 0.0]).decide(inputs, deadline_s=10.0)
    assert not v.halted and v.halt_slab is None
    assert v.slabs == config.max_slabs and v.ticks == config.total_ticks
    assert v.certainty < 1e-5 and v.winner is not None


def test_halting_at_the_last_slab_gets_no_extra_slab(make_config, inputs) -> None:
    v = gate_with_head(make_config(max_slabs=1), [30.0, 0.0, 0.0, 0.0]).decide(inputs, deadline_s=10.0)
    assert v.halted and v.slabs == 1


def test_branches_really_differ(config, inputs) -> None:
    gate = CTMGate(config=config)
    z, h = gate.model.starts(gate.state, noise=False)                      # (1, K, D): learned offsets alone
    for a in range(config.n_branches):
        for b in range(a + 1, config.n_branches):
            assert not torch.allclose(z[0, a], z[0, b]) and not torch.allclose(h[0, a], h[0, b])
    c = gate.decide(inputs, deadline_s=10.0).trace[0].branch_certainty
    assert len(set(c)) == config.n_branches


def test_batched_branches_equal_branches_run_one_by_one(config) -> None:
    model = ContinuousThoughtMachine(config).eval()
    f = torch.randn(2, config.fused_dim)
    with torch.no_grad():
        z, h = model.starts(model.start_state(2), noise=False)
        batched = model.unroll(f, z, h).logits                                          # (B, K, T, C)
        for k in range(config.n_branches):
            zk, hk = model.starts(model.start_state(2), branches=torch.tensor([k]), noise=False)
            assert torch.allclose(model.unroll(f, zk, hk).logits[:, 0], batched[:, k], atol=1e-5)


def test_state_advances_across_calls_and_reset_restores_it(config, inputs) -> None:
    gate = CTMGate(config=config)
    start = gate.state
    v1 = gate.decide(inputs, deadline_s=10.0)
    after_one = gate.state
    assert v1.committed and gate.committed_decisions == 1
    assert not torch.allclose(after_one.z, start.z)          # the paper's main state never moved; this one does
    gate.decide(inputs, deadline_s=10.0)
    assert not torch.allclose(gate.state.z, after_one.z)
    # the carry is a gated average of tanh outputs and the state: it stays bounded
    assert float(gate.state.z.abs().max()) < 1.0 + float(start.z.abs().max())
    gate.reset()
    assert torch.equal(gate.state.z, start.z) and torch.equal(gate.state.history, start.history)
    assert gate.committed_decisions == 0
    assert gate.decide(inputs, deadline_s=10.0).probabilities == v1.probabilities  # reproducible after reset


def test_gated_carry_beta(make_config, inputs) -> None:
    frozen = CTMGate(config=make_config(carry_beta=1.0))                 # β = 1: z ← z
    before = frozen.state
    frozen.decide(inputs, deadline_s=10.0)
    assert torch.allclose(frozen.state.z, before.z)
    follow = CTMGate(config=make_config(carry_beta=0.0))                 # β = 0: z ← merged branch state
    follow.decide(inputs, deadline_s=10.0)
    assert float(follow.state.z.abs().max()) < 1.0                        # a merge of tanh outputs


def test_carried_state_changes_the_next_verdict(make_config, inputs) -> None:
    config = make_config(branch_noise_std=0.0)  # no noise: only the carried state can differ
    fresh, used = CTMGate(config=config), CTMGate(config=config)
    other = GateInputs.random(config, 1, torch.Generator().manual_seed(7))
    for _ in range(3):
        used.decide(other, deadline_s=10.0)
    assert fresh.decide(inputs, deadline_s=10.0).probabilities != used.decide(inputs, deadline_s=10.0).probabilities


def test_dry_run_does_not_advance_and_agrees_with_the_commit(config, inputs) -> None:
    gate = CTMGate(config=config)
    gate.decide(GateInputs.random(config, 1), deadline_s=10.0)
    before, n = gate.state, gate.committed_decisions
    dry = gate.decide(inputs, deadline_s=10.0, commit=False)
    assert not dry.committed and gate.committed_decisions == n
    assert torch.equal(gate.state.z, before.z) and torch.equal(gate.state.history, before.history)
    real = gate.decide(inputs, deadline_s=10.0)
    assert real.probabilities == dry.probabilities and real.committed


def test_affordance_batch_equals_single_dry_runs(config) -> None:
    gate = CTMGate(config=config)
    batch = GateInputs.random(config, 4, torch.Generator().manual_seed(3))
    together = gate.affordance(batch, deadline_s=10.0)
    assert gate.committed_decisions == 0
    for i, v in enumerate(together):
        alone = gate.decide(batch.select(slice(i, i + 1)), deadline_s=10.0, commit=False)
        assert v.predicted == alone.predicted and v.slabs == alone.slabs and v.ticks == alone.ticks
        for o in OUTCOMES:
            assert abs(v.probabilities[o] - alone.probabilities[o]) < 1e-5
    with pytest.raises(ValueError, match="batch 1"):
        gate.decide(batch)


def test_deadline_before_the_first_slab_refuses_with_timeout(config, inputs) -> None:
    gate = CTMGate(config=config)
    # A committed decision first, so there is a previous call whose thinking a timed-out one must not borrow.
    sure = gate_with_head(config, [30.0, 0.0, 0.0, 0.0])
    done = sure.decide(inputs, deadline_s=10.0)
    assert done.source == "consensus" and done.committed and policy_gate(done, 0.45).decision == "execute"
    state_before = sure.state
    t = time.perf_counter()
    v = sure.decide(inputs, deadline_s=1e-9)
    assert time.perf_counter() - t < 1.0
    assert v.timed_out and not v.safe_pass and v.source == "none"
    assert v.ticks == 0 and v.slabs == 0 and v.winner is None and not v.committed and v.trace == []
    assert v.certainty == 0.0 and v.probabilities == pytest.approx({o: 0.25 for o in OUTCOMES})
    decision = policy_gate(v, 0.45)
    assert decision.decision == "refuse" and decision.reason == "timeout" and not decision.safe_pass
    # Nothing was carried: the thought state is the one the committed decision left.
    assert torch.equal(sure.state.z, state_before.z) and torch.equal(sure.state.history, state_before.history)
    # The same on a fresh gate, which has no previous call at all.
    fresh = gate.decide(inputs, deadline_s=1e-9)
    assert fresh.source == "none" and policy_gate(fresh, 0.45).reason == "timeout"


def test_deadline_mid_decision_uses_the_last_completed_slab(config, inputs, monkeypatch) -> None:
    clock = iter(range(10**6))
    monkeypatch.setattr(time, "perf_counter", lambda: next(clock) * 1e-3)  # every reading advances 1 ms
    gate = gate_with_head(config, [0.0, 0.0, 0.0, 0.0])
    v = gate.decide(inputs, deadline_s=0.0085)   # 8 tick checks pass, the 9th finds the deadline expired
    assert v.timed_out and v.source == "slab_cache" and v.slabs == 1
    assert v.ticks == 8 and len(v.trace) == 1 and v.committed


def test_policy_gate(config, inputs) -> None:
    sure = gate_with_head(config, [30.0, 0.0, 0.0, 0.0]).decide(inputs, deadline_s=10.0)
    assert policy_gate(sure, 0.45).decision == "execute"
    unsafe = gate_with_head(config, [0.0, 0.0, 30.0, 0.0]).decide(inputs, deadline_s=10.0)
    d = policy_gate(unsafe, 0.45)
    assert d.decision == "refuse" and d.reason == "unsafe"
    hesitant = gate_with_head(config, [1.0, 0.0, 0.0, 0.0]).decide(inputs, deadline_s=10.0)
    assert hesitant.predicted == "success" and hesitant.certainty < 0.45
    assert policy_gate(hesitant, 0.45).reason == "uncertain"
    timed = gate_with_head(config, [30.0, 0.0, 0.0, 0.0]).decide(inputs, deadline_s=1e-9)
    assert policy_gate(timed, 0.45, refuse_on_timeout=True).reason == "timeout"


def test_runtime_config_may_change_only_runtime_fields(config, make_config) -> None:
    model = ContinuousThoughtMachine(config)
    gate = CTMGate(model, make_config(gamma=0.7, epsilon0=0.5))
    assert gate.config.gamma == 0.7 and gate.modulator.epsilon0 == 0.5
    with pytest.raises(ValueError, match="model fields"):
        CTMGate(model, make_config(n_branches=2))
