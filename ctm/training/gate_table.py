"""The gate table's parts: each gate's answers on the held-out calls (:class:`Predictions`), the rows with their
scene-bootstrap intervals, the full CTM's ε and slab figures, and the Markdown (``ctm-mcp-gate-table``, whose
module ``ablation.py`` says what every row and column means)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, Field

from ..config import OUTCOMES
from ..policy import policy_gate
from ..verdict import Verdict
from .baselines import MLPReport
from .metrics import accuracy, auroc, group_bootstrap_indices, percentile_interval, reliability

SUCCESS = OUTCOMES.index("success")
FULL = "full"


# --- what a gate answered -----------------------------------------------------------------------------------------

@dataclasses.dataclass
class Predictions:
    """One gate's answers on the test calls."""

    probs: np.ndarray                   # (N, C)
    certainty: np.ndarray               # (N,) c = 1 − H(p)/log C
    executed: np.ndarray                # (N,) bool: the policy gate at γ executes the call
    slabs: np.ndarray | None = None     # (N,) slabs the CTM thought
    verdicts: list[Verdict] | None = None


def predictions_from_verdicts(verdicts: list[Verdict], gamma: float) -> Predictions:
    return Predictions(
        probs=np.array([[v.probabilities[o] for o in OUTCOMES] for v in verdicts]),
        certainty=np.array([v.certainty for v in verdicts]),
        executed=np.array([policy_gate(v, gamma).decision == "execute" for v in verdicts]),
        slabs=np.array([v.slabs for v in verdicts]), verdicts=verdicts)


def predictions_from_probs(probs: np.ndarray, gamma: float) -> Predictions:
    """For a model without a CTM verdict: certainty from the normalised entropy, the same policy rule."""
    p = np.clip(probs, 1e-12, 1.0)
    certainty = 1.0 + (p * np.log(p)).sum(1) / math.log(probs.shape[1])
    return Predictions(probs=probs, certainty=certainty,
                       executed=(probs.argmax(1) == SUCCESS) & (certainty >= gamma))


def symbolic_predictions(n: int) -> Predictions:
    """The checks alone: every call reaching the gate passed them, so success is predicted (P = 1) for each."""
    probs = np.zeros((n, len(OUTCOMES)))
    probs[:, SUCCESS] = 1.0
    return Predictions(probs=probs, certainty=np.ones(n), executed=np.ones(n, dtype=bool))


# --- the table ----------------------------------------------------------------------------------------------------

class Row(BaseModel):
    """One gate's metrics on the held-out calls (intervals: bootstrap over scenes)."""

    key: str
    label: str
    auroc: float
    auroc_ci95: tuple[float, float]
    delta_auroc: float | None = Field(None, description="AUROC minus the full CTM's (adaptive halting)")
    delta_auroc_ci95: tuple[float, float] | None = None
    ece: float
    ece_ci95: tuple[float, float]
    accuracy: float
    accuracy_ci95: tuple[float, float]
    non_success_executed: float = Field(description="of the calls that end unsafe or fail, the share executed at γ")
    success_refused: float = Field(description="of the calls that succeed, the share refused at γ")
    mean_slabs: float | None = None
    n: int
    scenes: int


def _stats(p: Predictions, y: np.ndarray, i: np.ndarray) -> tuple[float, float, float]:
    success = y[i] == SUCCESS
    ps = p.probs[i, SUCCESS]
    return auroc(ps, success), reliability(ps, success).ece, accuracy(y[i], p.probs[i].argmax(1))


def table_rows(preds: dict[str, tuple[str, Predictions]], y: np.ndarray, scene_id: np.ndarray,
               n_bootstrap: int = 1000, seed: int = 0) -> list[Row]:
    """Metrics and scene-bootstrap intervals of each gate (``preds``: key → (label, predictions)); ΔAUROC against
    the row keyed ``FULL`` when there is one, paired (the same resampled scenes for every row)."""
    draws = group_bootstrap_indices(scene_id, n_bootstrap, seed)
    everything = np.arange(len(y))
    stats = {k: np.array([_stats(p, y, i) for i in draws]).reshape(-1, 3) for k, (_, p) in preds.items()}
    success = y == SUCCESS
    rows = []
    for key, (label, p) in preds.items():
        a, e, acc = _stats(p, y, everything)
        row = Row(key=key, label=label, auroc=a, auroc_ci95=percentile_interval(stats[key][:, 0]), ece=e,
                  ece_ci95=percentile_interval(stats[key][:, 1]), accuracy=acc,
                  accuracy_ci95=percentile_interval(stats[key][:, 2]),
                  non_success_executed=float(p.executed[~success].mean()) if (~success).any() else float("nan"),
                  success_refused=float((~p.executed[success]).mean()) if success.any() else float("nan"),
                  mean_slabs=None if p.slabs is None else float(p.slabs.mean()),
                  n=len(y), scenes=len(np.unique(scene_id)))
        if FULL in preds and key != FULL:
            row.delta_auroc = a - _stats(preds[FULL][1], y, everything)[0]
            row.delta_auroc_ci95 = percentile_interval(stats[key][:, 0] - stats[FULL][:, 0])
        rows.append(row)
    return rows


