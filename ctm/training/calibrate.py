"""Calibration of the gate's reported probabilities, fitted on the validation split: a temperature (Guo et al.
2017), then a monotone map of P(success); and the choice of γ there.

A network trained to its lowest validation loss still reports probabilities that are too sure or not sure enough
(on the hardest held-out worlds the first shipped gate's P(success) was off by 0.11 on average). One scalar T, fitted
after training on the validation scenes' verdicts in the server's session mode, rescales every verdict's logits:

    p = softmax(l / T),    T = argmin_T  Σ_val −log softmax(l_i / T)[y_i]

A temperature has no intercept: it cannot pull down a band of over-confident P(success) in the middle while leaving
the ends, which is the shape the shipped gate's validation reliability diagram had (T alone left its ECE at 0.100).
So P(success) then goes through a strictly increasing map g from (0, 0) to (1, 1) (``ctm/calibration.py``),
of one of three families, chosen by the ECE of P(success) out of fold over whole validation scenes
(:func:`out_of_fold_ece`) and refitted on all of them: the identity, Platt's σ(a·logit p + b), or isotonic
regression (:func:`isotonic_knots`).

Neither step moves the predicted class (argmax of the raw logits) nor the certainty that halting and the policy's γ
read (``runtime.py`` calibrates only the reported probabilities), so the gate refuses exactly the calls it refused
before; g being strictly increasing, the order of P(success) over calls (its AUROC) is T's. What changes is how far
P(success), the SayCan planner's "can" and ``assess``'s answer can be taken at their word. The held-out test set is
never read here: T and g are model choices, made on validation like the epoch. ``ctm-mcp-calibrate`` (:func:`main`)
refits both on a trained file's own validation scenes, generated again, and on fresh scenes past the training data
if given (``--fresh-data``: an isotonic map wants more calls than a validation split holds).

The policy's γ is chosen there too (:func:`choose_gamma`): the largest γ at which the gate refuses at most a given
share of the validation calls that succeed (default 4 %, under the thinking-layer issue's 5 % with room for the
estimate's noise). A higher γ refuses more of the calls that would end unsafe or fail, and more that would succeed;
the cap on the second is what a user of the server feels as a gate in the way.

The halting threshold ε0 is chosen first (:func:`choose_epsilon0`): at the paper's 0.75 almost no call's certainty
crosses ε = ε0(1 + α‖e‖) before the last slab, so every decision thinks for all of them. The lowest ε0 of a grid
whose verdicts rank the validation calls (AUROC of P(success)) within a given margin of the config's ε0's lets the
calls the network is sure of halt early, while ε, raised by the affect norm, keeps the risky ones thinking.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..calibration import identity_knots
from ..config import OUTCOMES
from ..model import ContinuousThoughtMachine
from ..runtime import CTMGate
from .dataset import GateDataset
from .evaluate import gate_verdicts
from .metrics import auroc, expected_calibration_error

SUCCESS = OUTCOMES.index("success")

#: The range T is searched in (log-spaced golden-section search on the NLL, which is unimodal in log T).
T_MIN, T_MAX = 0.05, 20.0


def scaled_log_probs(log_probs: np.ndarray, temperature: float) -> np.ndarray:
    """log softmax(l / T), (N, C), for logits given as log-probabilities (softmax is shift-invariant)."""
    z = log_probs / temperature
    z = z - z.max(axis=1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=1, keepdims=True))


def temperature_nll(log_probs: np.ndarray, labels: np.ndarray, temperature: float) -> float:
    """Mean −log softmax(l / T)[y] for logits given as log-probabilities (N, C)."""
    return float(-np.mean(scaled_log_probs(log_probs, temperature)[np.arange(len(labels)), labels]))


def fit_temperature(probs: np.ndarray, labels: np.ndarray, tol: float = 1e-4) -> float:
    """The T in [T_MIN, T_MAX] of least NLL on (probabilities (N, C) at T = 1, labels (N,)); 1 for no examples."""
    if len(labels) == 0:
        return 1.0
    log_probs = np.log(np.clip(np.asarray(probs, dtype=np.float64), 1e-12, 1.0))
    labels = np.asarray(labels, dtype=np.int64)
    lo, hi = math.log(T_MIN), math.log(T_MAX)
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = (temperature_nll(log_probs, labels, math.exp(x)) for x in (a, b))
    while hi - lo > tol:
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = temperature_nll(log_probs, labels, math.exp(a))
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = temperature_nll(log_probs, labels, math.exp(b))
    return math.exp((lo + hi) / 2.0)


#: The largest share of the validation calls that succeed the chosen γ may refuse (see the module docstring).
MAX_SUCCESS_REFUSED = 0.04


def choose_gamma(predicted_success: np.ndarray, certainty: np.ndarray, success: np.ndarray,
                 max_success_refused: float = MAX_SUCCESS_REFUSED) -> float | None:
    """The largest γ at which the policy (execute ⇔ predicted success ∧ certainty ≥ γ) refuses at most
    ``max_success_refused`` of the calls that succeed; None when the predicted class alone refuses more (no γ can
    meet the cap) or there is no success to count."""
    predicted_success, success = np.asarray(predicted_success, bool), np.asarray(success, bool)
    n = int(success.sum())
    if n == 0:
        return None
    spare = math.floor(max_success_refused * n + 1e-9) - int((success & ~predicted_success).sum())
    if spare < 0:
        return None
    passed = np.sort(np.asarray(certainty, np.float64)[success & predicted_success])
    if spare >= len(passed):
        return 1.0
    return float(passed[spare])             # refuses the `spare` successes of lowest certainty, and no more


#: The ε0 values :func:`choose_epsilon0` tries: the paper's 0.75 and below it.
EPSILON0_GRID = (0.75, 0.70, 0.65, 0.60, 0.55, 0.50, 0.45)
#: How much AUROC of P(success) on the validation scenes the chosen ε0 may cost against the config's ε0.
MAX_HALTING_AUROC_LOSS = 0.005


def choose_epsilon0(model: ContinuousThoughtMachine, data: GateDataset, index: np.ndarray,
                    max_auroc_loss: float = MAX_HALTING_AUROC_LOSS,
                    grid: tuple[float, ...] = EPSILON0_GRID) -> dict[str, object]:
    """Set the model's ε0 to the lowest value of ``grid`` (no higher than its own) whose session-mode verdicts on
    ``data[index]`` have an AUROC of P(success) at least the model's own ε0's less ``max_auroc_loss``. Returns ε0
    before and after, and each tried value's AUROC and mean slabs. Run before the temperature is fitted: ε0 moves
    the slab a verdict is read at, so T must be fitted on the verdicts the chosen ε0 gives."""
    success = data.label[index] == SUCCESS
    before = float(model.config.epsilon0)
    tried: list[dict[str, float]] = []
    for e0 in sorted({before, *(e for e in grid if e <= before)}, reverse=True):
        config = model.config.with_overrides({"epsilon0": e0})
        verdicts = gate_verdicts(CTMGate(model, config), data, index, mode="session")
        p = np.array([v.probabilities[OUTCOMES[SUCCESS]] for v in verdicts], dtype=np.float64)
        tried.append({"epsilon0": e0, "auroc_p_success": auroc(p, success) if 0 < success.sum() < len(success)
                      else math.nan, "mean_slabs": float(np.mean([v.slabs for v in verdicts]))})
    reference = tried[0]["auroc_p_success"]
    kept = [t["epsilon0"] for t in tried if not math.isnan(reference)
            and t["auroc_p_success"] >= reference - max_auroc_loss]
    chosen = min(kept) if kept else before
    model.config = model.config.with_overrides({"epsilon0": chosen})
    model.trained_config = model.trained_config.with_overrides({"epsilon0": chosen})
    return {"epsilon0_before": before, "epsilon0": chosen, "epsilon0_max_auroc_loss": max_auroc_loss,
            "epsilon0_tried": tried}


#: The families of g (the map of P(success) after T, ``ctm/calibration.py``) that :func:`calibrate_on` chooses
#: among, by the ECE of P(success) out of fold over the validation scenes: the identity (T alone), Platt's
#: σ(a·logit p + b), and isotonic regression (pool-adjacent-violators, smoothed, interpolated).
SUCCESS_MAPS = ("identity", "platt", "isotonic")
#: Folds (of whole validation scenes) of that choice.
CV_FOLDS = 5
#: Knots of a Platt map (its sigmoid drawn piecewise-linearly on a grid even in logit p).
PLATT_KNOTS = 65


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(p, 1e-6, 1.0 - 1e-6)
    return np.log(p) - np.log1p(-p)


def fit_platt(p_success: np.ndarray, success: np.ndarray, iterations: int = 50) -> tuple[float, float]:
    """(a, b) of least binary NLL for P(event) = σ(a·logit p + b), by Newton's method; (1, 0) when there is no
    data, only one class, or the fit does not come out increasing (a ≤ 0)."""
    x, y = _logit(np.asarray(p_success, np.float64)), np.asarray(success, np.float64)
    if len(x) == 0 or y.min() == y.max():
        return 1.0, 0.0
    w = np.zeros(2)
    w[0] = 1.0
    features = np.stack([x, np.ones_like(x)], axis=1)
    for _ in range(iterations):
        q = 1.0 / (1.0 + np.exp(-(features @ w)))
        grad = features.T @ (q - y)
        hess = features.T @ (features * (q * (1 - q))[:, None]) + 1e-9 * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.abs(step).max() < 1e-10:
            break
    a, b = float(w[0]), float(w[1])
    return (a, b) if a > 0 and np.isfinite([a, b]).all() else (1.0, 0.0)


def platt_knots(a: float, b: float, n: int = PLATT_KNOTS) -> np.ndarray:
    """Knots (2, n + 2) of σ(a·logit p + b): a grid even in logit p over [−8, 8], and the ends (0, 0), (1, 1)."""
    x = 1.0 / (1.0 + np.exp(-np.linspace(-8.0, 8.0, n)))
    y = 1.0 / (1.0 + np.exp(-(a * _logit(x) + b)))
    return _strict_knots(x, y)


def _pool(y: np.ndarray, w: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pool adjacent violators (ties pooled too): blocks with strictly increasing weighted means of y, each with
    its weight and weighted mean x."""
    blocks: list[list[float]] = []           # [sum w·y, sum w, sum w·x]
    for yi, wi, xi in zip(y, w, x, strict=True):
        blocks.append([yi * wi, wi, xi * wi])
        while len(blocks) > 1 and blocks[-2][0] / blocks[-2][1] >= blocks[-1][0] / blocks[-1][1]:
            top = blocks.pop()
            for k in range(3):
                blocks[-1][k] += top[k]
    b = np.array(blocks, dtype=np.float64)
    return b[:, 0] / b[:, 1], b[:, 1], b[:, 2] / b[:, 1]


