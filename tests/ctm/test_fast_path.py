"""The gate's fast path (``ctm/fast.py``) against a straightforward reference: the same verdicts, the same state.

``reference_think`` is the runtime's decision loop as it was before the fast path, written with the modules' own
``forward`` (``model.encode``, ``model.tick``, ``model.readout``, ``consensus_merge``, the affect decoder and the
modulator): the equations as the docstrings state them. The fast path must give the same predicted class, slabs,
ticks, winner and halting, and probabilities, certainties, ε, affect and the carried state within 1e-5, on random
inputs, on the shipped weights, and with every option the plan handles differently (raw synchrony, the paper's
pairs, no call input, no noise, one branch, a stand-in head).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

import ctm_mcp.ctm as ctm
from ctm_mcp.ctm import OUTCOMES, CTMConfig, CTMGate, GateInputs, ThoughtState, consensus_merge, load_weights
from ctm_mcp.ctm.fast import FastRun, InferencePlan, ReferenceRun

TOL = 1e-5
SHIPPED = Path(ctm.__file__).parent / "weights" / "gate.pt"


# --- the reference ------------------------------------------------------------------------------------------------

@torch.inference_mode()
def reference_think(model, config: CTMConfig, state: ThoughtState, committed: int, inputs: GateInputs,
                    commit: bool) -> tuple[list[dict], ThoughtState]:
    """The decision loop of ``CTMGate._think`` without a deadline, module by module. Returns one dict per example
    (the verdict's fields) and the state a committed decision leaves."""
    modulator = ctm.CertaintyModulator(config)
    n, k, length = inputs.batch_size, config.n_branches, config.ticks_per_slab
    f = model.encode(inputs)
    ctx = model.context(f)
    generator = torch.Generator().manual_seed(config.seed * 1_000_003 + committed)
    z, history = model.starts(state, generator=generator)
    if n > 1:
        z, history = z.expand(n, -1, -1), history.expand(n, -1, -1, -1)
    sync = model.synchrony.init_state(n, k)
    traces: list[list[dict]] = [[] for _ in range(n)]
    final: list[dict | None] = [None] * n
    win_slab, winner = [-1] * n, [-1] * n
    ticks = 0
    for slab in range(config.max_slabs):
        for _ in range(length):
            z, history, sync = model.tick(z, history, sync, ctx)
            ticks += 1
        s_branch = model.synchrony.read(sync)
        _, c_branch = model.readout(s_branch)
        s_merged = consensus_merge(s_branch, c_branch)
        logits, c_merged = model.readout(s_merged)
        affect = model.affect(s_merged)
        epsilon = modulator(affect)
        z_m, h_m = consensus_merge(z, c_branch), consensus_merge(history, c_branch)
        for b in range(n):
            if final[b] is not None:
                continue
            cb, eps = c_branch[b].tolist(), float(epsilon[b])
            traces[b].append(dict(branch_certainty=cb, consensus_certainty=float(c_merged[b]), epsilon=eps,
                                  affect_norm=float(affect[b].norm())))
            crossed = [i for i in range(k) if cb[i] >= eps]
            if win_slab[b] < 0 and crossed:
                win_slab[b], winner[b] = slab, max(crossed, key=lambda i: cb[i])
            if (win_slab[b] >= 0 and slab >= win_slab[b] + 1) or slab == config.max_slabs - 1:
                final[b] = dict(
                    predicted=OUTCOMES[int(torch.argmax(logits[b]))],
                    probabilities=dict(zip(OUTCOMES, model.reported_probabilities(logits[b]).tolist(),
                                           strict=True)),
                    certainty=float(c_merged[b]), epsilon=eps, slabs=slab + 1, ticks=ticks,
                    winner=winner[b] if win_slab[b] >= 0 else max(range(k), key=lambda i: cb[i]),
                    halted=win_slab[b] >= 0, halt_slab=win_slab[b] + 1 if win_slab[b] >= 0 else None,
                    affect=affect[b].tolist(), trace=traces[b], z=z_m[b], history=h_m[b])
        if all(r is not None for r in final):
            break
    if commit:
        beta = config.carry_beta
        state = ThoughtState(z=beta * state.z + (1 - beta) * final[0]["z"].unsqueeze(0),
                             history=beta * state.history + (1 - beta) * final[0]["history"].unsqueeze(0))
    return final, state


class Reference:
    """A session of reference decisions: the carried state and the count of committed decisions."""

    def __init__(self, model, config: CTMConfig | None = None) -> None:
        self.model, self.config = model.eval(), config or model.config
        self.state, self.committed = model.start_state(1), 0

    def decide(self, inputs: GateInputs, commit: bool = True) -> list[dict]:
        out, state = reference_think(self.model, self.config, self.state, self.committed, inputs, commit)
        if commit:
            self.state, self.committed = state, self.committed + 1
        return out


def assert_same(verdict, ref: dict) -> None:
    for field in ("predicted", "slabs", "ticks", "winner", "halted", "halt_slab"):
        assert getattr(verdict, field) == ref[field], field
    assert verdict.source == "consensus" and not verdict.timed_out
    for o in OUTCOMES:
        assert abs(verdict.probabilities[o] - ref["probabilities"][o]) < TOL
    assert abs(verdict.certainty - ref["certainty"]) < TOL and abs(verdict.epsilon - ref["epsilon"]) < TOL
    assert max(abs(a - b) for a, b in zip(verdict.affect, ref["affect"], strict=True)) < TOL
    assert len(verdict.trace) == len(ref["trace"])
    for got, want in zip(verdict.trace, ref["trace"], strict=True):
        assert max(abs(a - b) for a, b in zip(got.branch_certainty, want["branch_certainty"], strict=True)) < TOL
        for field in ("consensus_certainty", "epsilon", "affect_norm"):
            assert abs(getattr(got, field) - want[field]) < TOL, field


def assert_same_state(gate: CTMGate, ref: Reference) -> None:
    assert gate.committed_decisions == ref.committed
    assert torch.allclose(gate.state.z, ref.state.z, atol=TOL, rtol=0)
    assert torch.allclose(gate.state.history, ref.state.history, atol=TOL, rtol=0)


def random_inputs(config: CTMConfig, count: int, seed: int = 0, batch: int = 1) -> list[GateInputs]:
    out = []
    for i in range(count):
        x = GateInputs.random(config, batch, torch.Generator().manual_seed(seed + i))
        if i % 2:
            x.audio = None        # the simulation's silent microphone: the plan's cached latent
        out.append(x)
    return out


def run_session(gate: CTMGate, ref: Reference, inputs: list[GateInputs]) -> set[tuple[int, bool]]:
    """Alternate committed decisions and dry runs; check every verdict and the state after each."""
    seen = set()
    for i, x in enumerate(inputs):
        commit = i % 3 != 2
        v = gate.decide(x, deadline_s=math.inf, commit=commit)
        assert_same(v, ref.decide(x, commit=commit)[0])
        assert v.committed == commit
        assert_same_state(gate, ref)
        seen.add((v.slabs, v.halted))
    return seen


# --- the shipped weights ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def shipped():
    if not SHIPPED.is_file():
        pytest.skip("no shipped weights")
    return load_weights(SHIPPED)


def test_shipped_weights_give_the_reference_verdicts(shipped) -> None:
    gate = CTMGate(shipped)
    assert gate.plan().encoder is not None and gate.plan().fast_core and gate.plan().linear_readout
    seen = run_session(gate, Reference(shipped), random_inputs(shipped.config, 24))
    assert len(seen) >= 2  # halting after one extra slab and running to the slab limit both occur


def test_shipped_weights_affordance_batch(shipped) -> None:
    gate, ref = CTMGate(shipped), Reference(shipped)
    batch = random_inputs(shipped.config, 1, seed=100, batch=6)[0]
    for v, r in zip(gate.affordance(batch, deadline_s=math.inf), ref.decide(batch, commit=False), strict=True):
        assert_same(v, r)
    assert gate.committed_decisions == 0


def test_encoder_matches_the_modules(shipped) -> None:
    plan = CTMGate(shipped).plan()
    with torch.inference_mode():
        for x in random_inputs(shipped.config, 4, seed=7, batch=3):
            assert torch.allclose(plan.encode(x), shipped.encode(x), atol=TOL, rtol=0)


# --- random weights, every option -------------------------------------------------------------------------------

@pytest.mark.parametrize("overrides", [
    {},
    {"sync_norm": "raw", "decay_init": 0.9},
    {"pairing": "paper"},
    {"call_latent_dim": 0},
    {"branch_noise_std": 0.0},
    {"n_branches": 1},
    {"n_branches": 5, "max_slabs": 4, "ticks_per_slab": 3},
    {"epsilon0": 0.05, "epsilon_cap": 0.1},   # low thresholds: every decision halts early
    {"vision_pool": "fovea"},
    {"vision_pool": "fovea", "vision_zoom": True},
    {"audio_dim": 0},
])
def test_random_models_give_the_reference_verdicts(make_config, overrides) -> None:
    config = make_config(**overrides)
    model = ctm.ContinuousThoughtMachine(config)
    with torch.no_grad():  # weights away from their init, so that certainties spread (not so far that the
        for p in model.parameters():  # recurrence turns rounding into differences of 1e-5)
            p.add_(0.1 * torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())))
        model.synchrony.clamp_()
    gate, ref = CTMGate(model), Reference(model)
    run_session(gate, ref, random_inputs(config, 9, seed=3))
    batch = random_inputs(config, 1, seed=50, batch=4)[0]          # dry runs from the state the session left
    for v, r in zip(gate.affordance(batch, deadline_s=math.inf), ref.decide(batch, commit=False), strict=True):
        assert_same(v, r)


