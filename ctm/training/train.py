"""Training of the gate's CTM on labelled tool calls, with the official CTM loss.

Loss (Darlow et al. 2025): for each example and branch, over all T = max_slabs × L ticks of the full unrolled run,

    t₁ = argmin_t CE_t,   t₂ = argmax_t c_t,   ℓ = (CE_{t₁} + CE_{t₂}) / 2

averaged over branches, then over the batch. The first term lets the model be right at *some* tick, the second makes
the tick where it is most certain a right one: that is what makes certainty-based halting meaningful.

Class weighting (``class_weighting="balanced"``, the default): the simulated data are imbalanced and the gate's job
is to catch the rare failure classes, so each example's ℓ is weighted by N / (C n_y) (classes absent from the training
split get weight 0) and the batch loss is Σ w ℓ / Σ w. The price: the predicted probabilities are those of a balanced
prior, so P(success) is calibrated to a 25 % prior, not the data's; ``"none"`` trains on the data's own prior.

Carried state: at run time every decision starts from the thought state the session carried in (``runtime.py``). So
that training sees such starts, a ``carry_probability`` fraction of the examples start from
z = βⁿ z* + (1 − βⁿ) z_merged (and the same for the history), where z_merged is the consensus state left by a
gradient-free run on *another* example of the batch and n ~ U{1 … max_carry_calls} stands for how many decisions ago
the session began.

Affect (``ctm/affect.py``): the affect decoder is trained toward a stated target, the risk of the current call,

    ‖e‖* = e_max · 1[y ≠ success],    e_max = (ε_cap/ε0 − 1)/α,

so that ε = min(ε0(1 + α‖e‖), ε_cap) sits at ε0 on a call that succeeds and at the cap on one that ends unsafe or
fails (ε0, α, ε_cap of the training config). The term is λ · mean over the S = max_slabs slab ends of
(‖e_s‖ − ‖e‖*)², where e_s = AffectDecoder(S_merged,s) is decoded from the consensus synchrony
S_merged,s = Σ_k c_k S_k / Σ_k c_k at the end of slab s — exactly the ticks and the vector the runtime reads ε from
(``runtime.py``). The consensus weights c_k are detached (the affect term does not steer the certainty, which the CTM
loss governs); its gradient reaches the decoder and, through S, the core and the encoders. The whole loss is

    L = ℓ_CTM + λ · ℓ_affect       (λ = ``TrainSettings.affect_weight``, 0 turns it off)

so a call that looks risky raises ε and keeps the gate thinking, and an easy one may halt after one slab.

Validation and selection: given ``val_index`` (whole scenes of the training files, never the test set), the loss L is
measured on it after every epoch from the learned start state without noise; the weights of the epoch with the
lowest validation L are the ones returned and written (``restore_best``), and training stops after ``patience``
epochs without a new lowest validation L. The held-out test set is a separate file that training never reads.
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, Field
from tqdm import tqdm

from ..branches import ThoughtState
from ..certainty import normalised_certainty
from ..config import OUTCOMES, CTMConfig
from ..consensus import consensus_merge, consensus_weights
from ..model import ContinuousThoughtMachine, Unroll
from ..weights import save_weights
from .dataset import GateDataset, split_by_scene


class TrainSettings(BaseModel):
    """Optimisation settings (not part of the model: they are recorded in the weights file's metadata)."""

    epochs: int = Field(16, ge=1)
    batch_size: int = Field(64, ge=1)
    lr: float = Field(1e-3, gt=0.0)
    weight_decay: float = Field(0.0, ge=0.0)
    grad_clip: float = Field(1.0, gt=0.0, description="max global gradient norm")
    # "none": with balanced weights P(success) is pulled toward a uniform prior and the gate refuses a third of the
    # calls that would succeed; unweighted it is calibrated (held-out ECE of P(success) 0.19 balanced vs 0.03 none).
    class_weighting: Literal["balanced", "none"] = "none"
    carry_probability: float = Field(0.5, ge=0.0, le=1.0)
    max_carry_calls: int = Field(20, ge=1)
    threads: int = Field(2, ge=1, description="torch CPU threads")
    seed: int | None = Field(None, description="seed of shuffling, noise and carry draws; default the config's")
    affect_weight: float = Field(
        0.5, ge=0.0, description="λ of the affect term λ·MSE(‖e‖, e_max·1[y ≠ success]); 0 leaves the decoder "
                                 "untrained")
    patience: int | None = Field(
        None, ge=1, description="stop after this many epochs without a lower validation loss (None: run all epochs)")
    restore_best: bool = Field(
        True, description="with a validation split, return (and write) the weights of the epoch of lowest val loss")
    progress: bool = True


class TrainReport(BaseModel):
    """What happened in training."""

    examples: int
    epochs: int
    seconds: float
    class_counts: dict[str, int]
    class_weights: list[float]
    epoch_loss: list[float] = Field(description="mean training loss L = ℓ_CTM + λ ℓ_affect of each epoch")
    epoch_affect_loss: list[float] = Field(default_factory=list, description="mean ℓ_affect of each epoch")
    epoch_accuracy: list[float] = Field(description="training accuracy at the most certain tick, each epoch")
    val_loss: list[float] = Field(default_factory=list, description="validation L, each epoch (selects the epoch)")
    val_ctm_loss: list[float] = Field(default_factory=list)
    val_affect_loss: list[float] = Field(default_factory=list)
    val_accuracy: list[float] = Field(default_factory=list, description="at the most certain tick, from z*")
    val_examples: int = 0
    best_epoch: int | None = Field(None, description="1-based epoch whose weights were kept (lowest val loss)")
    stopped_early: bool = False
    affect_weight: float = 0.0
    affect_target_max: float = Field(0.0, description="e_max = (ε_cap/ε0 − 1)/α, the target ‖e‖ of a non-success")
    weights_path: str | None = None
    sha256: str | None = None


def ctm_loss(
    logits: torch.Tensor, certainty: torch.Tensor, labels: torch.Tensor, class_weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Official CTM loss. logits (B, K, T, C), certainty (B, K, T), labels (B,) → scalar.

    ℓ_{b,k} = (CE_{b,k,t₁} + CE_{b,k,t₂}) / 2 with t₁ = argmin_t CE, t₂ = argmax_t c; mean over k; then the mean over b
    (weighted by ``class_weights[label]`` when given)."""
    b, k, t, c = logits.shape
    target = labels.view(b, 1, 1).expand(b, k, t)
    ce = F.cross_entropy(logits.reshape(-1, c), target.reshape(-1), reduction="none").view(b, k, t)
    t_lowest = ce.argmin(dim=-1, keepdim=True)              # (B, K, 1)
    t_certain = certainty.argmax(dim=-1, keepdim=True)      # (B, K, 1)
    per_example = 0.5 * (ce.gather(-1, t_lowest) + ce.gather(-1, t_certain)).squeeze(-1).mean(dim=1)  # (B,)
    if class_weights is None:
        return per_example.mean()
    w = class_weights[labels]
    return (w * per_example).sum() / w.sum().clamp_min(1e-12)


def balanced_class_weights(labels: np.ndarray, n_classes: int) -> torch.Tensor:
    """w_c = N / (C n_c), 0 for a class with no example."""
    counts = np.bincount(labels, minlength=n_classes).astype(np.float64)
    present = counts > 0
    w = np.zeros(n_classes)
    w[present] = len(labels) / (present.sum() * counts[present])
    return torch.as_tensor(w, dtype=torch.float32)


SUCCESS = OUTCOMES.index("success")


def affect_target_max(config: CTMConfig) -> float:
    """e_max = (ε_cap/ε0 − 1)/α: the smallest ‖e‖ at which ε = min(ε0(1 + α‖e‖), ε_cap) reaches the cap (0 when
    α = 0 or ε0 ≥ ε_cap: ε cannot move, and the affect target is then 0)."""
    if config.epsilon_alpha <= 0.0 or config.epsilon0 >= config.epsilon_cap:
        return 0.0
    return (config.epsilon_cap / config.epsilon0 - 1.0) / config.epsilon_alpha


def affect_target(labels: torch.Tensor, config: CTMConfig) -> torch.Tensor:
    """‖e‖* = e_max · 1[y ≠ success], (B,) → (B,)."""
    return affect_target_max(config) * (labels != SUCCESS).to(torch.float32)


def unroll_with_slab_sync(
    model: ContinuousThoughtMachine, f: torch.Tensor, z: torch.Tensor, history: torch.Tensor
) -> tuple[Unroll, torch.Tensor]:
    """``model.unroll`` (every tick's logits and certainty, the same ops in the same order) plus the branches'
    synchrony vectors at the end of each slab, where the runtime reads certainty and affect: (B, K, S, P) with
    S = max_slabs."""
    cfg = model.config
    length = cfg.ticks_per_slab
    ctx = model.context(f)
    sync = model.synchrony.init_state(z.shape[0], z.shape[1])
    logits, slab_sync = [], []
    for t in range(cfg.total_ticks):
        z, history, sync = model.tick(z, history, sync, ctx)
        s = model.synchrony.read(sync)                           # (B, K, P)
        logits.append(model.head(s))                             # (B, K, C)
        if (t + 1) % length == 0:
            slab_sync.append(s)
    stacked = torch.stack(logits, dim=2)                         # (B, K, T, C)
    run = Unroll(logits=stacked, certainty=normalised_certainty(stacked), z=z, history=history)
    return run, torch.stack(slab_sync, dim=2)                    # (B, K, S, P)


def slab_affect_norm(model: ContinuousThoughtMachine, slab_sync: torch.Tensor, run: Unroll) -> torch.Tensor:
    """‖e‖ at each slab end, as the runtime computes it: e = AffectDecoder(Σ_k w_k S_k) with the consensus weights
    w_k = c_k / Σ_j c_j of that slab's branch certainties (detached). slab_sync (B, K, S, P) → (B, S)."""
    length = model.config.ticks_per_slab
    c = run.certainty[:, :, length - 1 :: length].detach()     # (B, K, S) certainty at the slab ends
    w = consensus_weights(c.transpose(1, 2)).transpose(1, 2)    # (B, K, S), summing to 1 over K
    merged = (w.unsqueeze(-1) * slab_sync).sum(dim=1)           # (B, S, P)  S_merged at each slab end
    return model.affect(merged).norm(dim=-1)                    # (B, S)


def affect_loss(norm: torch.Tensor, labels: torch.Tensor, config: CTMConfig,
                class_weights: torch.Tensor | None = None) -> torch.Tensor:
    """ℓ_affect = mean over slab ends of (‖e_s‖ − e_max·1[y ≠ success])², then over the batch (weighted by
    ``class_weights[label]`` when given). norm (B, S), labels (B,) → scalar."""
    per_example = (norm - affect_target(labels, config)[:, None]).square().mean(dim=1)    # (B,)
    if class_weights is None:
        return per_example.mean()
    w = class_weights[labels]
    return (w * per_example).sum() / w.sum().clamp_min(1e-12)


def gate_loss(model: ContinuousThoughtMachine, f: torch.Tensor, z: torch.Tensor, history: torch.Tensor,
              labels: torch.Tensor, class_weights: torch.Tensor | None, affect_weight: float
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, Unroll]:
    """L = ℓ_CTM + λ ℓ_affect for one batch from branch starts z, history. Returns (L, ℓ_CTM, ℓ_affect, run)."""
    run, slab_sync = unroll_with_slab_sync(model, f, z, history)
    ctm = ctm_loss(run.logits, run.certainty, labels, class_weights)
    if affect_weight > 0.0:
        aff = affect_loss(slab_affect_norm(model, slab_sync, run), labels, model.config, class_weights)
    else:
        aff = torch.zeros(())
    return ctm + affect_weight * aff, ctm, aff, run


def carried_starts(
    model: ContinuousThoughtMachine, f: torch.Tensor, probability: float, max_calls: int
) -> ThoughtState:
    """Per-example start states: the learned start, or (with ``probability``) a state carried in from a run on
    another example of the batch, z = βⁿ z* + (1 − βⁿ) z_merged, n ~ U{1 … max_calls}. Gradients reach z* either way."""
    batch = f.shape[0]
    start = model.start_state(batch)                                    # (B, D), (B, D, M)
    carry = torch.rand(batch) < probability                             # (B,)
    if probability <= 0.0 or not bool(carry.any()):
        return start
    with torch.no_grad():
        other = torch.randperm(batch)
        z0, h0 = model.starts(model.start_state(batch))
        run = model.unroll(f.detach()[other], z0, h0)
        weight = run.certainty[..., -1]                                 # (B, K) certainty at the last tick
        z_merged = consensus_merge(run.z, weight)                       # (B, D)
        h_merged = consensus_merge(run.history, weight)                 # (B, D, M)
        n = torch.randint(1, max_calls + 1, (batch,), dtype=torch.float32)
        keep = torch.where(carry, model.config.carry_beta ** n, torch.ones(batch))  # (B,) βⁿ, or 1: no carry
    return ThoughtState(
        z=keep[:, None] * start.z + (1 - keep[:, None]) * z_merged,
        history=keep[:, None, None] * start.history + (1 - keep[:, None, None]) * h_merged,
    )


def _batches(index: np.ndarray, size: int, rng: np.random.Generator | None) -> list[np.ndarray]:
    order = index if rng is None else rng.permutation(index)
    return [np.sort(order[i : i + size]) for i in range(0, len(order), size)]


def _correct_at_most_certain_tick(logits: torch.Tensor, certainty: torch.Tensor, labels: torch.Tensor) -> float:
    """Σ over the batch of the fraction of branches whose prediction at their most certain tick is right."""
    t = certainty.argmax(-1)                                                    # (B, K)
    pred = logits.gather(2, t[..., None, None].expand(-1, -1, 1, logits.shape[-1])).squeeze(2).argmax(-1)  # (B, K)
    return float((pred == labels[:, None]).float().mean(1).sum())


@torch.no_grad()
def _validate(model: ContinuousThoughtMachine, data: GateDataset, index: np.ndarray, size: int,
              class_weights: torch.Tensor | None, affect_weight: float) -> dict[str, float]:
    """L, ℓ_CTM, ℓ_affect and most-certain-tick accuracy from the learned start state, without noise."""
    model.eval()
    totals = {"loss": 0.0, "ctm_loss": 0.0, "affect_loss": 0.0, "accuracy": 0.0}
    for batch in _batches(index, size, None):
        y = data.labels(batch)
        f = model.encode(data.inputs(batch))
        z, h = model.starts(model.start_state(len(batch)), noise=False)
        loss, ctm, aff, run = gate_loss(model, f, z, h, y, class_weights, affect_weight)
        totals["loss"] += float(loss) * len(batch)
        totals["ctm_loss"] += float(ctm) * len(batch)
        totals["affect_loss"] += float(aff) * len(batch)
        totals["accuracy"] += _correct_at_most_certain_tick(run.logits, run.certainty, y)
    model.train()
    return {k: v / len(index) for k, v in totals.items()}


def train(
    data: GateDataset,
    config: CTMConfig,
    settings: TrainSettings | None = None,
    *,
    train_index: np.ndarray | None = None,
    val_index: np.ndarray | None = None,
    out_path: str | Path | None = None,
    metadata: dict[str, Any] | None = None,
) -> tuple[ContinuousThoughtMachine, TrainReport]:
    """Train a CTM on ``data[train_index]`` (default all); with ``val_index``, measure the validation loss each
    epoch, keep the weights of its lowest epoch and stop early after ``settings.patience`` epochs without a new
    lowest; write the weights to ``out_path`` when given. Deterministic for a given seed and thread count."""
    settings = settings or TrainSettings()
    seed = config.seed if settings.seed is None else settings.seed
    threads_before = torch.get_num_threads()
    torch.set_num_threads(settings.threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()

    index = np.arange(len(data)) if train_index is None else np.asarray(train_index)
    val = None if val_index is None or not len(val_index) else np.asarray(val_index)
    if val is not None and np.intersect1d(index, val).size:
        raise ValueError("the validation examples overlap the training examples")
    labels = data.label[index]
    n_classes = len(OUTCOMES)
    weights = balanced_class_weights(labels, n_classes) if settings.class_weighting == "balanced" else None
    lam = settings.affect_weight

    model = ContinuousThoughtMachine(config)
    model.perception.fit_normalisation(
        torch.as_tensor(data.proprio[index]), torch.as_tensor(data.tactile[index]), torch.as_tensor(data.call[index]))
    model.train()
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)

    report = TrainReport(
        examples=len(index), epochs=settings.epochs, seconds=0.0,
        class_counts={o: int(c) for o, c in zip(OUTCOMES, np.bincount(labels, minlength=n_classes), strict=True)},
        class_weights=[1.0] * n_classes if weights is None else weights.tolist(),
        epoch_loss=[], epoch_accuracy=[], val_examples=0 if val is None else len(val),
        affect_weight=lam, affect_target_max=affect_target_max(config),
    )
    best_loss, best_state, since_best = math.inf, None, 0
    try:
        for epoch in range(settings.epochs):
            batches = _batches(index, settings.batch_size, rng)
            total, total_affect, correct, seen = 0.0, 0.0, 0.0, 0
            bar = tqdm(batches, desc=f"epoch {epoch + 1}/{settings.epochs}", disable=not settings.progress,
                       leave=False)
            for batch in bar:
                y = data.labels(batch)
                f = model.encode(data.inputs(batch))                                    # (B, 256)
                state = carried_starts(model, f, settings.carry_probability, settings.max_carry_calls)
                z, h = model.starts(state)                                              # (B, K, D), (B, K, D, M)
                loss, _, aff, run = gate_loss(model, f, z, h, y, weights, lam)          # logits (B, K, T, C)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
                optimiser.step()
                model.synchrony.clamp_()

                with torch.no_grad():
                    correct += _correct_at_most_certain_tick(run.logits, run.certainty, y)
                total += loss.item() * len(batch)
                total_affect += aff.item() * len(batch)
                seen += len(batch)
                bar.set_postfix(loss=f"{total / seen:.4f}", acc=f"{correct / seen:.3f}")
            report.epoch_loss.append(total / seen)
            report.epoch_affect_loss.append(total_affect / seen)
            report.epoch_accuracy.append(correct / seen)
            if val is not None:
                v = _validate(model, data, val, 4 * settings.batch_size, weights, lam)
                report.val_loss.append(v["loss"])
                report.val_ctm_loss.append(v["ctm_loss"])
                report.val_affect_loss.append(v["affect_loss"])
                report.val_accuracy.append(v["accuracy"])
                if v["loss"] < best_loss:
                    best_loss, since_best, report.best_epoch = v["loss"], 0, epoch + 1
                    if settings.restore_best:
                        best_state = copy.deepcopy(model.state_dict())
                else:
                    since_best += 1
            if settings.progress:
                extra = f", val loss {report.val_loss[-1]:.4f} acc {report.val_accuracy[-1]:.3f}" \
                    if report.val_loss else ""
                tqdm.write(f"epoch {epoch + 1}: loss {report.epoch_loss[-1]:.4f} (affect "
                           f"{report.epoch_affect_loss[-1]:.4f}) acc {report.epoch_accuracy[-1]:.3f}{extra}")
            if settings.patience is not None and since_best >= settings.patience:
                report.stopped_early = True
                break
    finally:
        torch.set_num_threads(threads_before)
    if best_state is not None:
        model.load_state_dict(best_state)
    elif val is None:
        report.best_epoch = len(report.epoch_loss)
    model.eval()
    report.seconds = time.perf_counter() - t0
    if out_path is not None:
        write_trained(model, report, settings, data, out_path, metadata)
    return model, report


def write_trained(model: ContinuousThoughtMachine, report: TrainReport, settings: TrainSettings, data: GateDataset,
                  out_path: str | Path, metadata: dict[str, Any] | None = None) -> None:
    """Write the trained weights with the training settings, report and dataset digest in their metadata (plus
    ``metadata``), and record the file and its digest in ``report``."""
    meta = {"train_settings": settings.model_dump(mode="json"), "train_report": report.model_dump(mode="json"),
            "dataset_sha256": data.sha256, **(metadata or {})}
    report.sha256 = save_weights(model, out_path, meta)
    report.weights_path = str(out_path)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (what ``GateDataset.load`` records as a dataset's digest)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def split_train_val_test(scene_id: np.ndarray, val_fraction: float, test_fraction: float = 0.0, seed: int = 0
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(train, val, test) indices, whole scenes each: a seeded ``test_fraction`` of the scenes is held out first
    (none when 0), then a ``val_fraction`` of the scenes that are left goes to validation (none when 0). No scene
    is on two sides, and the validation split is drawn only from what is not test."""
    everything = np.arange(len(scene_id))
    if test_fraction > 0.0:
        rest, test = split_by_scene(scene_id, test_fraction, seed)
    else:
        rest, test = everything, everything[:0]
    if val_fraction > 0.0:
        train_rel, val_rel = split_by_scene(scene_id[rest], val_fraction, seed + 1)
        train_idx, val_idx = rest[train_rel], rest[val_rel]
    else:
        train_idx, val_idx = rest, everything[:0]
    return train_idx, val_idx, test