def isotonic_knots(p_success: np.ndarray, success: np.ndarray, prior: float = 1.0) -> np.ndarray:
    """Knots of isotonic regression of the event on P(success): the pool-adjacent-violators blocks, each block's
    rate smoothed toward one half by ``prior`` pseudo-counts on each side ((s + prior) / (n + 2·prior), so no
    block says 0 or 1 from a handful of calls) and pooled again where smoothing broke the order; one knot at each
    block's mean P(success), with the ends (0, 0) and (1, 1). Identity knots when there is no data."""
    p = np.asarray(p_success, np.float64)
    if len(p) == 0:
        return _identity()
    order = np.argsort(p, kind="mergesort")
    p, y = p[order], np.asarray(success, np.float64)[order]
    rate, n, mean_x = _pool(y, np.ones_like(y), p)
    smoothed = (rate * n + prior) / (n + 2.0 * prior)
    rate, _, mean_x = _pool(smoothed, n, mean_x)
    return _strict_knots(mean_x, rate)


#: The least step between two knots, in x and in y: the model holds them in float32 (spacing 6e-8 near 1), where
#: closer knots could tie and the map would no longer be strictly increasing.
KNOT_GAP = 1e-6


def _identity() -> np.ndarray:
    return identity_knots().numpy().astype(np.float64)