def test_runtime_config_reaches_the_plan(config, make_config) -> None:
    model = ctm.ContinuousThoughtMachine(config)
    runtime = make_config(epsilon0=0.3, epsilon_alpha=1.5, epsilon_cap=0.6)
    gate = CTMGate(model, runtime)
    run_session(gate, Reference(model, runtime), random_inputs(config, 4))


def test_the_reference_path_is_the_reference(config) -> None:
    model = ctm.ContinuousThoughtMachine(config)
    gate = CTMGate(model, fast=False)
    plan = gate.plan()
    assert plan.encoder is None and not plan.fast_core
    assert isinstance(plan.start(gate.state, torch.zeros(1, config.fused_dim), None), ReferenceRun)
    run_session(gate, Reference(model), random_inputs(config, 4))


# --- weights that change, modules the plan does not know -------------------------------------------------------

def test_plan_follows_weights_changed_in_place(config, inputs) -> None:
    model = ctm.ContinuousThoughtMachine(config)
    gate = CTMGate(model)
    first = gate.plan()
    assert gate.plan() is first                              # unchanged weights: the same plan
    with torch.no_grad():
        model.synapse.linear.weight.mul_(1.5)
        model.perception.vision.proj.bias.add_(0.2)
    assert not first.is_current(model, gate.modulator)
    v = gate.decide(inputs, deadline_s=math.inf, commit=False)
    assert gate.plan() is not first
    assert_same(v, Reference(model).decide(inputs, commit=False)[0])
    other = ctm.ContinuousThoughtMachine(config.with_overrides({"seed": 5}))
    model.load_state_dict(other.state_dict())                # a new weights file loaded into the same model
    gate.reset()                                             # and its learned start state
    w = gate.decide(inputs, deadline_s=math.inf, commit=False)
    assert_same(w, Reference(model).decide(inputs, commit=False)[0])
    assert w.probabilities != v.probabilities


