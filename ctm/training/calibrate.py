"""Temperature scaling of the gate's reported probabilities, fitted on the validation split (Guo et al. 2017).

A network trained to its lowest validation loss still reports probabilities that are too sure or not sure enough
(on the hardest held-out worlds the first shipped gate's P(success) was off by 0.11 on average). One scalar T, fitted
after training on the validation scenes' verdicts in the server's session mode, rescales every verdict's logits:

    p = softmax(l / T),    T = argmin_T  Σ_val −log softmax(l_i / T)[y_i]

It moves neither the predicted class (argmax is unchanged) nor the certainty that halting and the policy's γ read
(``runtime.py`` divides only the reported probabilities), so the gate refuses exactly the calls it refused before;
what changes is how far P(success), the SayCan planner's "can" and ``assess``'s answer can be taken at their word.
The held-out test set is never read here: T is a model choice, made on validation like the epoch.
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


def calibrate_on(model: ContinuousThoughtMachine, data: GateDataset, index: np.ndarray) -> dict[str, float]:
    """Fit the output temperature on ``data[index]`` (the validation scenes) in session mode and set it in the
    model; returns T and the validation NLL and ECE of P(success) before and after (``calibrate.py``)."""
    model.output_temperature.fill_(1.0)
    verdicts = gate_verdicts(CTMGate(model), data, index, mode="session")
    probs = np.array([[v.probabilities[o] for o in OUTCOMES] for v in verdicts], dtype=np.float64)
    y = data.label[index].astype(np.int64)
    t = fit_temperature(probs, y)
    log_p = np.log(np.clip(probs, 1e-12, 1.0))
    scaled = np.exp(scaled_log_probs(log_p, t))
    success = y == SUCCESS
    model.output_temperature.fill_(t)
    return {"temperature": t, "val_calls": len(index),
            "val_nll_before": temperature_nll(log_p, y, 1.0), "val_nll_after": temperature_nll(log_p, y, t),
            "val_ece_p_success_before": expected_calibration_error(probs[:, SUCCESS], success),
            "val_ece_p_success_after": expected_calibration_error(scaled[:, SUCCESS], success)}
