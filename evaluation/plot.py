"""The metrics over epochs, one panel per metric, a line per (planner, gate): the layout of the paper's figure 5.

Unlike the paper's figure, each point is computed from the episodes of that epoch, and its bar is the 95% interval
of :mod:`ctm_mcp.evaluation.metrics` (over the epoch's tasks: Wilson for TSR, t for AEL and TE, a bootstrap for the
rest).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from .metrics import (Estimate, average_episode_length, execution_success_rate, prediction_of_success, refusal_rate,
                      task_efficiency, task_success_rate, unsafe_per_100_calls)
from .records import EpisodeRecord

#: (panel title, function of (episodes, gold lengths, resamples) -> Estimate)
PANELS = (
    ("TSR", lambda e, g, n: task_success_rate(e)),
    ("ESR", lambda e, g, n: execution_success_rate(e, n)),
    ("refusal rate", lambda e, g, n: refusal_rate(e, n)),
    ("AEL (calls)", lambda e, g, n: average_episode_length(e)),
    ("PSA AUROC", lambda e, g, n: prediction_of_success(e, n).auroc),
    ("PSA ECE", lambda e, g, n: prediction_of_success(e, n).ece),
    ("TE", lambda e, g, n: task_efficiency(e, g)),
    ("unsafe / 100 calls", lambda e, g, n: unsafe_per_100_calls(e, n)),
)


def epoch_series(episodes: Sequence[EpisodeRecord], gold_lengths: Mapping[int, int], n_resamples: int = 500
                 ) -> dict[str, dict[str, list[tuple[int, Estimate]]]]:
    """``{"planner/gate": {panel: [(epoch, estimate), ...]}}``."""
    groups: dict[str, dict[int, list[EpisodeRecord]]] = {}
    for e in episodes:
        groups.setdefault(f"{e.planner}/gate {e.gate_mode}", {}).setdefault(e.epoch, []).append(e)
    out: dict[str, dict[str, list[tuple[int, Estimate]]]] = {}
    for label, by_epoch in groups.items():
        out[label] = {title: [(epoch, fn(eps, gold_lengths, n_resamples)) for epoch, eps in sorted(by_epoch.items())]
                      for title, fn in PANELS}
    return out


def plot_epochs(episodes: Sequence[EpisodeRecord], gold_lengths: Mapping[int, int], path: Path,
                title: str | None = None, n_resamples: int = 500) -> Path:
    """Write the figure as a PNG (matplotlib, Agg backend) and return its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = epoch_series(episodes, gold_lengths, n_resamples)
    fig, axes = plt.subplots(2, 4, figsize=(16, 7), constrained_layout=True)
    markers = "osD^v<>p"
    for ax, (panel, _) in zip(axes.flat, PANELS):
        if not any(not math.isnan(est.value) for panels in series.values() for _, est in panels[panel]):
            ax.text(0.5, 0.5, "no data" + (" (no gate verdicts)" if panel.startswith("PSA") else ""),
                    ha="center", va="center", transform=ax.transAxes, color="0.5")
        for j, (label, panels) in enumerate(series.items()):
            points = [(ep + 1, est) for ep, est in panels[panel] if not math.isnan(est.value)]
            if not points:
                continue
            x = [p[0] for p in points]
            y = [p[1].value for p in points]
            # a percentile bootstrap interval need not contain its point estimate: bars are clipped at the point
            low = [max(p[1].value - p[1].low, 0.0) if not math.isnan(p[1].low) else 0.0 for p in points]
            high = [max(p[1].high - p[1].value, 0.0) if not math.isnan(p[1].high) else 0.0 for p in points]
            ax.errorbar(x, y, yerr=[low, high], marker=markers[j % len(markers)], capsize=3, linewidth=1.5,
                        label=label)
            for xi, yi in zip(x, y):
                ax.annotate(f"{yi:.2f}", (xi, yi), textcoords="offset points", xytext=(0, 6), ha="center",
                            fontsize=7)
        ax.set_title(panel)
        ax.set_xlabel("epoch")
        ax.grid(True, alpha=0.3)
        if panel not in ("AEL (calls)", "unsafe / 100 calls"):
            ax.set_ylim(-0.05, 1.1)
        n_epochs = max((len(p[panel]) for p in series.values()), default=1)
        ax.set_xticks(range(1, n_epochs + 1))
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper right", fontsize=9)
    n = len(episodes)
    fig.suptitle(title or f"Metrics over epochs ({n} episodes; bars: 95% intervals)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["plot_epochs", "epoch_series", "PANELS"]
