"""``ctm-mcp-gate-table``: the learned gate against its baselines and its own ablations, on the held-out test set.

Every row is evaluated on the same held-out calls (all of them feasible: they passed the robot layer's checks, which
refuse the rest exactly before the gate), by default in the server's **session mode**: the calls of a scene in
order, one committed decision after another, the thought state carried from call to call and reset between scenes
(``evaluate.gate_verdicts``). Rows:

(a) the symbolic checks alone: every held-out call passed them, so they predict success for all (P(success) = 1:
    AUROC 0.5, accuracy = the success rate, every non-success let through);
(b) a call-only MLP (``baselines.CallMLP``) trained on the CTM's training split and early-stopped on its validation
    split (the ``val_scene_ids`` the weights file records); stateless, so session mode changes nothing for it;
(c) the CTM with its camera blinded at test time (RGB-D all zeros: black, depth 0); with
    ``--retrain-ablations camera`` also a CTM retrained (same settings and split) with the camera zeroed;
(d) the CTM with proprioception and touch held at their training mean at test time: the raw inputs are set to the
    mean of the model's own input normaliser (fitted on its training split), so the normalised inputs the network
    sees are exactly 0 (zeroing the raw inputs instead would feed it −μ/σ, an input far outside anything it saw);
    with ``--retrain-ablations touch``, also a CTM retrained with them held at the mean;
(e) the full CTM forced to read its verdict after exactly 1 slab and after exactly 3 slabs (never halting: the
    gated carry then uses that slab's state), with its own adaptive halting at the paper's ε0 (only when the weights
    carry another, chosen on validation: ``calibrate.choose_epsilon0``), with its own adaptive halting but its output
    temperature at 1 (only when the weights carry a fitted one, ``calibrate.py``: the same decisions, the
    uncalibrated probabilities), and with its own adaptive halting (ε = min(ε0(1 + α‖e‖), ε_cap)): the server's
    gate, the reference of every Δ.

Columns: AUROC of P(success) against real success; ECE of P(success) (10 equal bins); accuracy of the predicted
class (argmax of the 4 logits); at the policy gate's γ (``policy.policy_gate``: execute iff success is predicted
with certainty ≥ γ; for the MLP the same rule on its softmax's normalised-entropy certainty) the fraction of the
non-successes executed and of the successes refused; mean slabs; n calls, n scenes. 95 % intervals are percentile
intervals of a bootstrap over **scenes** (scene ids drawn with replacement, 1000 resamples, each drawn scene
bringing all its calls); one draw is shared by every row, so ΔAUROC vs the full CTM is a paired interval.

For the full CTM it also reports ε (at the verdict's slab, and at slab 1 where halting is first decided) overall and
for calls that succeed vs not, ‖e‖, the distribution of slabs used and of the halting slab with the accuracy at each,
and the gate at γ: the fraction of non-successes and of successes it refuses.

The test file is never a training file (refused by SHA-256); the CTM was trained without it (``ctm-mcp-train``).

``--write-sample PATH --n 240`` instead writes a fixed, seeded, scene-grouped sample of the test file (whole scenes
in file order, the last one cut to make n calls) for ``tests/ctm/test_gate_uses_sensors.py``, and next to it
``PATH.json`` with the AUROC drops the given weights show on it from blinding the camera and from holding
proprioception and touch at their mean, and the floors the test asserts (half of each drop, rounded down to 0.001).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..affect import CertaintyModulator
from ..config import CTMConfig
from ..exceptions import DatasetError, WeightsError
from ..model import ContinuousThoughtMachine
from ..runtime import CTMGate
from ..weights import load_weights, weights_metadata
from .baselines import MLPSettings, train_call_mlp
from .dataset import GateDataset, write_dataset
from .evaluate import gate_verdicts
from .gate_table import (
    FULL,
    SUCCESS,
    GateTable,
    Predictions,
    copy_stateless_rows,
    full_model_analysis,
    markdown,
    predictions_from_probs,
    predictions_from_verdicts,
    symbolic_predictions,
    table_rows,
)
from .metrics import auroc
from .train import TrainSettings, file_sha256, split_train_val_test, train



# --- ablated inputs and gates -------------------------------------------------------------------------------------

def blind_camera(data: GateDataset) -> GateDataset:
    """The same calls with the head camera's RGB-D all zeros."""
    return dataclasses.replace(data, rgbd=np.zeros_like(data.rgbd))


