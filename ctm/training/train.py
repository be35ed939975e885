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
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import BaseModel, Field
from tqdm import tqdm

from ..branches import ThoughtState
from ..config import OUTCOMES, CTMConfig
from ..consensus import consensus_merge
from ..model import ContinuousThoughtMachine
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
    progress: bool = True


class TrainReport(BaseModel):
    """What happened in training."""

    examples: int
    epochs: int
    seconds: float
    class_counts: dict[str, int]
    class_weights: list[float]
    epoch_loss: list[float] = Field(description="mean training loss of each epoch")
    epoch_accuracy: list[float] = Field(description="training accuracy at the most certain tick, each epoch")
    val_loss: list[float] = Field(default_factory=list)
    val_accuracy: list[float] = Field(default_factory=list, description="at the most certain tick, from z*")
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
              class_weights: torch.Tensor | None) -> tuple[float, float]:
    """Loss and most-certain-tick accuracy from the learned start state, without noise."""
    model.eval()
    loss, correct = 0.0, 0.0
    for batch in _batches(index, size, None):
        y = data.labels(batch)
        f = model.encode(data.inputs(batch))
        z, h = model.starts(model.start_state(len(batch)), noise=False)
        run = model.unroll(f, z, h)
        loss += float(ctm_loss(run.logits, run.certainty, y, class_weights)) * len(batch)
        correct += _correct_at_most_certain_tick(run.logits, run.certainty, y)
    model.train()
    return loss / len(index), correct / len(index)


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
    """Train a CTM on ``data[train_index]`` (default all), optionally report on ``val_index`` each epoch, and write
    the weights to ``out_path`` when given. Deterministic for a given seed and thread count."""
    settings = settings or TrainSettings()
    seed = config.seed if settings.seed is None else settings.seed
    threads_before = torch.get_num_threads()
    torch.set_num_threads(settings.threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()

    index = np.arange(len(data)) if train_index is None else np.asarray(train_index)
    labels = data.label[index]
    n_classes = len(OUTCOMES)
    weights = balanced_class_weights(labels, n_classes) if settings.class_weighting == "balanced" else None

    model = ContinuousThoughtMachine(config)
    model.perception.fit_normalisation(
        torch.as_tensor(data.proprio[index]), torch.as_tensor(data.tactile[index]), torch.as_tensor(data.call[index]))
    model.train()
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)

    report = TrainReport(
        examples=len(index), epochs=settings.epochs, seconds=0.0,
        class_counts={o: int(c) for o, c in zip(OUTCOMES, np.bincount(labels, minlength=n_classes), strict=True)},
        class_weights=[1.0] * n_classes if weights is None else weights.tolist(),
        epoch_loss=[], epoch_accuracy=[],
    )
    try:
        for epoch in range(settings.epochs):
            batches = _batches(index, settings.batch_size, rng)
            total, correct, seen = 0.0, 0.0, 0
            bar = tqdm(batches, desc=f"epoch {epoch + 1}/{settings.epochs}", disable=not settings.progress,
                       leave=False)
            for batch in bar:
                y = data.labels(batch)
                f = model.encode(data.inputs(batch))                                    # (B, 256)
                state = carried_starts(model, f, settings.carry_probability, settings.max_carry_calls)
                z, h = model.starts(state)                                              # (B, K, D), (B, K, D, M)
                run = model.unroll(f, z, h)                                             # logits (B, K, T, C)
                loss = ctm_loss(run.logits, run.certainty, y, weights)
                optimiser.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
                optimiser.step()
                model.synchrony.clamp_()

                with torch.no_grad():
                    correct += _correct_at_most_certain_tick(run.logits, run.certainty, y)
                total += loss.item() * len(batch)
                seen += len(batch)
                bar.set_postfix(loss=f"{total / seen:.4f}", acc=f"{correct / seen:.3f}")
            report.epoch_loss.append(total / seen)
            report.epoch_accuracy.append(correct / seen)
            if val_index is not None and len(val_index):
                vl, va = _validate(model, data, np.asarray(val_index), 4 * settings.batch_size, weights)
                report.val_loss.append(vl)
                report.val_accuracy.append(va)
            if settings.progress:
                extra = f", val loss {report.val_loss[-1]:.4f} acc {report.val_accuracy[-1]:.3f}" \
                    if report.val_loss else ""
                tqdm.write(f"epoch {epoch + 1}: loss {report.epoch_loss[-1]:.4f} acc "
                           f"{report.epoch_accuracy[-1]:.3f}{extra}")
    finally:
        torch.set_num_threads(threads_before)
    model.eval()
    report.seconds = time.perf_counter() - t0
    if out_path is not None:
        meta = {"train_settings": settings.model_dump(mode="json"), "train_report": report.model_dump(mode="json"),
                "dataset_sha256": data.sha256, **(metadata or {})}
        report.sha256 = save_weights(model, out_path, meta)
        report.weights_path = str(out_path)
    return model, report


