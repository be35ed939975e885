"""Metrics of a gate's predictions, in NumPy, each defined where it is computed.

* accuracy = mean(ŷ = y).
* balanced accuracy = mean over the classes present in y of the recall P(ŷ = c | y = c).
* ECE (10 equal-width bins on [0, 1], the last bin closed): ECE = Σ_b (n_b / N) |acc_b − conf_b|, where conf_b is the
  mean confidence and acc_b the mean of the 0/1 event in bin b.
* AUROC = P(score of a random positive > score of a random negative) + ½ P(tie), computed from average ranks
  (the Mann–Whitney U statistic), NaN when one class is absent.
* Bootstrap intervals: percentile intervals over resamples of the examples (``bootstrap_interval``), or over
  resamples of whole groups (``group_bootstrap_interval``: scene ids drawn with replacement, each drawn scene
  contributing all its calls, as often as it was drawn). Calls of one scene share a layout, objects and a carried
  thought state, so they are not independent; resampling scenes gives the interval of a new *set of scenes*.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


def accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    return float(np.mean(y_true == y_pred)) if len(y_true) else float("nan")


def balanced_accuracy(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Mean per-class recall over the classes present in ``y_true``."""
    classes = np.unique(y_true)
    if len(classes) == 0:
        return float("nan")
    return float(np.mean([np.mean(y_pred[y_true == c] == c) for c in classes]))


def confusion_matrix(y_true: np.ndarray, y_pred: np.ndarray, n_classes: int) -> np.ndarray:
    """counts[i, j] = #(y = i, ŷ = j)."""
    m = np.zeros((n_classes, n_classes), dtype=np.int64)
    np.add.at(m, (y_true, y_pred), 1)
    return m


@dataclass
class ReliabilityBins:
    """Per-bin statistics of a calibration check."""

    edges: np.ndarray        # (n_bins + 1,)
    count: np.ndarray        # (n_bins,)
    confidence: np.ndarray   # (n_bins,) mean confidence, NaN for empty bins
    frequency: np.ndarray    # (n_bins,) mean of the event, NaN for empty bins
    ece: float


def reliability(confidence: np.ndarray, event: np.ndarray, n_bins: int = 10) -> ReliabilityBins:
    """Bin ``confidence`` (predicted probability of ``event``) and compare with the event's frequency.
    ECE = Σ_b (n_b/N) |freq_b − conf_b|."""
    conf = np.clip(np.asarray(confidence, dtype=np.float64), 0.0, 1.0)
    ev = np.asarray(event, dtype=np.float64)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    idx = np.minimum((conf * n_bins).astype(np.int64), n_bins - 1)  # conf = 1.0 falls in the last bin
    count = np.bincount(idx, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_conf = np.bincount(idx, weights=conf, minlength=n_bins) / count
        freq = np.bincount(idx, weights=ev, minlength=n_bins) / count
    n = max(len(conf), 1)
    ece = float(np.nansum(count / n * np.abs(freq - mean_conf))) if len(conf) else float("nan")
    return ReliabilityBins(edges=edges, count=count, confidence=mean_conf, frequency=freq, ece=ece)


def expected_calibration_error(confidence: np.ndarray, event: np.ndarray, n_bins: int = 10) -> float:
    return reliability(confidence, event, n_bins).ece


def average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of ``x``, ties sharing the mean of the ranks they span."""
    x = np.asarray(x)
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    # Start index of each run of equal values, and the run each sorted element belongs to.
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    run = np.cumsum(np.r_[True, sorted_x[1:] != sorted_x[:-1]]) - 1
    ends = np.r_[starts[1:], len(x)]
    mean_rank = (starts + ends + 1) / 2.0  # mean of the 1-based ranks starts+1 … ends
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = mean_rank[run]
    return ranks


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for the 0/1 labels ``positive``; ties count one half."""
    pos = np.asarray(positive).astype(bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = average_ranks(np.asarray(score, dtype=np.float64))
    u = ranks[pos].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))


def bootstrap_interval(
    statistic: Callable[[np.ndarray], float], n: int, n_resamples: int = 1000, level: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile interval of ``statistic(indices)`` over ``n_resamples`` resamples of the n examples with
    replacement (NaN resamples, e.g. an AUROC without negatives, are dropped)."""
    if n == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    values = np.array([statistic(rng.integers(0, n, n)) for _ in range(n_resamples)])
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return (float("nan"), float("nan"))
    lo, hi = np.quantile(values, [(1 - level) / 2, 1 - (1 - level) / 2])
    return (float(lo), float(hi))


def group_bootstrap_indices(groups: np.ndarray, n_resamples: int = 1000, seed: int = 0) -> list[np.ndarray]:
    """``n_resamples`` index arrays, each the concatenation of the rows of G group ids drawn with replacement from
    the G distinct ids of ``groups`` (a group drawn twice contributes its rows twice)."""
    groups = np.asarray(groups)
    ids, inverse = np.unique(groups, return_inverse=True)
    rows = [np.flatnonzero(inverse == g) for g in range(len(ids))]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_resamples):
        drawn = rng.integers(0, len(ids), len(ids))
        out.append(np.concatenate([rows[g] for g in drawn]) if len(ids) else np.zeros(0, dtype=np.int64))
    return out


def percentile_interval(values: np.ndarray | list[float], level: float = 0.95) -> tuple[float, float]:
    """The (1 − level)/2 and 1 − (1 − level)/2 quantiles of the finite values (NaN, NaN when there are none)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return (float("nan"), float("nan"))
    lo, hi = np.quantile(v, [(1 - level) / 2, 1 - (1 - level) / 2])
    return (float(lo), float(hi))


def group_bootstrap_interval(
    statistic: Callable[[np.ndarray], float], groups: np.ndarray, n_resamples: int = 1000, level: float = 0.95,
    seed: int = 0, resamples: list[np.ndarray] | None = None,
) -> tuple[float, float]:
    """Percentile interval of ``statistic(indices)`` over resamples of whole groups (scenes) with replacement
    (``group_bootstrap_indices``; pass ``resamples`` to reuse one draw for several statistics, which makes their
    intervals paired). NaN resamples are dropped."""
    if len(groups) == 0:
        return (float("nan"), float("nan"))
    draws = resamples if resamples is not None else group_bootstrap_indices(groups, n_resamples, seed)
    return percentile_interval([statistic(i) for i in draws], level)