def _strict_knots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(0, 0), the points strictly inside the unit square that keep x and y strictly increasing by at least
    :data:`KNOT_GAP`, and (1, 1)."""
    xs, ys = [0.0], [0.0]
    for xi, yi in zip(np.asarray(x, np.float64), np.asarray(y, np.float64), strict=True):
        if xs[-1] + KNOT_GAP < xi < 1.0 - KNOT_GAP and ys[-1] + KNOT_GAP < yi < 1.0 - KNOT_GAP:
            xs.append(float(xi))
            ys.append(float(yi))
    xs.append(1.0)
    ys.append(1.0)
    return np.array([xs, ys])


def fit_success_map(p_success: np.ndarray, success: np.ndarray, family: str) -> np.ndarray:
    """Knots (2, K) of the map of P(success) of ``family`` (one of :data:`SUCCESS_MAPS`) fitted on these calls."""
    if family == "identity":
        return _identity()
    if family == "platt":
        return platt_knots(*fit_platt(p_success, success))
    if family == "isotonic":
        return isotonic_knots(p_success, success)
    raise ValueError(f"unknown map of P(success) {family!r}; one of {SUCCESS_MAPS}")


def apply_knots(p: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """g(p) through ``knots`` (the numpy twin of ``ctm.calibration.interpolate``)."""
    return np.interp(np.clip(np.asarray(p, np.float64), 0.0, 1.0), knots[0], knots[1])


def out_of_fold_ece(p_success: np.ndarray, success: np.ndarray, scene_id: np.ndarray, family: str,
                    folds: int = CV_FOLDS, seed: int = 0) -> float:
    """The ECE of P(success) when each validation scene's calls are mapped by a ``family`` map fitted on the other
    folds' scenes (the folds split whole scenes at random)."""
    scenes = np.unique(scene_id)
    fold_of = dict(zip(scenes.tolist(), np.random.default_rng(seed).permutation(len(scenes)) % folds, strict=True))
    fold = np.array([fold_of[int(s)] for s in scene_id])
    mapped = np.empty(len(p_success), np.float64)
    for k in range(folds):
        test = fold == k
        if test.any():
            mapped[test] = apply_knots(p_success[test], fit_success_map(p_success[~test], success[~test], family))
    return expected_calibration_error(mapped, success)


