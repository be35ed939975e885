"""Training, the dataset file, and evaluation, on a synthetic set whose labels depend on the call vector.

This is a unit test of the training code (it must lower the loss and beat chance on held-out scenes), not a result.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ctm_mcp.ctm import CTMGate, DatasetError, load_weights, weights_metadata
from ctm_mcp.ctm.training import (
    GateDataset,
    TrainSettings,
    ctm_loss,
    evaluate,
    split_by_scene,
    train,
    write_dataset,
)
from ctm_mcp.ctm.training.train import balanced_class_weights, carried_starts
from ctm_mcp.ctm.training.train_cli import main as train_main


def test_ctm_loss_by_hand() -> None:
    logits = torch.tensor([[[[2.0, 0.0], [0.0, 0.0], [0.0, 3.0]]]])      # (B=1, K=1, T=3, C=2)
    certainty = torch.tensor([[[0.5, 0.0, 0.9]]])                       # most certain: tick 3 (wrong)
    y = torch.tensor([0])
    ce = -torch.log_softmax(logits[0, 0], -1)[:, 0]                    # per tick
    hand = 0.5 * (ce.min() + ce[2])                                     # lowest CE (tick 1) and most certain tick
    assert torch.isclose(ctm_loss(logits, certainty, y), hand)
    # class weights: a weighted mean over examples
    logits2 = torch.cat([logits, logits.flip(-1)])                      # second example: class 1 right at tick 1
    y2 = torch.tensor([0, 1])
    per = torch.stack([ctm_loss(logits2[i : i + 1], certainty, y2[i : i + 1]) for i in range(2)])
    w = torch.tensor([3.0, 1.0])
    assert torch.isclose(ctm_loss(logits2, certainty.expand(2, -1, -1), y2, w), (3 * per[0] + per[1]) / 4)
    assert balanced_class_weights(np.array([0, 0, 0, 1]), 4).tolist() == pytest.approx([2 / 3, 2.0, 0.0, 0.0])


def test_carried_starts_mix_the_start_state(config) -> None:
    from ctm_mcp.ctm import ContinuousThoughtMachine

    model = ContinuousThoughtMachine(config)
    f = torch.randn(6, config.fused_dim)
    torch.manual_seed(0)
    state = carried_starts(model, f, probability=1.0, max_calls=3)
    assert state.z.shape == (6, config.n_neurons) and state.history.shape == (6, config.n_neurons, config.memory)
    assert not torch.allclose(state.z, model.start_state(6).z)
    state.z.sum().backward()
    assert model.starts.z_start.grad is not None      # the learned start state still gets its gradient
    none = carried_starts(model, f, probability=0.0, max_calls=3)
    assert torch.allclose(none.z, model.start_state(6).z)


def test_training_lowers_the_loss_and_beats_chance(config, make_dataset, tmp_path) -> None:
    data = make_dataset(config, 768, seed=0)
    train_idx, test_idx = split_by_scene(data.scene_id, 0.25, seed=0)
    assert not set(data.scene_id[train_idx]) & set(data.scene_id[test_idx])
    settings = TrainSettings(epochs=6, batch_size=32, lr=3e-3, progress=False)
    model, report = train(data, config, settings, train_index=train_idx, val_index=test_idx,
                          out_path=tmp_path / "w.pt")
    assert report.epoch_loss[-1] < 0.7 * report.epoch_loss[0]
    assert report.val_loss[-1] < report.val_loss[0]
    result = evaluate(CTMGate(model), data, test_idx, out_dir=tmp_path, name="heldout", n_bootstrap=50)
    # chance: the always-success predictor (balanced accuracy 1/4)
    assert result.balanced_accuracy > 0.5 and result.accuracy > result.always_success_accuracy
    assert result.auroc_p_success > 0.75
    assert result.max_ticks == config.total_ticks and 0 < result.mean_ticks <= config.total_ticks
    assert (tmp_path / "heldout_reliability.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "heldout.json").read_text())
    assert saved["n"] == len(test_idx) and len(saved["confusion"]) == 4
    session = evaluate(CTMGate.from_weights(tmp_path / "w.pt"), data, test_idx, mode="session", n_bootstrap=20)
    assert session.n == len(test_idx) and session.balanced_accuracy > 0.4


def test_training_is_deterministic(config, make_dataset) -> None:
    data = make_dataset(config, 64)
    s = TrainSettings(epochs=1, batch_size=16, progress=False)
    _, a = train(data, config, s)
    _, b = train(data, config, s)
    assert a.epoch_loss == b.epoch_loss


def test_dataset_file_round_trip_and_errors(config, make_dataset, tmp_path) -> None:
    data = make_dataset(config, 20)
    path = write_dataset(tmp_path / "d.npz", rgbd=data.rgbd, proprio=data.proprio, tactile=data.tactile,
                         call=data.call, label=data.label, scene_id=data.scene_id, config=config)
    back = GateDataset.load(path, config)
    assert len(back) == 20 and back.audio is None and back.sha256
    assert np.array_equal(back.rgbd, data.rgbd) and np.array_equal(back.label, data.label)
    x = back.inputs(np.arange(4))
    assert x.rgbd.dtype == torch.float32 and float(x.rgbd.max()) <= 1.0 and x.audio is None
    np.savez(tmp_path / "bad.npz", rgbd=data.rgbd, proprio=data.proprio)
    with pytest.raises(DatasetError, match="lacks"):
        GateDataset.load(tmp_path / "bad.npz", config)
    with pytest.raises(DatasetError, match="labels"):
        write_dataset(tmp_path / "x.npz", rgbd=data.rgbd, proprio=data.proprio, tactile=data.tactile,
                      call=data.call, label=data.label + 4, scene_id=data.scene_id, config=config)
    with pytest.raises(DatasetError, match="proprio"):
        write_dataset(tmp_path / "x.npz", rgbd=data.rgbd, proprio=data.proprio[:, :3], tactile=data.tactile,
                      call=data.call, label=data.label, scene_id=data.scene_id, config=config)


def test_train_cli(config, make_dataset, tmp_path, capsys) -> None:
    data = make_dataset(config, 48)
    write_dataset(tmp_path / "d.npz", rgbd=data.rgbd, proprio=data.proprio, tactile=data.tactile, call=data.call,
                  label=data.label, scene_id=data.scene_id)
    (tmp_path / "c.json").write_text(config.model_dump_json())
    rc = train_main(["--data", str(tmp_path / "d.npz"), "--out", str(tmp_path / "w.pt"), "--config",
                     str(tmp_path / "c.json"), "--epochs", "1", "--no-progress", "--set", "gamma=0.5"])
    # by default a validation split (session-mode report on it), no internal test split
    assert rc == 0 and (tmp_path / "w.pt").is_file() and (tmp_path / "w_val.json").is_file()
    assert not (tmp_path / "w_heldout.json").exists()
    assert "balanced accuracy" in capsys.readouterr().out
    meta = weights_metadata(tmp_path / "w.pt")       # the output temperature, fitted on the validation scenes
    calibration = meta["calibration"]
    assert calibration["temperature"] == pytest.approx(float(load_weights(tmp_path / "w.pt").output_temperature))
    assert calibration["val_nll_after"] <= calibration["val_nll_before"] + 1e-9
    assert calibration["val_calls"] == int(np.isin(data.scene_id, meta["val_scene_ids"]).sum()) > 0
    # γ chosen on the same validation scenes, saved in the weights' config (the server's default γ)
    assert calibration["gamma_before"] == 0.5 and calibration["gamma_max_success_refused"] == 0.04
    assert load_weights(tmp_path / "w.pt").config.gamma == calibration["gamma"]
    if calibration["gamma_met"]:
        assert calibration["val_success_refused"] <= 0.04
    rc = train_main(["--data", str(tmp_path / "d.npz"), "--out", str(tmp_path / "w2.pt"), "--config",
                     str(tmp_path / "c.json"), "--epochs", "1", "--no-progress", "--test-fraction", "0.2",
                     "--set", "gamma=0.5", "--keep-gamma"])
    assert rc == 0 and (tmp_path / "w2_heldout.json").is_file()
    kept = weights_metadata(tmp_path / "w2.pt")["calibration"]
    assert load_weights(tmp_path / "w2.pt").config.gamma == 0.5 == kept["gamma"] and "gamma_before" not in kept


def test_the_best_validation_epoch_is_kept(config, make_dataset) -> None:
    from ctm_mcp.ctm.training.train import _validate

    data = make_dataset(config, 192)
    train_idx, val_idx = split_by_scene(data.scene_id, 0.25, seed=0)
    settings = TrainSettings(epochs=6, batch_size=32, lr=2e-2, patience=2, progress=False, threads=1)
    model, report = train(data, config, settings, train_index=train_idx, val_index=val_idx)
    best = report.best_epoch
    assert best is not None and report.val_loss[best - 1] == min(report.val_loss)
    assert report.val_examples == len(val_idx)
    if report.stopped_early:
        assert len(report.val_loss) - best == settings.patience
    else:
        assert len(report.val_loss) == settings.epochs
    again = _validate(model, data, val_idx, 256, None, settings.affect_weight)
    assert again["loss"] == pytest.approx(report.val_loss[best - 1], rel=1e-5)
    with pytest.raises(ValueError, match="overlap"):
        train(data, config, settings, train_index=train_idx, val_index=train_idx[:5])
