"""Baselines the learned gate is judged against (``ablation.py`` puts them in one table with the CTM).

* The symbolic checks alone. Every call the gate sees has passed ``KitchenRobot.precheck``, so the rules predict
  success for all of them: P(success) = 1, AUROC 0.5, accuracy the success rate, and every non-success let through.
  Nothing to train; ``ablation.py`` computes its row directly.
* A call-only MLP (:class:`CallMLP`): what the call vector alone (tool, hand, target pose in the robot frame, object
  kind: ``robot/sensors.py CALL_FEATURES``) predicts, without camera, proprioception, touch or thinking ticks,

      p = softmax(W3 relu(W2 relu(W1 x̂))),   x̂ = clamp((x − μ)/σ, −10, 10)   (μ, σ of the training split)

  trained with cross-entropy (Adam, unweighted: the CTM's default prior) on the same training split as the CTM and
  early-stopped on the same validation split: the weights of the epoch of lowest validation cross-entropy are kept,
  and training stops ``patience`` epochs after it. If the CTM does not beat it, its sensors and its thinking add
  nothing the call did not already say.
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, Field
from torch import nn

from ..config import OUTCOMES
from ..encoders import FeatureNormaliser


class MLPSettings(BaseModel):
    """Training settings of the call-only MLP."""

    hidden: int = Field(64, ge=1)
    epochs: int = Field(300, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(3e-3, gt=0.0)
    weight_decay: float = Field(1e-4, ge=0.0)
    patience: int = Field(30, ge=1, description="epochs without a lower validation cross-entropy before stopping")
    seed: int = 0
    threads: int = Field(1, ge=1)


class MLPReport(BaseModel):
    """What happened in training."""

    examples: int
    val_examples: int
    epochs_run: int
    best_epoch: int
    train_loss: list[float]
    val_loss: list[float]
    seconds: float


class CallMLP(nn.Module):
    """Normalised call vector → C outcome logits (two hidden ReLU layers)."""

    def __init__(self, call_dim: int, hidden: int = 64, n_classes: int = len(OUTCOMES), seed: int = 0) -> None:
        super().__init__()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.norm = FeatureNormaliser(call_dim)
            self.net = nn.Sequential(nn.Linear(call_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                     nn.Linear(hidden, n_classes))

    def forward(self, call: torch.Tensor) -> torch.Tensor:
        """(B, call_dim) → logits (B, C)."""
        return self.net(self.norm(call))

    @torch.no_grad()
    def predict_proba(self, call: np.ndarray) -> np.ndarray:
        """(N, call_dim) → softmax probabilities (N, C)."""
        self.eval()
        return torch.softmax(self(torch.as_tensor(call, dtype=torch.float32)), dim=-1).numpy()


def train_call_mlp(
    call: np.ndarray, label: np.ndarray, train_index: np.ndarray, val_index: np.ndarray | None = None,
    settings: MLPSettings | None = None,
) -> tuple[CallMLP, MLPReport]:
    """Fit a :class:`CallMLP` on ``call[train_index]``; with ``val_index``, keep the epoch of lowest validation
    cross-entropy and stop ``patience`` epochs after it (without, run all epochs). Deterministic for a seed."""
    settings = settings or MLPSettings()
    t0 = time.perf_counter()
    threads_before = torch.get_num_threads()
    torch.set_num_threads(settings.threads)
    x = torch.as_tensor(call, dtype=torch.float32)
    y = torch.as_tensor(label, dtype=torch.int64)
    train_index = np.asarray(train_index)
    val = None if val_index is None or not len(val_index) else torch.as_tensor(np.asarray(val_index))
    model = CallMLP(x.shape[1], settings.hidden, seed=settings.seed)
    model.norm.fit(x[train_index])
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    rng = np.random.default_rng(settings.seed)
    train_loss: list[float] = []
    val_loss: list[float] = []
    best, best_epoch, best_state = math.inf, 0, None
    try:
        for epoch in range(settings.epochs):
            model.train()
            order = rng.permutation(train_index)
            total = 0.0
            for i in range(0, len(order), settings.batch_size):
                batch = torch.as_tensor(order[i : i + settings.batch_size])
                loss = F.cross_entropy(model(x[batch]), y[batch])
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                optimiser.step()
                total += loss.item() * len(batch)
            train_loss.append(total / len(order))
            if val is None:
                best_epoch = epoch + 1
                continue
            model.eval()
            with torch.no_grad():
                v = float(F.cross_entropy(model(x[val]), y[val]))
            val_loss.append(v)
            if v < best:
                best, best_epoch, best_state = v, epoch + 1, copy.deepcopy(model.state_dict())
            elif epoch + 1 - best_epoch >= settings.patience:
                break
    finally:
        torch.set_num_threads(threads_before)
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    report = MLPReport(examples=len(train_index), val_examples=0 if val is None else len(val),
                       epochs_run=len(train_loss), best_epoch=best_epoch, train_loss=train_loss, val_loss=val_loss,
                       seconds=time.perf_counter() - t0)
    return model, report


__all__ = ["CallMLP", "MLPReport", "MLPSettings", "train_call_mlp"]