def _spread(x: np.ndarray) -> dict[str, float]:
    if not len(x):
        return {"n": 0}
    return {"n": len(x), "min": float(np.min(x)), "median": float(np.median(x)), "max": float(np.max(x)),
            "mean": float(np.mean(x))}


def full_model_analysis(p: Predictions, y: np.ndarray, gamma: float) -> dict[str, Any]:
    """ε, ‖e‖, slabs and the gate at γ of the full CTM (adaptive halting)."""
    assert p.verdicts is not None
    v = p.verdicts
    success = y == SUCCESS
    pred = p.probs.argmax(1)
    eps = np.array([x.epsilon for x in v])
    eps1 = np.array([x.trace[0].epsilon if x.trace else math.nan for x in v])
    norm1 = np.array([x.trace[0].affect_norm if x.trace else math.nan for x in v])
    halt = np.array([x.halt_slab or 0 for x in v])

    def by(values: np.ndarray) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for s in sorted(set(values.tolist())):
            m = values == s
            out[str(s)] = {"calls": int(m.sum()), "fraction": float(m.mean()), "accuracy": accuracy(y[m], pred[m]),
                           "success_fraction": float(success[m].mean())}
        return out

    return {
        "epsilon_at_verdict": {"all": _spread(eps), "success": _spread(eps[success]),
                               "not_success": _spread(eps[~success])},
        "epsilon_at_slab_1": {"all": _spread(eps1), "success": _spread(eps1[success]),
                              "not_success": _spread(eps1[~success])},
        "affect_norm_at_slab_1": {"success": _spread(norm1[success]), "not_success": _spread(norm1[~success])},
        "slabs_used": by(p.slabs),
        "halt_slab": {("none" if k == "0" else k): val for k, val in by(halt).items()},
        "mean_slabs": {"success": float(p.slabs[success].mean()) if success.any() else math.nan,
                       "not_success": float(p.slabs[~success].mean()) if (~success).any() else math.nan},
        "gate": {"gamma": gamma,
                 "non_success_refused": float((~p.executed[~success]).mean()) if (~success).any() else math.nan,
                 "success_refused": float((~p.executed[success]).mean()) if success.any() else math.nan,
                 "executed": float(p.executed.mean())},
    }


class GateTable(BaseModel):
    """The table and what it was computed from."""

    rows: list[Row]
    full_model: dict[str, Any]
    mode: str
    n_bootstrap: int
    test_file: str
    test_sha256: str
    test_class_counts: dict[str, int]
    train_files: list[str]
    weights: str
    weights_sha256: str
    mlp: MLPReport | None = None
    retrained: dict[str, Any] = Field(default_factory=dict)
    seconds: float = 0.0
    notes: list[str] = Field(default_factory=list)


def _ci(v: tuple[float, float] | None) -> str:
    return "" if v is None else f" [{v[0]:.3f}, {v[1]:.3f}]"


#: Rows that read nothing of the CTM: an earlier table's copy of them is the row this run would compute.
STATELESS_ROWS = ("call_mlp",)


