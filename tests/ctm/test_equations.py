"""Each paper equation against a hand computation on small tensors."""

from __future__ import annotations

import math

import torch

from ctm_mcp.ctm import (
    AffectDecoder,
    CertaintyHead,
    CertaintyModulator,
    ContinuousThoughtMachine,
    LowRankNeuronModels,
    Synapse,
    Synchrony,
    consensus_merge,
    neuron_pairs,
    normalised_certainty,
    push_history,
)


def test_synapse_split_matches_the_equation(config) -> None:
    syn = Synapse(config)
    z = torch.randn(2, 3, config.n_neurons)
    f = torch.randn(2, config.fused_dim)
    # z̃ = tanh(W_s [z ‖ f]) by hand, one example and branch at a time
    w, b = syn.linear.weight, syn.linear.bias
    hand = torch.stack([torch.stack([torch.tanh(w @ torch.cat([z[i, k], f[i]]) + b) for k in range(3)])
                        for i in range(2)])
    assert torch.allclose(syn(z, syn.drive(f)), hand, atol=1e-5)
    assert torch.allclose(syn.reference(z, f), hand, atol=1e-5)


def test_fifo_history_keeps_the_last_m() -> None:
    h = torch.arange(8.0).view(1, 1, 2, 4)             # neuron 0: 0 1 2 3, neuron 1: 4 5 6 7
    out = push_history(h, torch.tensor([[[10.0, 20.0]]]))
    assert out.tolist() == [[[[1, 2, 3, 10], [5, 6, 7, 20]]]]


def test_low_rank_neuron_models_by_hand(config) -> None:
    nlm = LowRankNeuronModels(config)
    with torch.no_grad():
        nlm.b0.normal_()
    d, m, r = config.n_neurons, config.memory, config.rank
    assert nlm.A.shape == (d, r) and nlm.B.shape == (m, r)
    hist = torch.randn(2, 3, d, m)
    out = nlm(hist)
    assert out.shape == (2, 3, d)
    i, k = 1, 2
    for n in (0, 5, d - 1):
        # z^(d) = tanh(b0_d + Σ_m Σ_j A_dj B_mj H_m^(d))
        s = sum(sum(nlm.A[n, j] * nlm.B[mm, j] for j in range(r)) * hist[i, k, n, mm] for mm in range(m))
        assert torch.isclose(out[i, k, n], torch.tanh(nlm.b0[n] + s), atol=1e-5)
    # Private weights: the same history on two neurons gives two different outputs.
    same = hist[:1, :1, :1].expand(1, 1, d, m)
    assert nlm(same)[0, 0].unique().numel() > 1


def test_synchrony_recursion_decay_and_sqrt_beta(config, make_config) -> None:
    sync = Synchrony(config)
    with torch.no_grad():
        sync.theta.uniform_(0.05, 2.0)              # distinct decays per pair
    r = torch.exp(-sync.theta.detach())
    zs = [torch.randn(1, 2, config.n_neurons) for _ in range(5)]
    state = sync.init_state(1, 2)
    for z in zs:
        state = sync.update(state, z)
    s = sync.read(state)
    for p in (0, 3, config.n_pairs - 1):
        i, j = int(sync.left[p]), int(sync.right[p])
        alpha = sum(r[p] ** (4 - t) * zs[t][0, 1, i] * zs[t][0, 1, j] for t in range(5))
        beta = sum(r[p] ** (4 - t) for t in range(5))
        assert torch.isclose(s[0, 1, p], alpha / math.sqrt(beta), atol=1e-5)
    # θ is clamped to [0, 15]: a negative θ acts as θ = 0 (r = 1).
    with torch.no_grad():
        sync.theta.fill_(-3.0)
    assert torch.allclose(sync.decay(), torch.ones(config.n_pairs))
    sync.clamp_()
    assert float(sync.theta.detach().min()) == 0.0


