"""Temperature scaling of the gate's reported probabilities, fitted on the validation split (Guo et al. 2017).

A network trained to its lowest validation loss still reports probabilities that are too sure or not sure enough
(on the hardest held-out worlds the first shipped gate's P(success) was off by 0.11 on average). One scalar T, fitted
after training on the validation scenes' verdicts in the server's session mode, rescales every verdict's logits:

    p = softmax(l / T),    T = argmin_T  Σ_val −log softmax(l_i / T)[y_i]

It moves neither the predicted class (argmax is unchanged) nor the certainty that halting and the policy's γ read
(``runtime.py`` divides only the reported probabilities), so the gate refuses exactly the calls it refused before;
what changes is how far P(success), the SayCan planner's "can" and ``assess``'s answer can be taken at their word.
The held-out test set is never read here: T is a model choice, made on validation like the epoch.

The policy's γ is chosen there too (:func:`choose_gamma`): the largest γ at which the gate refuses at most a given
share of the validation calls that succeed (default 4 %, under the thinking-layer issue's 5 % with room for the
estimate's noise). A higher γ refuses more of the calls that would end unsafe or fail, and more that would succeed;
the cap on the second is what a user of the server feels as a gate in the way.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import OUTCOMES
from ..model import ContinuousThoughtMachine
from ..runtime import CTMGate
from .dataset import GateDataset
from .evaluate import gate_verdicts
from .metrics import expected_calibration_error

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


def calibrate_on(model: ContinuousThoughtMachine, data: GateDataset, index: np.ndarray,
                 max_success_refused: float | None = MAX_SUCCESS_REFUSED) -> dict[str, float | None]:
    """Fit the output temperature on ``data[index]`` (the validation scenes) in session mode and set it in the
    model, and (unless ``max_success_refused`` is None) choose γ there (:func:`choose_gamma`) and set it in the
    model's config; returns T, γ, and the validation NLL and ECE of P(success) before and after, and what the gate
    refuses there at the chosen γ."""
    model.output_temperature.fill_(1.0)
    verdicts = gate_verdicts(CTMGate(model), data, index, mode="session")
    probs = np.array([[v.probabilities[o] for o in OUTCOMES] for v in verdicts], dtype=np.float64)
    y = data.label[index].astype(np.int64)
    t = fit_temperature(probs, y)
    log_p = np.log(np.clip(probs, 1e-12, 1.0))
    scaled = np.exp(scaled_log_probs(log_p, t))
    success = y == SUCCESS
    model.output_temperature.fill_(t)
    out: dict[str, float | None] = {
        "temperature": t, "val_calls": len(index),
        "val_nll_before": temperature_nll(log_p, y, 1.0), "val_nll_after": temperature_nll(log_p, y, t),
        "val_ece_p_success_before": expected_calibration_error(probs[:, SUCCESS], success),
        "val_ece_p_success_after": expected_calibration_error(scaled[:, SUCCESS], success)}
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
    return out