class ScaledHead(torch.nn.Module):
    """A head the plan does not know (not a ``CertaintyHead``, with a bias): called as a module."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner
        self.bias = torch.nn.Parameter(torch.tensor([0.5, 0.0, -0.5, 0.0]))

    def forward(self, sync: torch.Tensor) -> torch.Tensor:
        return 1.5 * self.inner(sync) + self.bias


def test_a_replaced_head_is_called_as_a_module(config) -> None:
    model = ctm.ContinuousThoughtMachine(config)
    gate = CTMGate(model)
    assert gate.plan().linear_readout
    model.head = ScaledHead(model.head)                      # replaced after the gate was made
    assert not gate.plan().linear_readout
    run_session(gate, Reference(model), random_inputs(config, 6))


def test_plan_leaves_the_model_trainable(config, make_dataset) -> None:
    model = ctm.ContinuousThoughtMachine(config)
    versions = [p._version for p in model.parameters()]
    CTMGate(model).decide(GateInputs.random(config, 1), deadline_s=math.inf)
    assert [p._version for p in model.parameters()] == versions   # nothing written into the weights
    assert all(p.requires_grad and not p.is_inference() for p in model.parameters())
    data = make_dataset(config, 8)
    model.train()
    f = model.encode(data.inputs(torch.arange(4).numpy()))
    z, h = model.starts(model.start_state(4))
    model.unroll(f, z, h).logits.sum().backward()
    assert all(p.grad is not None for p in model.synapse.parameters())


def test_fast_run_buffers_do_not_leak_into_the_state(config, inputs) -> None:
    gate = CTMGate(config=config)
    gate.decide(inputs, deadline_s=math.inf)
    kept = gate.state
    plan = gate.plan()
    with torch.inference_mode():
        run = plan.start(gate.state, torch.zeros(1, config.fused_dim), None)
    assert isinstance(run, FastRun) and isinstance(plan, InferencePlan)
    gate.decide(GateInputs.random(config, 1, torch.Generator().manual_seed(9)), deadline_s=math.inf,
                commit=False)                               # reuses the buffers
    assert torch.equal(gate.state.z, kept.z) and torch.equal(gate.state.history, kept.history)