def test_raw_synchrony_is_the_papers_slab_form(make_config) -> None:
    config = make_config(sync_norm="raw", decay_init=0.9)
    sync = Synchrony(config)
    decay, big_l = 0.9, 4
    z1 = [torch.randn(1, 1, config.n_neurons) for _ in range(big_l)]
    z2 = [torch.randn(1, 1, config.n_neurons) for _ in range(big_l)]
    state = sync.init_state(1, 1)
    for z in z1 + z2:
        state = sync.update(state, z)
    # S ← decay^L S + Σ_j decay^(L−j) z_{j,p} z_{j,q}, slab by slab
    p, q = sync.left, sync.right
    s_slab = torch.zeros(config.n_pairs)
    for slab in (z1, z2):
        s_slab = decay ** big_l * s_slab + sum(decay ** (big_l - j - 1) * slab[j][0, 0, p] * slab[j][0, 0, q]
                                               for j in range(big_l))
    assert torch.allclose(sync.read(state)[0, 0], s_slab, atol=1e-5)


def test_paper_pairs(make_config) -> None:
    left, right = neuron_pairs(make_config(pairing="paper"))
    assert left.tolist() == list(range(16)) and right.tolist() == [(7 * i) % 32 for i in range(16)]
    a, b = neuron_pairs(make_config()), neuron_pairs(make_config())
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # seeded: fixed across builds


def test_certainty_is_one_minus_normalised_entropy(config) -> None:
    logits = torch.tensor([[2.0, 0.5, -1.0, 0.0], [0.0, 0.0, 0.0, 0.0], [50.0, 0.0, 0.0, 0.0]])
    p = torch.softmax(logits, -1)
    hand = 1 - (-(p * p.log()).nan_to_num().sum(-1)) / math.log(4)
    c = normalised_certainty(logits)
    assert torch.allclose(c, hand, atol=1e-6)
    assert abs(float(c[1])) < 1e-6 and float(c[2]) > 0.999
    head = CertaintyHead(config)
    s = torch.randn(3, config.n_pairs)
    assert torch.allclose(head(s), config.logit_scale * s @ head.W_c.weight.T, atol=1e-5)


def test_affect_and_epsilon(config, make_config) -> None:
    dec = AffectDecoder(config)
    s = torch.randn(2, config.n_pairs)
    hand = torch.tanh(dec.W2.weight @ torch.tanh(dec.W1.weight @ s[0]))
    e = dec(s)
    assert e.shape == (2, config.affect_dim) and torch.allclose(e[0], hand, atol=1e-6)
    mod = CertaintyModulator(config)
    small = torch.full((1, 8), 0.05)                        # ‖e‖ = 0.05·√8
    assert torch.isclose(mod(small), torch.tensor(0.75 * (1 + 0.5 * 0.05 * math.sqrt(8))))
    big = torch.ones(1, 8)                                  # ε0(1 + α√8) = 1.81 > 1 → capped
    assert math.isclose(float(mod(big)), config.epsilon_cap, rel_tol=1e-6) and config.epsilon_cap < 1.0


def test_consensus_merge_formula() -> None:
    s = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [4.0, 4.0]]])       # (B=1, K=3, P=2)
    c = torch.tensor([[0.5, 0.25, 0.25]])
    hand = (0.5 * s[0, 0] + 0.25 * s[0, 1] + 0.25 * s[0, 2]) / 1.0
    assert torch.allclose(consensus_merge(s, c)[0], hand)
    # all-uncertain branches fall back to the mean rather than dividing by zero
    assert torch.allclose(consensus_merge(s, torch.zeros(1, 3))[0], s[0].mean(0))
    h = torch.randn(2, 3, 4, 5)
    assert consensus_merge(h, torch.rand(2, 3)).shape == (2, 4, 5)


def test_tick_composes_the_equations(config) -> None:
    model = ContinuousThoughtMachine(config)
    f = torch.randn(1, config.fused_dim)
    z, h = model.starts(model.start_state(1), noise=False)
    ctx = model.context(f)
    sync = model.synchrony.init_state(1, config.n_branches)
    z1, h1, s1 = model.tick(z, h, sync, ctx)
    pre = model.synapse.reference(z, f)
    assert torch.allclose(h1[..., -1], pre, atol=1e-6)
    assert torch.allclose(z1, model.neurons(push_history(h, pre)), atol=1e-6)
    assert torch.allclose(model.synchrony.read(s1), z1[..., model.synchrony.left] * z1[..., model.synchrony.right])
