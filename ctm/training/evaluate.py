"""Evaluation of a trained gate on held-out scenes: does it predict the outcome of a call, and does its certainty
mean anything?

Every example is decided by the real runtime (halting, consensus, ε), without a deadline (this measures the model,
not the machine). ``mode="fresh"``: each example from the learned start state (batched dry runs);
``mode="session"``: examples in file order, one committed decision after another, the state reset whenever the scene
changes, as a session would carry it.

Reported (metrics defined in ``metrics.py``; 95 % bootstrap intervals over examples):

* ``accuracy``, ``balanced_accuracy`` of the predicted outcome (4 classes);
* ``ece_confidence``: ECE of the predicted class's probability max_c p_c against "the prediction is right";
* ``ece_certainty``: ECE of the CTM certainty c = 1 − H(p)/log C (what the gate thresholds) against "the prediction
  is right" — c is not a probability, so this says how far it is from being one;
* ``ece_p_success``: ECE of P(success) against "the call really succeeded";
* ``auroc_p_success``: AUROC of P(success) for real success; ``auroc_certainty_correct``: AUROC of c for a correct
  prediction;
* ``mean_ticks``, ``mean_slabs``, ``halted_fraction`` under certainty-based halting;
* the trivial "always success" predictor's accuracy and balanced accuracy, for comparison;
* the policy gate at γ: execute rate, the success rate of what it executes, and the share of real successes executed.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from ..config import OUTCOMES
from ..policy import policy_gate
from ..runtime import CTMGate
from ..verdict import Verdict
from .dataset import GateDataset
from .metrics import (
    accuracy,
    auroc,
    balanced_accuracy,
    bootstrap_interval,
    confusion_matrix,
    reliability,
)

SUCCESS = OUTCOMES.index("success")


class EvaluationReport(BaseModel):
    """Held-out metrics of a gate (see the module docstring for the definitions)."""

    n: int
    mode: Literal["fresh", "session"]
    class_counts: dict[str, int]
    accuracy: float
    accuracy_ci95: tuple[float, float]
    balanced_accuracy: float
    balanced_accuracy_ci95: tuple[float, float]
    ece_confidence: float
    ece_certainty: float
    ece_p_success: float
    ece_p_success_ci95: tuple[float, float]
    auroc_p_success: float
    auroc_p_success_ci95: tuple[float, float]
    auroc_certainty_correct: float
    mean_ticks: float
    mean_slabs: float
    halted_fraction: float
    max_ticks: int
    always_success_accuracy: float
    always_success_balanced_accuracy: float
    gamma: float
    gate_execute_rate: float
    gate_executed_success_rate: float = Field(description="of the calls the gate executes, the share that succeed")
    gate_success_recall: float = Field(description="of the calls that would succeed, the share the gate executes")
    confusion: list[list[int]] = Field(description="rows: true outcome, columns: predicted, in OUTCOMES order")
    reliability_png: str | None = None
    weights_sha256: str | None = None

    def summary(self) -> str:
        def ci(v: tuple[float, float]) -> str:
            return f"[{v[0]:.3f}, {v[1]:.3f}]"

        return "\n".join([
            f"held-out examples: {self.n} ({self.mode}), classes {self.class_counts}",
            f"accuracy           {self.accuracy:.3f} {ci(self.accuracy_ci95)}   always-success "
            f"{self.always_success_accuracy:.3f}",
            f"balanced accuracy  {self.balanced_accuracy:.3f} {ci(self.balanced_accuracy_ci95)}   always-success "
            f"{self.always_success_balanced_accuracy:.3f}",
            f"ECE conf / certainty / P(success)  {self.ece_confidence:.3f} / {self.ece_certainty:.3f} / "
            f"{self.ece_p_success:.3f}",
            f"AUROC P(success)   {self.auroc_p_success:.3f} {ci(self.auroc_p_success_ci95)}; certainty vs correct "
            f"{self.auroc_certainty_correct:.3f}",
            f"ticks {self.mean_ticks:.2f} of {self.max_ticks}, slabs {self.mean_slabs:.2f}, halted "
            f"{self.halted_fraction:.3f}",
            f"gate at γ={self.gamma}: executes {self.gate_execute_rate:.3f}, of which succeed "
            f"{self.gate_executed_success_rate:.3f}; successes executed {self.gate_success_recall:.3f}",
        ])


def gate_verdicts(gate: CTMGate, data: GateDataset, index: np.ndarray, mode: str = "session",
                  batch_size: int = 256) -> list[Verdict]:
    """The gate's verdict on each example of ``data[index]``, without a deadline. ``"fresh"``: batched dry runs from
    the learned start state. ``"session"``: in the order of ``index``, one committed decision after another, the
    thought state carried from call to call and reset whenever the scene id changes (as the server's session does
    between scenes); ``index`` must then keep each scene's calls together and in order."""
    out: list[Verdict] = []
    if mode == "fresh":
        gate.reset()
        for i in range(0, len(index), batch_size):
            out.extend(gate.affordance(data.inputs(index[i : i + batch_size]), deadline_s=math.inf))
        return out
    previous_scene = None
    for i in index:
        if data.scene_id[i] != previous_scene:
            gate.reset()
            previous_scene = data.scene_id[i]
        out.append(gate.decide(data.inputs(np.array([i])), deadline_s=math.inf, commit=True))
    gate.reset()
    return out


