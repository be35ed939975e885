"""Metrics against brute force and hand computations."""

from __future__ import annotations

import numpy as np

from ctm_mcp.ctm.training import auroc, balanced_accuracy, expected_calibration_error, reliability
from ctm_mcp.ctm.training.metrics import average_ranks, bootstrap_interval


def test_auroc_matches_pairwise_counting_with_ties() -> None:
    rng = np.random.default_rng(0)
    score = rng.integers(0, 5, 200).astype(float)  # many ties
    pos = rng.random(200) < 0.4
    p, n = score[pos], score[~pos]
    brute = ((p[:, None] > n[None]).sum() + 0.5 * (p[:, None] == n[None]).sum()) / (len(p) * len(n))
    assert abs(auroc(score, pos) - brute) < 1e-12
    assert auroc([0.1, 0.9], [False, True]) == 1.0 and auroc([1, 1], [True, False]) == 0.5
    assert np.isnan(auroc([0.2, 0.3], [True, True]))
    assert average_ranks(np.array([3.0, 1.0, 3.0, 2.0])).tolist() == [3.5, 1.0, 3.5, 2.0]


def test_ece_by_hand() -> None:
    conf = np.array([0.05, 0.15, 0.15, 0.95, 1.0])
    event = np.array([0, 1, 0, 1, 1])
    # bins: [0,.1): conf .05 freq 0 → |0-.05|·1/5; [.1,.2): conf .15 freq .5 → .35·2/5; [.9,1]: conf .975 freq 1
    hand = 0.05 / 5 + 0.35 * 2 / 5 + 0.025 * 2 / 5
    assert abs(expected_calibration_error(conf, event) - hand) < 1e-12
    bins = reliability(conf, event)
    assert bins.count.tolist() == [1, 2, 0, 0, 0, 0, 0, 0, 0, 2]


def test_balanced_accuracy_and_bootstrap() -> None:
    y = np.array([0, 0, 0, 0, 1, 2])
    always = np.zeros(6, dtype=int)
    assert balanced_accuracy(y, always) == 1 / 3
    assert balanced_accuracy(y, y) == 1.0
    lo, hi = bootstrap_interval(lambda i: float(np.mean(y[i] == 0)), len(y), 200)
    assert 0.0 <= lo <= 4 / 6 <= hi <= 1.0