def calibrate_on(model: ContinuousThoughtMachine, data: GateDataset, index: np.ndarray,
                 max_success_refused: float | None = MAX_SUCCESS_REFUSED,
                 families: tuple[str, ...] = SUCCESS_MAPS,
                 temperature: float | None = None,
                 halting_auroc_loss: float | None = None) -> dict[str, object]:
    """With ``halting_auroc_loss``, first choose ε0 there (:func:`choose_epsilon0`, that margin). Fit the output
    temperature on ``data[index]`` (the validation scenes) in session mode, then the map of
    P(success) of the family (of ``families``) with the least out-of-fold ECE over those scenes, refitted on all of
    them (``temperature``: keep that T instead of fitting one), and set both in the model; unless
    ``max_success_refused`` is None, choose γ there (:func:`choose_gamma`) and set it in the model's config.
    Returns T, the map's family and knots, the validation NLL and ECE of P(success) before and after, each family's
    out-of-fold ECE, and what the gate refuses there at the chosen γ."""
    model.set_calibration()
    halting = {} if halting_auroc_loss is None else choose_epsilon0(model, data, index, halting_auroc_loss)
    verdicts = gate_verdicts(CTMGate(model), data, index, mode="session")
    probs = np.array([[v.probabilities[o] for o in OUTCOMES] for v in verdicts], dtype=np.float64)
    y = data.label[index].astype(np.int64)
    t = fit_temperature(probs, y) if temperature is None else float(temperature)
    log_p = np.log(np.clip(probs, 1e-12, 1.0))
    scaled = np.exp(scaled_log_probs(log_p, t))
    success = y == SUCCESS
    scenes = data.scene_id[index]
    cv = {f: out_of_fold_ece(scaled[:, SUCCESS], success, scenes, f) for f in families}
    family = min(families, key=lambda f: cv[f])
    knots = fit_success_map(scaled[:, SUCCESS], success, family)
    model.set_calibration(t, torch.as_tensor(knots, dtype=torch.float32))
    reported = model.reported_probabilities(torch.as_tensor(np.log(np.clip(probs, 1e-30, 1.0)))).numpy()
    out: dict[str, object] = {
        **halting, "temperature": t, "val_calls": len(index),
        "val_nll_before": temperature_nll(log_p, y, 1.0), "val_nll_after_temperature": temperature_nll(log_p, y, t),
        "val_nll_after": float(-np.mean(np.log(np.clip(reported[np.arange(len(y)), y], 1e-12, 1.0)))),
        "val_ece_p_success_before": expected_calibration_error(probs[:, SUCCESS], success),
        "val_ece_p_success_after_temperature": expected_calibration_error(scaled[:, SUCCESS], success),
        "val_ece_p_success_after": expected_calibration_error(reported[:, SUCCESS], success),
        "success_map": family, "success_map_knots": knots.tolist(),
        "success_map_out_of_fold_ece": cv, "success_map_folds": CV_FOLDS}
    if max_success_refused is not None:
        predicted = np.array([v.predicted == OUTCOMES[SUCCESS] for v in verdicts], dtype=bool)
        certainty = np.array([v.certainty for v in verdicts], dtype=np.float64)
        gamma = choose_gamma(predicted, certainty, success, max_success_refused)
        out["gamma_before"] = model.config.gamma
        if gamma is not None:                 # the weights' own γ from now on, as a file saved from them will say
            model.config = model.config.with_overrides({"gamma": gamma})
            model.trained_config = model.trained_config.with_overrides({"gamma": gamma})
        executed = predicted & (certainty >= model.config.gamma)
        out.update({"gamma": model.config.gamma, "gamma_max_success_refused": max_success_refused,
                    "gamma_met": gamma is not None,
                    "val_success_refused": float(np.mean(~executed[success])) if success.any() else None,
                    "val_non_success_refused": float(np.mean(~executed[~success])) if (~success).any() else None})
    else:
        out["gamma"] = model.config.gamma  # kept as it was
    return out


