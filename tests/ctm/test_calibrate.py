"""Temperature scaling of the reported probabilities: the fit, what it changes in a verdict and what it leaves."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctm_mcp.ctm import ContinuousThoughtMachine, CTMGate, load_weights, save_weights
from ctm_mcp.ctm.training.calibrate import choose_gamma, fit_temperature, temperature_nll
from ctm_mcp.ctm.weights import FORMAT, weights_digest


def test_the_fit_recovers_the_temperature_the_labels_were_drawn_at() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 3.0, (20_000, 4))
    true_t = 2.5                                    # the logits are 2.5 times too sure
    p_true = np.exp(logits / true_t)
    p_true /= p_true.sum(1, keepdims=True)
    labels = np.array([rng.choice(4, p=p) for p in p_true])
    probs = np.exp(logits - logits.max(1, keepdims=True))
    probs /= probs.sum(1, keepdims=True)
    t = fit_temperature(probs, labels)
    assert t == pytest.approx(true_t, rel=0.05)
    log_p = np.log(probs)
    assert temperature_nll(log_p, labels, t) < temperature_nll(log_p, labels, 1.0)
    assert fit_temperature(probs[:0], labels[:0]) == 1.0


def test_the_temperature_changes_the_probabilities_and_nothing_the_gate_decides_on(config, inputs) -> None:
    model = ContinuousThoughtMachine(config)
    with torch.no_grad():
        model.head.W_c.weight.normal_()
    before = CTMGate(model).decide(inputs, deadline_s=10.0)
    with torch.no_grad():
        model.output_temperature.fill_(3.0)
    after = CTMGate(model).decide(inputs, deadline_s=10.0)
    assert after.predicted == before.predicted and after.certainty == before.certainty
    assert after.slabs == before.slabs and after.epsilon == before.epsilon
    p0, p1 = np.array(list(before.probabilities.values())), np.array(list(after.probabilities.values()))
    assert p1.max() < p0.max()                                     # flatter: T > 1 takes the logits less at their word
    expected = torch.softmax(torch.log(torch.as_tensor(p0)) / 3.0, dim=0).numpy()
    np.testing.assert_allclose(p1, expected, rtol=1e-4, atol=1e-6)


def test_the_temperature_is_saved_and_a_file_from_before_it_loads_at_one(config, tmp_path) -> None:
    model = ContinuousThoughtMachine(config)
    with torch.no_grad():
        model.output_temperature.fill_(1.7)
    save_weights(model, tmp_path / "w.pt")
    assert float(load_weights(tmp_path / "w.pt", config).output_temperature) == pytest.approx(1.7)
    # a file written before the buffer existed: same format, no output_temperature in its state_dict
    old = {k: v for k, v in ContinuousThoughtMachine(config).state_dict().items() if k != "output_temperature"}
    torch.save({"format": FORMAT, "config": config.model_dump(mode="json"), "sha256": weights_digest(old),
                "state_dict": old, "metadata": {}}, tmp_path / "old.pt")
    assert float(load_weights(tmp_path / "old.pt", config).output_temperature) == 1.0


def test_gamma_is_the_largest_that_refuses_at_most_the_allowed_share_of_successes() -> None:
    rng = np.random.default_rng(1)
    n = 1_000
    success = rng.random(n) < 0.7
    predicted = np.where(success, rng.random(n) < 0.99, rng.random(n) < 0.4)
    certainty = np.clip(np.where(success, rng.normal(0.7, 0.15, n), rng.normal(0.45, 0.15, n)), 0.0, 1.0)

    def refused(g: float) -> tuple[float, float]:
        executed = predicted & (certainty >= g)
        return float(np.mean(~executed[success])), float(np.mean(~executed[~success]))

    for cap in (0.02, 0.05, 0.10):
        g = choose_gamma(predicted, certainty, success, cap)
        assert g is not None and refused(g)[0] <= cap
        assert refused(g + 1e-9)[0] > cap                      # the largest: any higher γ refuses more
        assert refused(g)[1] >= refused(0.0)[1]                # and it refuses more of what would fail
    # the predicted class alone refuses more successes than the cap allows: no γ meets it
    assert choose_gamma(predicted, certainty, success, 0.0) is None
    assert choose_gamma(predicted, certainty, np.zeros(n, bool), 0.05) is None
    everything_passes = choose_gamma(np.ones(4, bool), np.full(4, 0.9), np.ones(4, bool), 1.0)
    assert everything_passes == 1.0