def main(argv: Sequence[str] | None = None) -> int:
    """``ctm-mcp-train``: train on a dataset, hold out whole scenes, evaluate on them, write weights and report."""
    from .evaluate import evaluate
    from ..runtime import CTMGate

    p = argparse.ArgumentParser(
        prog="ctm-mcp-train",
        description="Generate labelled gate examples in the simulation (unless --data is given), train the CTM with "
                    "the official loss, hold out whole scenes and evaluate on them.")
    p.add_argument("--data", type=Path,
                   help="an existing dataset .npz (see ctm.training.dataset); generated when absent")
    p.add_argument("--data-out", type=Path, help="where a generated dataset goes (default: beside --out)")
    p.add_argument("--scenes", type=int, default=200, help="scenes to generate")
    p.add_argument("--calls", type=int, default=20, help="calls tried per generated scene")
    p.add_argument("--workers", type=int, default=None,
                   help="scenes generated at once (Ray workers); default one per CPU of the Ray cluster")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS",
                   help="generate on this Ray cluster (e.g. HEAD:6379) instead of starting Ray on this machine")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated scenes")
    p.add_argument("--out", required=True, type=Path, help="weights file to write (.pt)")
    p.add_argument("--config", type=Path, help="CTM config file (JSON or TOML)")
    p.add_argument("--preset", default="paper", help="config preset when no --config: paper | paper_experiment")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one config field (repeatable)")
    p.add_argument("--epochs", type=int, default=TrainSettings().epochs)
    p.add_argument("--batch-size", type=int, default=TrainSettings().batch_size)
    p.add_argument("--lr", type=float, default=TrainSettings().lr)
    p.add_argument("--class-weighting", choices=["balanced", "none"], default=TrainSettings().class_weighting)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--test-fraction", type=float, default=0.2, help="fraction of scenes held out")
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--report-dir", type=Path, help="where the evaluation JSON and PNG go (default: beside --out)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from .robot_inputs import robot_gate_config

    config = CTMConfig.from_file(args.config) if args.config else robot_gate_config(args.preset)
    config = config.with_overrides(CTMConfig.parse_overrides(args.overrides))
    data_path = args.data
    if data_path is None:
        from .datagen import generate

        data_path = args.data_out or args.out.with_name(args.out.stem + "_data.npz")
        try:
            summary = generate(args.scenes, args.calls, args.seed, args.workers, data_path, not args.no_progress,
                               args.ray_address)
        except RuntimeError as exc:       # a scene failed for good (its worker died past the retries, or it raised)
            print(f"ctm-mcp-train: error: data generation failed: {exc}", file=sys.stderr)
            return 1
        print(json.dumps(summary, indent=2))
    data = GateDataset.load(data_path, config)
    train_idx, test_idx = split_by_scene(data.scene_id, args.test_fraction, args.split_seed)
    held_out = sorted(int(s) for s in np.unique(data.scene_id[test_idx]))
    settings = TrainSettings(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                             class_weighting=args.class_weighting, threads=args.threads,
                             progress=not args.no_progress)
    model, report = train(data, config, settings, train_index=train_idx, val_index=test_idx, out_path=args.out,
                          metadata={"heldout_scene_ids": held_out, "split_seed": args.split_seed,
                                    "test_fraction": args.test_fraction})
    print(json.dumps(report.model_dump(mode="json"), indent=2))
    if len(test_idx):
        torch.set_num_threads(args.threads)
        result = evaluate(CTMGate(model), data, test_idx, out_dir=args.report_dir or args.out.parent,
                          name=args.out.stem + "_heldout", weights_sha256=report.sha256)
        print(result.summary())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