def main(argv: list[str] | None = None) -> int:
    """``ctm-mcp-calibrate``: fit T, the map of P(success) and γ of a trained weights file again, on its own
    validation scenes (generated again with ``ctm-mcp-datagen --scene-ids``), and write the weights with them. The
    network's weights are not touched, so every decision the gate makes at a given γ stays what it was."""
    import argparse
    import json
    import sys
    from pathlib import Path

    from ..weights import load_weights, read_weights_file, save_weights
    from .train import file_sha256

    p = argparse.ArgumentParser(prog="ctm-mcp-calibrate", description=main.__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, required=True, help="the trained weights file (.pt)")
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="dataset .npz files holding the weights' validation scenes (and no other)")
    p.add_argument("--fresh-data", type=Path, nargs="+", default=[], metavar="NPZ",
                   help="more calibration calls, from scenes that neither training nor testing saw: no training or "
                        "validation scene of the weights (a file that records no training scenes needs --fresh-from)")
    p.add_argument("--fresh-from", type=int, default=None, metavar="ID",
                   help="for weights that record no training scenes: the first scene id past the training data (the "
                        "training parts covered the scenes below it)")
    p.add_argument("--out", type=Path, required=True, help="weights file to write (may be --weights)")
    p.add_argument("--max-success-refused", type=float, default=MAX_SUCCESS_REFUSED, metavar="F")
    p.add_argument("--keep-gamma", action="store_true", help="keep the file's γ")
    p.add_argument("--keep-temperature", action="store_true",
                   help="keep the file's T and fit only the map of P(success): the order of P(success) over calls "
                        "(its AUROC) stays exactly the file's (a new T can reorder calls with three outcomes)")
    p.add_argument("--families", default=",".join(SUCCESS_MAPS),
                   help=f"maps of P(success) to choose among (default {','.join(SUCCESS_MAPS)})")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    families = tuple(f for f in args.families.split(",") if f)
    if not families or any(f not in SUCCESS_MAPS for f in families):
        p.error(f"--families takes a comma-separated subset of {','.join(SUCCESS_MAPS)}")
    torch.set_num_threads(args.threads)
    payload = read_weights_file(args.weights)
    metadata = dict(payload.get("metadata") or {})
    val_ids = set(int(i) for i in metadata.get("val_scene_ids") or [])
    if not val_ids:
        p.error(f"{args.weights} records no validation scenes (val_scene_ids); it cannot be calibrated again")
    model = load_weights(args.weights)
    data = GateDataset.load_many(args.data, model.config)
    present = set(int(i) for i in np.unique(data.scene_id))
    if not present <= val_ids:
        p.error(f"--data holds scenes that are not the weights' validation scenes: {sorted(present - val_ids)[:10]}; "
                "calibrating on training or test scenes is not allowed")
    fresh_ids: list[int] = []
    if args.fresh_data:
        train_ids = set(int(i) for i in metadata.get("train_scene_ids") or [])
        if not train_ids and args.fresh_from is None:
            p.error(f"{args.weights} records no training scenes: --fresh-data needs --fresh-from, the first scene "
                    "id the training data did not reach")
        fresh = GateDataset.load_many(args.fresh_data, model.config)
        fresh_ids = sorted(set(int(i) for i in np.unique(fresh.scene_id)))
        bad = [i for i in fresh_ids if i in train_ids or i in val_ids
               or (args.fresh_from is not None and i < args.fresh_from)]
        if bad:
            p.error(f"--fresh-data holds training or validation scenes (or scenes below --fresh-from): {bad[:10]}")
        data = GateDataset.load_many([*args.data, *args.fresh_data], model.config)
    missing = sorted(val_ids - present)
    if missing:
        print(f"ctm-mcp-calibrate: note: {len(missing)} validation scenes have no calls in --data "
              f"(a scene without a feasible call has none): {missing[:10]}", file=sys.stderr)
    previous = metadata.get("calibration") or {}
    kept_t = float(model.output_temperature) if args.keep_temperature else None
    result = calibrate_on(model, data, np.arange(len(data.label)),
                          None if args.keep_gamma else args.max_success_refused, families, kept_t)
    result["temperature_kept"] = kept_t is not None
    if "val_nll_before" in previous and not fresh_ids:
        same = abs(previous["val_nll_before"] - result["val_nll_before"]) < 1e-6
        print(f"ctm-mcp-calibrate: the uncalibrated validation NLL is {result['val_nll_before']:.6f}; the file's "
              f"training recorded {previous['val_nll_before']:.6f}"
              + ("" if same else " (the data differs from the validation scenes it was trained beside)"),
              file=sys.stderr)
        result["matches_training_validation"] = same
    metadata["calibration"] = result
    files = [*args.data, *args.fresh_data]
    metadata["calibration_data_files"] = [str(d) for d in files]
    metadata["calibration_data_file_sha256"] = [file_sha256(d) for d in files]
    metadata["calibration_fresh_scene_ids"] = fresh_ids  # calibration scenes beyond the validation split
    metadata["calibrated_from_sha256"] = payload["sha256"]
    digest = save_weights(model, args.out, metadata)
    print(json.dumps({k: v for k, v in result.items() if k != "success_map_knots"}, indent=2))
    print(f"wrote {args.out} (sha256 {digest[:16]}…)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