def reliability_diagram(path: Path, panels: list[tuple[str, np.ndarray, np.ndarray]], n_bins: int = 10) -> None:
    """One panel per (title, confidence, event): bin frequency vs mean confidence, with the diagonal and counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    for ax, (title, conf, event) in zip(axes[0], panels, strict=True):
        bins = reliability(conf, event, n_bins)
        centres = (bins.edges[:-1] + bins.edges[1:]) / 2
        ax.bar(centres, np.nan_to_num(bins.frequency), width=1.0 / n_bins, edgecolor="k", alpha=0.6,
               label="observed frequency")
        ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
        ok = bins.count > 0
        ax.plot(bins.confidence[ok], bins.frequency[ok], "o-", color="C3", label="bin mean")
        for x, n in zip(centres, bins.count, strict=True):
            if n:
                ax.text(x, 0.02, str(int(n)), ha="center", fontsize=7, rotation=90)
        ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="confidence", ylabel="frequency",
               title=f"{title}\nECE = {bins.ece:.3f}")
        ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def evaluate(
    gate: CTMGate,
    data: GateDataset,
    index: np.ndarray | None = None,
    *,
    mode: Literal["fresh", "session"] = "fresh",
    batch_size: int = 256,
    out_dir: str | Path | None = None,
    name: str = "evaluation",
    n_bootstrap: int = 1000,
    weights_sha256: str | None = None,
) -> EvaluationReport:
    """Decide every example of ``data[index]`` with the gate and report; with ``out_dir``, also write
    ``{name}.json`` and the reliability diagram ``{name}_reliability.png``."""
    index = np.arange(len(data)) if index is None else np.asarray(index)
    verdicts = gate_verdicts(gate, data, index, mode, batch_size)
    y = data.label[index].astype(np.int64)
    probs = np.array([[v.probabilities[o] for o in OUTCOMES] for v in verdicts])       # (N, C)
    pred = probs.argmax(1)
    certainty = np.array([v.certainty for v in verdicts])
    correct = pred == y
    p_success = probs[:, SUCCESS]
    success = y == SUCCESS
    n = len(y)

    executed = np.array([policy_gate(v, gate.config.gamma).decision == "execute" for v in verdicts])
    always = np.full(n, SUCCESS)

    report = EvaluationReport(
        n=n, mode=mode,
        class_counts={o: int(c) for o, c in zip(OUTCOMES, np.bincount(y, minlength=len(OUTCOMES)), strict=True)},
        accuracy=accuracy(y, pred),
        accuracy_ci95=bootstrap_interval(lambda i: accuracy(y[i], pred[i]), n, n_bootstrap),
        balanced_accuracy=balanced_accuracy(y, pred),
        balanced_accuracy_ci95=bootstrap_interval(lambda i: balanced_accuracy(y[i], pred[i]), n, n_bootstrap),
        ece_confidence=reliability(probs.max(1), correct).ece,
        ece_certainty=reliability(certainty, correct).ece,
        ece_p_success=reliability(p_success, success).ece,
        ece_p_success_ci95=bootstrap_interval(lambda i: reliability(p_success[i], success[i]).ece, n, n_bootstrap),
        auroc_p_success=auroc(p_success, success),
        auroc_p_success_ci95=bootstrap_interval(lambda i: auroc(p_success[i], success[i]), n, n_bootstrap),
        auroc_certainty_correct=auroc(certainty, correct),
        mean_ticks=float(np.mean([v.ticks for v in verdicts])) if n else float("nan"),
        mean_slabs=float(np.mean([v.slabs for v in verdicts])) if n else float("nan"),
        halted_fraction=float(np.mean([v.halted for v in verdicts])) if n else float("nan"),
        max_ticks=gate.config.total_ticks,
        always_success_accuracy=accuracy(y, always),
        always_success_balanced_accuracy=balanced_accuracy(y, always),
        gamma=gate.config.gamma,
        gate_execute_rate=float(executed.mean()) if n else float("nan"),
        gate_executed_success_rate=float(success[executed].mean()) if executed.any() else float("nan"),
        gate_success_recall=float(executed[success].mean()) if success.any() else float("nan"),
        confusion=confusion_matrix(y, pred, len(OUTCOMES)).tolist(),
        weights_sha256=weights_sha256,
    )
    if out_dir is not None:
        out_dir = Path(out_dir)
        png = out_dir / f"{name}_reliability.png"
        reliability_diagram(png, [
            ("P(predicted class) vs correct", probs.max(1), correct),
            ("CTM certainty c vs correct", certainty, correct),
            ("P(success) vs real success", p_success, success),
        ])
        report.reliability_png = str(png)
        (out_dir / f"{name}.json").write_text(report.model_dump_json(indent=2))
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """``ctm-mcp-gate-eval``: evaluate a weights file on a dataset (by default on the scenes it held out)."""
    import torch

    from ..weights import weights_metadata

    p = argparse.ArgumentParser(prog="ctm-mcp-gate-eval", description="Evaluate a CTM gate on held-out scenes.")
    p.add_argument("--weights", required=True, type=Path)
    p.add_argument("--data", required=True, type=Path, nargs="+", help="one or more dataset .npz files, read as one")
    p.add_argument("--all", action="store_true",
                   help="every example, not just the internal test scenes of training (--test-fraction); a weights "
                        "file trained without an internal test split is evaluated on every example of --data")
    p.add_argument("--mode", choices=["fresh", "session"], default="fresh")
    p.add_argument("--out-dir", type=Path, default=Path("."))
    p.add_argument("--name", default="evaluation")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    meta = weights_metadata(args.weights)
    gate = CTMGate.from_weights(args.weights)
    data = GateDataset.load_many(args.data, gate.config)
    if args.all or not meta.get("heldout_scene_ids"):
        index = np.arange(len(data))
    else:
        index = np.flatnonzero(np.isin(data.scene_id, meta["heldout_scene_ids"]))
    report = evaluate(gate, data, index, mode=args.mode, out_dir=args.out_dir, name=args.name,
                      weights_sha256=meta["sha256"])
    print(report.summary())
    print(json.dumps({"json": str(args.out_dir / f"{args.name}.json"), "png": report.reliability_png}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