def proprio_touch_at_mean(data: GateDataset, model: ContinuousThoughtMachine) -> GateDataset:
    """The same calls with proprioception and touch set to the mean of the model's input normaliser (its training
    split's mean), so the normalised proprio ⊕ touch the network sees is 0."""
    mean = model.perception.proprio.norm.mean.detach().cpu().numpy().astype(np.float32)
    p = data.proprio.shape[1]
    return dataclasses.replace(data, proprio=np.broadcast_to(mean[:p], data.proprio.shape).copy(),
                               tactile=np.broadcast_to(mean[p:], data.tactile.shape).copy())


def proprio_touch_at_data_mean(data: GateDataset, reference: GateDataset) -> GateDataset:
    """Proprioception and touch set to ``reference``'s mean (the retrained ablation's inputs, train and test)."""
    return dataclasses.replace(
        data, proprio=np.broadcast_to(reference.proprio.mean(0), data.proprio.shape).astype(np.float32),
        tactile=np.broadcast_to(reference.tactile.mean(0), data.tactile.shape).astype(np.float32))


class _NeverHalt(CertaintyModulator):
    """ε = ∞: no branch ever crosses it, so the decision thinks to the slab limit."""

    def __init__(self, config: CTMConfig) -> None:
        super().__init__(config)
        self.epsilon0, self.alpha, self.cap = math.inf, 0.0, math.inf


def fixed_slab_gate(model: ContinuousThoughtMachine, slabs: int) -> CTMGate:
    """A gate on the same weights that reads its verdict after exactly ``slabs`` slabs (max_slabs = slabs and no
    halting; the committed carry is that slab's consensus state). Nothing of the runtime changes but ε."""
    config = model.config.with_overrides({"max_slabs": slabs})
    copy = ContinuousThoughtMachine(config)
    copy.load_state_dict(model.state_dict())
    gate = CTMGate(copy)
    gate.modulator = _NeverHalt(config)      # the gate rebuilds its inference plan for the new modulator
    return gate


def scene_order(scene_id: np.ndarray) -> np.ndarray:
    """Indices with each scene's calls together, in file order (the identity when the file is already grouped)."""
    first = {}
    for i, s in enumerate(scene_id.tolist()):
        first.setdefault(s, i)
    return np.array(sorted(range(len(scene_id)), key=lambda i: (first[int(scene_id[i])], i)), dtype=np.int64)


def _verdict_predictions(gate: CTMGate, data: GateDataset, index: np.ndarray, mode: str) -> Predictions:
    return predictions_from_verdicts(gate_verdicts(gate, data, index, mode), gate.config.gamma)


