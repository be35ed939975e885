"""``ctm-mcp-train``: train the gate's CTM (:mod:`.train`) on the training files' scenes, choose the epoch on a
validation split of them, fit the output temperature and the map of P(success) and choose γ there
(:mod:`.calibrate`), write the weights and report. The held-out test file is never read here
(``ctm-mcp-gate-table`` reads it).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..config import CTMConfig
from .dataset import GateDataset
from .train import TrainSettings, file_sha256, split_train_val_test, train, write_trained


def main(argv: Sequence[str] | None = None) -> int:
    """``ctm-mcp-train``: train on the training files' scenes, select the epoch on a validation split of them, write
    weights and report. The held-out test file is never read here (``ctm-mcp-gate-table`` reads it)."""
    from ..runtime import CTMGate
    from .calibrate import MAX_HALTING_AUROC_LOSS, MAX_SUCCESS_REFUSED, calibrate_on
    from .evaluate import evaluate

    p = argparse.ArgumentParser(
        prog="ctm-mcp-train",
        description="Generate labelled gate examples in the simulation (unless --data is given), train the CTM with "
                    "the official loss plus the affect term, choose the epoch on a validation split of whole "
                    "scenes of the training data, and write the weights. The held-out test set is a separate file "
                    "this command never reads.")
    p.add_argument("--data", type=Path, nargs="+",
                   help="one or more dataset .npz files (parts of one generation, see ctm.training.dataset) read "
                        "as one; generated when absent")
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
    defaults = TrainSettings()
    p.add_argument("--epochs", type=int, default=defaults.epochs)
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--lr", type=float, default=defaults.lr)
    p.add_argument("--class-weighting", choices=["balanced", "none"], default=defaults.class_weighting)
    p.add_argument("--affect-weight", type=float, default=defaults.affect_weight,
                   help="λ of the affect term (0: the affect decoder stays untrained)")
    p.add_argument("--patience", type=int, default=None,
                   help="stop after this many epochs without a lower validation loss (default: run all epochs; "
                        "the best epoch's weights are kept either way)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--val-fraction", type=float, default=0.15,
                   help="fraction of the training scenes held out for validation (epoch selection, early stopping)")
    p.add_argument("--test-fraction", type=float, default=0.0,
                   help="fraction of the scenes of --data held out as an internal test split, evaluated after "
                        "training (default 0: the held-out test set is a separate file, see ctm-mcp-gate-table)")
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--no-calibrate", dest="calibrate", action="store_false",
                   help="leave the reported probabilities uncalibrated (default: fit the output temperature and "
                        "the map of P(success) on the validation split, see ctm.training.calibrate)")
    p.add_argument("--max-success-refused", type=float, default=MAX_SUCCESS_REFUSED, metavar="F",
                   help="choose γ on the validation split: the largest at which the gate refuses at most this share "
                        f"of the calls that succeed (default {MAX_SUCCESS_REFUSED}; see ctm.training.calibrate)")
    p.add_argument("--keep-gamma", action="store_true",
                   help="keep the config's γ instead of choosing it on the validation split")
    p.add_argument("--halting-auroc-loss", type=float, default=MAX_HALTING_AUROC_LOSS, metavar="D",
                   help="choose the halting threshold ε0 on the validation split: the lowest (of 0.75 down to 0.45) "
                        f"that costs at most D of AUROC there (default {MAX_HALTING_AUROC_LOSS}; see "
                        "ctm.training.calibrate)")
    p.add_argument("--keep-epsilon0", action="store_true",
                   help="keep the config's ε0 instead of choosing it on the validation split")
    p.add_argument("--report-dir", type=Path, help="where the evaluation JSON and PNG go (default: beside --out)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from .robot_inputs import robot_gate_config

    config = CTMConfig.from_file(args.config) if args.config else robot_gate_config(args.preset)
    config = config.with_overrides(CTMConfig.parse_overrides(args.overrides))
    data_paths: list[Path] = list(args.data or [])
    if not data_paths:
        from .datagen import generate

        data_path = args.data_out or args.out.with_name(args.out.stem + "_data.npz")
        try:
            summary = generate(args.scenes, args.calls, args.seed, args.workers, data_path, not args.no_progress,
                               args.ray_address)
        except RuntimeError as exc:       # a scene failed for good (its worker died past the retries, or it raised)
            print(f"ctm-mcp-train: error: data generation failed: {exc}", file=sys.stderr)
            return 1
        print(json.dumps(summary, indent=2))
        data_paths = [data_path]
    data = GateDataset.load_many(data_paths, config)
    train_idx, val_idx, test_idx = split_train_val_test(data.scene_id, args.val_fraction, args.test_fraction,
                                                        args.split_seed)

    def scenes(idx: np.ndarray) -> list[int]:
        return sorted(int(s) for s in np.unique(data.scene_id[idx]))

    settings = TrainSettings(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                             class_weighting=args.class_weighting, threads=args.threads,
                             affect_weight=args.affect_weight, patience=args.patience,
                             progress=not args.no_progress)
    metadata = {"data_files": [str(p) for p in data_paths],
                "data_file_sha256": [file_sha256(p) for p in data_paths],
                "train_scene_ids": scenes(train_idx),  # what ctm-mcp-calibrate --fresh-data must not hold
                "val_scene_ids": scenes(val_idx), "val_fraction": args.val_fraction,
                "split_seed": args.split_seed, "test_fraction": args.test_fraction}
    if len(test_idx):
        metadata["heldout_scene_ids"] = scenes(test_idx)
    print(f"scenes: {len(scenes(train_idx))} train ({len(train_idx)} calls), {len(scenes(val_idx))} validation "
          f"({len(val_idx)}), {len(scenes(test_idx))} internal test ({len(test_idx)})", file=sys.stderr)
    write_now = not (args.calibrate and len(val_idx))
    model, report = train(data, config, settings, train_index=train_idx, val_index=val_idx,
                          out_path=args.out if write_now else None, metadata=metadata)
    torch.set_num_threads(args.threads)
    if not write_now:
        metadata["calibration"] = calibrate_on(
            model, data, val_idx, None if args.keep_gamma else args.max_success_refused,
            halting_auroc_loss=None if args.keep_epsilon0 else args.halting_auroc_loss)
        write_trained(model, report, settings, data, args.out, metadata)
        print(f"calibration on the validation scenes: {json.dumps(metadata['calibration'])}", file=sys.stderr)
    print(json.dumps(report.model_dump(mode="json"), indent=2))
    out_dir = args.report_dir or args.out.parent
    if len(val_idx):
        result = evaluate(CTMGate(model), data, val_idx, mode="session", out_dir=out_dir,
                          name=args.out.stem + "_val", weights_sha256=report.sha256)
        print("validation scenes (they chose the epoch, so this is optimistic):")
        print(result.summary())
    if len(test_idx):
        result = evaluate(CTMGate(model), data, test_idx, out_dir=out_dir, name=args.out.stem + "_heldout",
                          weights_sha256=report.sha256)
        print("internal test scenes:")
        print(result.summary())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