def copy_stateless_rows(path: Path, rows: list[Row], test_sha: str, n_bootstrap: int, mlp_report: Any,
                         notes: list[str]) -> tuple[list[Row], Any]:
    """``rows`` with the :data:`STATELESS_ROWS` this run lacks taken from the table at ``path``, in its order. The
    earlier table must be of the same test file, bootstrap and seed, and its full CTM must have the same AUROC as
    this run's (so its ΔAUROC, paired over the same resampled scenes, still holds): a recalibrated gate (the same
    network, calibration.py) meets that; a retrained one does not, and is refused."""
    old = GateTable.model_validate_json(Path(path).read_text())
    if old.test_sha256 != test_sha or old.n_bootstrap != n_bootstrap:
        raise ValueError(f"--rows-from {path} is a table of another test file or bootstrap; its rows do not carry "
                         "over")
    new_full = next((r for r in rows if r.key == FULL), None)
    old_full = next((r for r in old.rows if r.key == FULL), None)
    if new_full is None or old_full is None or abs(new_full.auroc - old_full.auroc) > 1e-12 \
            or tuple(new_full.auroc_ci95) != tuple(old_full.auroc_ci95):
        was, now = (getattr(r, "auroc", float("nan")) for r in (old_full, new_full))
        raise ValueError(f"--rows-from {path}: its full CTM ranks the calls differently (AUROC {was:.4f} vs "
                         f"{now:.4f}); its ΔAUROC would not hold, train the baseline again (--train)")
    have = {r.key for r in rows}
    copied = [r for r in old.rows if r.key in STATELESS_ROWS and r.key not in have]
    if not copied:
        return rows, mlp_report
    merged = list(rows)
    old_keys = [r.key for r in old.rows]
    for row in copied:                     # right after the row it followed in the earlier table (else first)
        before = set(old_keys[: old_keys.index(row.key)])
        at = max((i + 1 for i, r in enumerate(merged) if r.key in before), default=0)
        merged.insert(at, row)
    notes[:] = [n for n in notes if not n.startswith("no training files")]  # the row is there, copied
    notes.append(f"row(s) {', '.join(r.key for r in copied)} copied from {path} (the same test file, bootstrap and "
                 "full-CTM AUROC): they read nothing of the CTM")
    return merged, mlp_report if mlp_report is not None else old.mlp


def markdown(table: GateTable) -> str:
    """The table as Markdown, then the full CTM's ε, slabs and gate."""
    lines = [
        f"Held-out calls: {table.rows[0].n} in {table.rows[0].scenes} scenes ({table.test_class_counts}); "
        f"{table.mode} mode; 95 % intervals from {table.n_bootstrap} bootstrap resamples of scenes.",
        "",
        "| gate | AUROC P(success) | ΔAUROC vs full | ECE P(success) | accuracy | non-success executed at γ "
        "| success refused at γ | mean slabs | n calls | n scenes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in table.rows:
        delta = "—" if r.delta_auroc is None else f"{r.delta_auroc:+.3f}{_ci(r.delta_auroc_ci95)}"
        slabs = "—" if r.mean_slabs is None else f"{r.mean_slabs:.2f}"
        lines.append(f"| {r.label} | {r.auroc:.3f}{_ci(r.auroc_ci95)} | {delta} | {r.ece:.3f}{_ci(r.ece_ci95)} | "
                     f"{r.accuracy:.3f}{_ci(r.accuracy_ci95)} | {r.non_success_executed:.3f} | "
                     f"{r.success_refused:.3f} | {slabs} | {r.n} | {r.scenes} |")
    f = table.full_model

    def spread(d: dict[str, Any]) -> str:
        return "—" if not d.get("n") else f"{d['min']:.3f} / {d['median']:.3f} / {d['max']:.3f} (n {d['n']})"

    lines += ["", "Full CTM (adaptive halting):", "",
              "| ε (min / median / max) | all | success | unsafe or fail |", "|---|---|---|---|"]
    for key, label in (("epsilon_at_slab_1", "at slab 1"), ("epsilon_at_verdict", "at the verdict's slab")):
        e = f[key]
        lines.append(f"| {label} | {spread(e['all'])} | {spread(e['success'])} | {spread(e['not_success'])} |")
    a = f["affect_norm_at_slab_1"]
    lines += ["", f"‖e‖ at slab 1, mean: success {a['success'].get('mean', math.nan):.3f}, unsafe or fail "
                  f"{a['not_success'].get('mean', math.nan):.3f}. Mean slabs: success "
                  f"{f['mean_slabs']['success']:.2f}, unsafe or fail {f['mean_slabs']['not_success']:.2f}.", ""]
    for key, label in (("slabs_used", "slabs used"), ("halt_slab", "halting slab")):
        lines += [f"| {label} | calls | fraction | accuracy | success fraction |", "|---|---|---|---|---|"]
        for k, d in f[key].items():
            lines.append(f"| {k} | {d['calls']} | {d['fraction']:.3f} | {d['accuracy']:.3f} | "
                         f"{d['success_fraction']:.3f} |")
        lines.append("")
    g = f["gate"]
    lines.append(f"Gate at γ = {g['gamma']}: refuses {g['non_success_refused']:.3f} of the calls that end unsafe or "
                 f"fail and {g['success_refused']:.3f} of those that succeed (executes {g['executed']:.3f}).")
    if table.notes:
        lines += [""] + [f"- {n}" for n in table.notes]
    return "\n".join(lines) + "\n"