def _training_split(train_data: GateDataset, meta: dict[str, Any], val_fraction: float, split_seed: int,
                    notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """The CTM's own training/validation split: the validation scene ids its weights file records, else the same
    split drawn again from ``val_fraction`` and ``split_seed``. Internal test scenes (``heldout_scene_ids``) of a
    weights file trained with --test-fraction are left out of both."""
    internal_test = np.isin(train_data.scene_id, meta.get("heldout_scene_ids") or [])
    if "val_scene_ids" in meta:
        is_val = np.isin(train_data.scene_id, meta["val_scene_ids"]) & ~internal_test
        return np.flatnonzero(~is_val & ~internal_test), np.flatnonzero(is_val)
    notes.append(f"the weights file records no validation scenes; the MLP's validation split was drawn with "
                 f"--val-fraction {val_fraction} --split-seed {split_seed}")
    train_idx, val_idx, _ = split_train_val_test(train_data.scene_id, val_fraction, 0.0, split_seed)
    return train_idx, val_idx


def build_table(weights: Path, train_paths: list[Path], test_path: Path, *, mode: str = "session",
                n_bootstrap: int = 1000, seed: int = 0, retrain: Sequence[str] = (), val_fraction: float = 0.15,
                split_seed: int = 0, threads: int = 1, mlp_settings: MLPSettings | None = None,
                progress: bool = True, rows_from: Path | None = None) -> GateTable:
    """Every row of the table (see the module docstring). ``rows_from``: an earlier table of the same test file
    whose call-only MLP row is copied when this run trains none (:func:`~.gate_table.copy_stateless_rows`)."""
    t0 = time.perf_counter()
    torch.set_num_threads(threads)
    say = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    test_sha = file_sha256(test_path)
    train_sha = [file_sha256(p) for p in train_paths]
    if test_sha in train_sha:
        raise ValueError(f"the test file {test_path} is one of the training files: the table never evaluates on "
                         "training data")
    meta = weights_metadata(weights)
    if test_sha in (meta.get("data_file_sha256") or []) or test_sha == meta.get("dataset_sha256"):
        raise ValueError(f"the weights {weights} were trained on the test file {test_path}")
    notes: list[str] = []
    recorded = meta.get("data_file_sha256")
    if recorded and train_sha and recorded != train_sha:
        notes.append("the --train files differ from those the weights file records; the MLP and any retrained "
                     "ablation are trained on the --train files")
    model = load_weights(weights)
    config = model.config
    gamma = config.gamma
    test = GateDataset.load(test_path, config)
    index = scene_order(test.scene_id)
    y, scenes = test.label[index], test.scene_id[index]
    gate = CTMGate(model)

    preds: dict[str, tuple[str, Predictions]] = {}
    preds["symbolic"] = ("(a) symbolic checks alone (predict success)", symbolic_predictions(len(index)))

    mlp_report = None
    if train_paths:
        say("training the call-only MLP …")
        train_data = GateDataset.load_many(train_paths, config)
        tr, va = _training_split(train_data, meta, val_fraction, split_seed, notes)
        mlp, mlp_report = train_call_mlp(train_data.call, train_data.label, tr, va,
                                         (mlp_settings or MLPSettings()).model_copy(update={"threads": threads}))
        preds["call_mlp"] = ("(b) call-only MLP", predictions_from_probs(mlp.predict_proba(test.call[index]), gamma))
    else:
        if retrain:
            raise ValueError("--retrain-ablations needs the training files (--train)")
        notes.append("no training files: the call-only MLP (b) was not trained, and the table has no row for it")

    say("CTM, camera blinded …")
    preds["no_camera"] = ("(c) CTM, camera blinded (RGB-D zeros)",
                          _verdict_predictions(gate, blind_camera(test), index, mode))
    retrained: dict[str, Any] = {}
    if "camera" in retrain:
        say("retraining the CTM without the camera …")
        m, report = train(blind_camera(train_data), config, _settings(meta, threads), train_index=tr, val_index=va)
        retrained["camera"] = report.model_dump(mode="json")
        preds["no_camera_retrained"] = ("(c') CTM retrained without the camera",
                                        _verdict_predictions(CTMGate(m), blind_camera(test), index, mode))
    say("CTM, proprioception and touch at the training mean …")
    preds["no_touch"] = ("(d) CTM, proprio + touch at training mean",
                         _verdict_predictions(gate, proprio_touch_at_mean(test, model), index, mode))
    if "touch" in retrain:
        say("retraining the CTM without proprioception and touch …")
        reference = train_data.subset(tr)
        m, report = train(proprio_touch_at_data_mean(train_data, reference), config, _settings(meta, threads),
                          train_index=tr, val_index=va)
        retrained["touch"] = report.model_dump(mode="json")
        preds["no_touch_retrained"] = ("(d') CTM retrained without proprio + touch", _verdict_predictions(
            CTMGate(m), proprio_touch_at_data_mean(test, reference), index, mode))
    say("CTM, fixed slab counts …")
    preds["slabs_1"] = ("(e) CTM, forced 1 slab", _verdict_predictions(fixed_slab_gate(model, 1), test, index, mode))
    preds["slabs_3"] = ("(e) CTM, forced 3 slabs",
                        _verdict_predictions(fixed_slab_gate(model, config.max_slabs), test, index, mode))
    paper_epsilon0 = CTMConfig.model_fields["epsilon0"].default
    if config.epsilon0 != paper_epsilon0:       # ctm-mcp-train chose ε0 on validation (calibrate.choose_epsilon0)
        say(f"CTM, adaptive halting at ε0 = {paper_epsilon0} …")
        preds["epsilon0_paper"] = (
            f"(e) CTM, adaptive halting at the paper's ε0 = {paper_epsilon0} (chosen: {config.epsilon0:.2f})",
            _verdict_predictions(CTMGate(model, config.with_overrides({"epsilon0": paper_epsilon0})), test, index,
                                 mode))
    temperature, n_knots = float(model.output_temperature), int(model.success_knots.shape[1])
    if temperature != 1.0 or n_knots > 2:       # what the calibration fitted on validation (calibrate.py) did
        say("CTM, uncalibrated (T = 1, no map of P(success)) …")
        raw = copy.deepcopy(model)
        raw.set_calibration()
        preds["uncalibrated"] = (f"(e) CTM, adaptive halting, uncalibrated (shipped: T = {temperature:.2f}"
                                 + (f", a map of P(success) through {n_knots} knots" if n_knots > 2 else "") + ")",
                                 _verdict_predictions(CTMGate(raw), test, index, mode))
        if n_knots > 2:
            say("CTM, temperature only …")
            t_only = copy.deepcopy(model)
            t_only.set_calibration(temperature)
            preds["temperature_only"] = (f"(e) CTM, adaptive halting, T = {temperature:.2f} alone (no map of "
                                         "P(success))", _verdict_predictions(CTMGate(t_only), test, index, mode))
    say("CTM, adaptive halting …")
    preds[FULL] = ("(e) CTM, adaptive halting (the server's gate)", _verdict_predictions(gate, test, index, mode))

    say("bootstrap over scenes …")
    rows = table_rows(preds, y, scenes, n_bootstrap, seed)
    if rows_from is not None:
        rows, mlp_report = copy_stateless_rows(rows_from, rows, test_sha, n_bootstrap, mlp_report, notes)
    if mode == "session":
        notes.append("session mode: each scene's calls in order with the thought state carried; the MLP and the "
                     "symbolic checks are stateless")
    notes.append("(d) sets the raw proprio and touch inputs to the model's normaliser mean (its training split's "
                 "mean), so the normalised inputs are exactly 0")
    return GateTable(rows=rows, full_model=full_model_analysis(preds[FULL][1], y, gamma), mode=mode,
                     n_bootstrap=n_bootstrap, test_file=str(test_path), test_sha256=test_sha,
                     test_class_counts=test.subset(index).class_counts(), train_files=[str(p) for p in train_paths],
                     weights=str(weights), weights_sha256=meta["sha256"], mlp=mlp_report, retrained=retrained,
                     seconds=time.perf_counter() - t0, notes=notes)


def _settings(meta: dict[str, Any], threads: int) -> TrainSettings:
    """The full CTM's own training settings (from its weights file), quiet, on ``threads``."""
    recorded = {k: v for k, v in (meta.get("train_settings") or {}).items() if k in TrainSettings.model_fields}
    return TrainSettings(**{**recorded, "threads": threads, "progress": False})


# --- the sample the sensor test reads ----------------------------------------------------------------------------

def scene_grouped_sample(scene_id: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """A fixed, seeded sample of about ``n`` calls made of whole scenes: scenes in a seeded random order are taken
    until n calls are reached (the last one cut after its first calls), then returned in file order."""
    order = scene_order(scene_id)
    ids = np.unique(scene_id)
    chosen: list[int] = []
    total = 0
    for s in np.random.default_rng(seed).permutation(ids):
        if total >= n:
            break
        chosen.append(int(s))
        total += int((scene_id == s).sum())
    keep = order[np.isin(scene_id[order], chosen)]
    if len(keep) > n:                  # cut the scene drawn last, keeping its first calls in order
        last = chosen[-1]
        rows_last = keep[scene_id[keep] == last]
        drop = set(rows_last[len(rows_last) - (len(keep) - n):].tolist())
        keep = np.array([i for i in keep if int(i) not in drop], dtype=np.int64)
    return keep


def sensor_auroc_drops(model: ContinuousThoughtMachine, data: GateDataset, mode: str = "session"
                       ) -> dict[str, float]:
    """AUROC of P(success) of the model on ``data`` (all of it, scene-grouped), with the camera blinded and with
    proprio + touch at the training mean, and the two drops (full − ablated)."""
    index = scene_order(data.scene_id)
    success = data.label[index] == SUCCESS
    gate = CTMGate(model)

    def score(d: GateDataset) -> float:
        verdicts = gate_verdicts(gate, d, index, mode)
        return auroc(np.array([v.probabilities["success"] for v in verdicts]), success)

    full, camera, touch = score(data), score(blind_camera(data)), score(proprio_touch_at_mean(data, model))
    return {"auroc_full": full, "auroc_camera_blinded": camera, "auroc_proprio_touch_at_mean": touch,
            "drop_camera": full - camera, "drop_proprio_touch": full - touch}


def floor_of(drop: float) -> float:
    """Half the drop, rounded down to 0.001."""
    return math.floor(drop / 2 * 1000) / 1000


def write_sample(test_path: Path, out_path: Path, n: int = 240, seed: int = 0, weights: Path | None = None,
                 threads: int = 1) -> dict[str, Any]:
    """Write the sample (compressed .npz) and ``out_path.with_suffix('.json')`` with the drops and floors the given
    weights show on it (floors null when no weights fit the sample)."""
    from .robot_inputs import robot_gate_config

    torch.set_num_threads(threads)
    model = load_weights(weights) if weights is not None else None
    config = model.config if model is not None else robot_gate_config()
    test = GateDataset.load(test_path, config)
    index = scene_grouped_sample(test.scene_id, n, seed)
    sample = test.subset(index)
    sample.check(config)   # (write_dataset's own check cannot be used with extra arrays: dataset.py)
    write_dataset(out_path, rgbd=sample.rgbd, proprio=sample.proprio, tactile=sample.tactile, call=sample.call,
                  label=sample.label, scene_id=sample.scene_id, audio=sample.audio, extra=sample.extras)
    record: dict[str, Any] = {
        "sample": out_path.name, "source": str(test_path), "source_sha256": file_sha256(test_path),
        "sample_seed": seed, "n": len(sample), "scenes": sorted(int(s) for s in np.unique(sample.scene_id)),
        "class_counts": sample.class_counts(), "mode": "session", "weights": None, "weights_sha256": None,
        "floors": None,
    }
    if model is not None:
        drops = sensor_auroc_drops(model, sample)
        floors = {"camera": floor_of(drops["drop_camera"]), "proprio_touch": floor_of(drops["drop_proprio_touch"])}
        record.update(weights=str(weights), weights_sha256=weights_metadata(weights)["sha256"], measured=drops,
                      floors=floors)
    out_path.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    return record


# --- command line -------------------------------------------------------------------------------------------------

def main(argv: Sequence[str] | None = None) -> int:
    """``ctm-mcp-gate-table``."""
    p = argparse.ArgumentParser(
        prog="ctm-mcp-gate-table",
        description="The CTM gate against the symbolic checks, a call-only MLP and its own ablations (camera "
                    "blinded, proprio + touch at the mean, fixed slab counts) on the held-out test file, in session "
                    "mode, with 95 % intervals from a bootstrap over scenes. Or, with --write-sample, the fixed "
                    "sample and floors of tests/ctm/test_gate_uses_sensors.py.")
    p.add_argument("--weights", type=Path,
                   help="the full CTM's weights file (default: the shipped ctm/weights/gate.pt)")
    p.add_argument("--train", type=Path, nargs="+", default=[],
                   help="the training files (the CTM's, for the MLP and retraining); without them the table has no "
                        "call-only MLP row (b)")
    p.add_argument("--test", type=Path, required=True, help="the held-out test file")
    p.add_argument("--out-dir", type=Path, default=Path("."))
    p.add_argument("--name", default="gate_table", help="writes NAME.json and NAME.md in --out-dir")
    p.add_argument("--rows-from", type=Path, metavar="TABLE.json",
                   help="without --train: copy the call-only MLP row from this earlier table of the same test file "
                        "(allowed only when this gate ranks the test calls as that table's did, e.g. the same "
                        "network recalibrated)")
    p.add_argument("--mode", choices=["session", "fresh"], default="session")
    p.add_argument("--n-bootstrap", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0, help="seed of the scene bootstrap")
    p.add_argument("--retrain-ablations", nargs="*", choices=["camera", "touch"], default=[],
                   help="also retrain the CTM (its own settings and split) without these inputs: 'camera' (RGB-D "
                        "zeros), 'touch' (proprio + touch at the training mean); each costs a full training")
    p.add_argument("--val-fraction", type=float, default=0.15,
                   help="only for a weights file that records no validation scenes: the MLP's validation split")
    p.add_argument("--split-seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--write-sample", type=Path, metavar="PATH",
                   help="write a fixed scene-grouped sample of --test to PATH (.npz) and its floors to PATH.json, "
                        "then stop")
    p.add_argument("--n", type=int, default=240, help="calls in the sample")
    p.add_argument("--sample-seed", type=int, default=0)
    p.add_argument("--no-floors", action="store_true",
                   help="with --write-sample: record no floors (the sensor test then skips until they are recorded)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from ..weights import read_weights_file

    weights = args.weights or Path(__file__).resolve().parent.parent / "weights" / "gate.pt"
    if args.write_sample is not None:
        use: Path | None = None
        if not args.no_floors:
            try:
                read_weights_file(weights)
                use = weights
            except WeightsError as exc:      # a sample without floors is still useful
                print(f"ctm-mcp-gate-table: no usable weights ({exc}); writing the sample without floors",
                      file=sys.stderr)
        record = write_sample(args.test, args.write_sample, args.n, args.sample_seed, use, args.threads)
        print(json.dumps(record, indent=2))
        floors = record.get("floors") or {}
        if floors and min(floors.values()) <= 0:
            print("ctm-mcp-gate-table: warning: a floor is ≤ 0: on this sample that input does not raise the AUROC "
                  "by 0.002 or more, and the sensor test will fail", file=sys.stderr)
        return 0
    try:
        table = build_table(weights, args.train, args.test, mode=args.mode, n_bootstrap=args.n_bootstrap,
                            seed=args.seed, retrain=args.retrain_ablations, val_fraction=args.val_fraction,
                            split_seed=args.split_seed, threads=args.threads, progress=not args.no_progress,
                            rows_from=args.rows_from)
    except (ValueError, DatasetError, WeightsError) as exc:
        print(f"ctm-mcp-gate-table: error: {exc}", file=sys.stderr)
        return 2
    args.out_dir.mkdir(parents=True, exist_ok=True)
    md = markdown(table)
    (args.out_dir / f"{args.name}.json").write_text(table.model_dump_json(indent=2))
    (args.out_dir / f"{args.name}.md").write_text(md)
    print(md)
    print(json.dumps({"json": str(args.out_dir / f"{args.name}.json"), "md": str(args.out_dir / f"{args.name}.md"),
                      "seconds": round(table.seconds, 1)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
