"""Temperature scaling of the reported probabilities: the fit, what it changes in a verdict and what it leaves."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctm_mcp.ctm import ContinuousThoughtMachine, CTMGate, load_weights, save_weights
from ctm_mcp.ctm.training.calibrate import choose_epsilon0, choose_gamma, fit_temperature, temperature_nll
from ctm_mcp.ctm.weights import FORMAT, weights_digest


def test_the_fit_recovers_the_temperature_the_labels_were_drawn_at() -> None:
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 3.0, (20_000, 4))
    true_t = 2.5                                    # the logits are 2.5 times too sure
    p_true = np.exp(logits / true_t)
    p_true /= p_true.sum(1, keepdims=True)
    labels = np.array([rng.choice(4, p=p) for p in p_true])
    probs = np.exp(logits - logits.max(1, keepdims=True))
    probs /= probs.sum(1, keepdims=True)
    t = fit_temperature(probs, labels)
    assert t == pytest.approx(true_t, rel=0.05)
    log_p = np.log(probs)
    assert temperature_nll(log_p, labels, t) < temperature_nll(log_p, labels, 1.0)
    assert fit_temperature(probs[:0], labels[:0]) == 1.0


def test_the_temperature_changes_the_probabilities_and_nothing_the_gate_decides_on(config, inputs) -> None:
    model = ContinuousThoughtMachine(config)
    with torch.no_grad():
        model.head.W_c.weight.normal_(generator=torch.Generator().manual_seed(0))  # not the global RNG: order-free
    before = CTMGate(model).decide(inputs, deadline_s=10.0)
    with torch.no_grad():
        model.output_temperature.fill_(3.0)
    after = CTMGate(model).decide(inputs, deadline_s=10.0)
    assert after.predicted == before.predicted and after.certainty == before.certainty
    assert after.slabs == before.slabs and after.epsilon == before.epsilon
    p0, p1 = np.array(list(before.probabilities.values())), np.array(list(after.probabilities.values()))
    assert p1.max() < p0.max()                                     # flatter: T > 1 takes the logits less at their word
    expected = torch.softmax(torch.log(torch.as_tensor(p0)) / 3.0, dim=0).numpy()
    np.testing.assert_allclose(p1, expected, rtol=1e-4, atol=1e-6)


def test_the_temperature_is_saved_and_a_file_from_before_it_loads_at_one(config, tmp_path) -> None:
    model = ContinuousThoughtMachine(config)
    with torch.no_grad():
        model.output_temperature.fill_(1.7)
    save_weights(model, tmp_path / "w.pt")
    assert float(load_weights(tmp_path / "w.pt", config).output_temperature) == pytest.approx(1.7)
    # a file written before the buffer existed: same format, no output_temperature in its state_dict
    old = {k: v for k, v in ContinuousThoughtMachine(config).state_dict().items() if k != "output_temperature"}
    torch.save({"format": FORMAT, "config": config.model_dump(mode="json"), "sha256": weights_digest(old),
                "state_dict": old, "metadata": {}}, tmp_path / "old.pt")
    assert float(load_weights(tmp_path / "old.pt", config).output_temperature) == 1.0


def test_epsilon0_is_the_lowest_that_keeps_the_ranking_and_is_saved(config, make_dataset, tmp_path) -> None:
    """ε0 goes as low as the validation AUROC allows: all the way with any loss allowed, nowhere with none; a lower
    ε0 halts sooner; the choice is the file's from then on."""
    from ctm_mcp.ctm.training import TrainSettings, train

    data = make_dataset(config, 96)
    model, _ = train(data, config, TrainSettings(epochs=2, batch_size=32, lr=3e-3, progress=False, threads=1),
                     train_index=np.arange(64))
    val = np.arange(64, 96)
    kept = choose_epsilon0(model, data, val, max_auroc_loss=-1.0)       # nothing may rank worse than itself - 1
    assert kept["epsilon0"] == kept["epsilon0_before"] == model.config.epsilon0 == 0.75
    low = choose_epsilon0(model, data, val, max_auroc_loss=1.0)
    tried = {t["epsilon0"]: t for t in low["epsilon0_tried"]}
    assert low["epsilon0"] == model.config.epsilon0 == model.trained_config.epsilon0 == 0.45
    assert sorted(tried) == [0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75]
    assert tried[0.45]["mean_slabs"] <= tried[0.75]["mean_slabs"]
    save_weights(model, tmp_path / "w.pt")
    assert CTMGate.from_weights(tmp_path / "w.pt").config.epsilon0 == 0.45


def test_gamma_is_the_largest_that_refuses_at_most_the_allowed_share_of_successes() -> None:
    rng = np.random.default_rng(1)
    n = 1_000
    success = rng.random(n) < 0.7
    predicted = np.where(success, rng.random(n) < 0.99, rng.random(n) < 0.4)
    certainty = np.clip(np.where(success, rng.normal(0.7, 0.15, n), rng.normal(0.45, 0.15, n)), 0.0, 1.0)

    def refused(g: float) -> tuple[float, float]:
        executed = predicted & (certainty >= g)
        return float(np.mean(~executed[success])), float(np.mean(~executed[~success]))

    for cap in (0.02, 0.05, 0.10):
        g = choose_gamma(predicted, certainty, success, cap)
        assert g is not None and refused(g)[0] <= cap
        assert refused(g + 1e-9)[0] > cap                      # the largest: any higher γ refuses more
        assert refused(g)[1] >= refused(0.0)[1]                # and it refuses more of what would fail
    # the predicted class alone refuses more successes than the cap allows: no γ meets it
    assert choose_gamma(predicted, certainty, success, 0.0) is None
    assert choose_gamma(predicted, certainty, np.zeros(n, bool), 0.05) is None
    everything_passes = choose_gamma(np.ones(4, bool), np.full(4, 0.9), np.ones(4, bool), 1.0)
    assert everything_passes == 1.0


# --- the map of P(success) after T (ctm/calibration.py, fitted by calibrate.py) ------------------------------------

def _overconfident_middle(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reported P(success) whose true rate is far lower in the middle (the shape of the shipped gate's reliability
    diagram on its validation scenes): p_true = p**3, and scene ids of 20 calls each."""
    rng = np.random.default_rng(seed)
    p = rng.beta(2.0, 0.8, n)
    success = rng.random(n) < p**3
    return p, success, np.arange(n) // 20


def test_the_maps_are_strictly_increasing_from_corner_to_corner_and_isotonic_fixes_a_bent_reliability() -> None:
    from ctm_mcp.ctm.calibration import check_knots
    from ctm_mcp.ctm.training.calibrate import apply_knots, fit_platt, fit_success_map, out_of_fold_ece, platt_knots
    from ctm_mcp.ctm.training.metrics import expected_calibration_error

    p, success, scenes = _overconfident_middle(4_000, 0)
    for family in ("identity", "platt", "isotonic"):
        check_knots(torch.as_tensor(fit_success_map(p, success, family)))
    before = expected_calibration_error(p, success)
    iso = out_of_fold_ece(p, success, scenes, "isotonic")
    assert before > 0.15 and iso < 0.04 and iso < out_of_fold_ece(p, success, scenes, "platt") < before
    test_p, test_success, _ = _overconfident_middle(4_000, 1)          # fitted on one draw, judged on another
    knots = fit_success_map(p, success, "isotonic")
    assert expected_calibration_error(apply_knots(test_p, knots), test_success) < 0.04
    # Platt recovers the slope and intercept the labels were drawn at
    rng = np.random.default_rng(2)
    q = rng.random(20_000)
    z = 2.0 * np.log(q / (1 - q)) - 1.0
    a, b = fit_platt(q, rng.random(20_000) < 1 / (1 + np.exp(-z)))
    assert a == pytest.approx(2.0, rel=0.1) and b == pytest.approx(-1.0, abs=0.1)
    assert fit_platt(q[:0], q[:0] > 0) == (1.0, 0.0)
    # P(success) values a float32 apart, and a steep Platt fit: the knots stay strictly increasing in float32
    close = np.repeat(0.6 + np.arange(200) * 1e-9, 5)
    for knots in (fit_success_map(close, np.arange(1000) % 3 > 0, "isotonic"), fit_success_map(
            np.concatenate([p, close]), np.concatenate([success, np.arange(1000) % 3 > 0]), "isotonic"),
            platt_knots(25.0, -3.0)):
        check_knots(torch.as_tensor(knots, dtype=torch.float32))


def test_the_map_changes_p_success_keeps_the_other_outcomes_shares_and_nothing_the_gate_decides_on(
        config, inputs) -> None:
    from ctm_mcp.ctm.calibration import SUCCESS, remap_success

    model = ContinuousThoughtMachine(config)
    with torch.no_grad():
        model.head.W_c.weight.normal_(generator=torch.Generator().manual_seed(0))  # not the global RNG: order-free
    before = CTMGate(model).decide(inputs, deadline_s=10.0)
    knots = torch.tensor([[0.0, 0.3, 0.9, 1.0], [0.0, 0.05, 0.5, 1.0]])
    model.set_calibration(1.0, knots)
    after = CTMGate(model).decide(inputs, deadline_s=10.0)
    assert after.predicted == before.predicted and after.certainty == before.certainty and after.slabs == before.slabs
    p0, p1 = np.array(list(before.probabilities.values())), np.array(list(after.probabilities.values()))
    assert p1.sum() == pytest.approx(1.0, abs=1e-6)
    assert p1[SUCCESS] == pytest.approx(float(np.interp(p0[SUCCESS], knots[0].numpy(), knots[1].numpy())), abs=1e-6)
    others = [i for i in range(len(p0)) if i != SUCCESS]
    np.testing.assert_allclose(p1[others] / p1[others].sum(), p0[others] / p0[others].sum(), rtol=1e-5)
    # order over many calls is kept (AUROC unchanged), and P(success) = 1 hands the rest out evenly
    probs = torch.softmax(torch.randn(500, 4, generator=torch.Generator().manual_seed(0)) * 3, -1)
    mapped = remap_success(probs, knots)
    assert torch.equal(torch.argsort(mapped[:, SUCCESS]), torch.argsort(probs[:, SUCCESS]))
    top = torch.tensor([[0.0, 0.5, 1.0], [0.0, 0.5, 1.0]])
    edge = remap_success(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), top)
    assert edge.sum() == pytest.approx(1.0) and edge[0, SUCCESS] == pytest.approx(1.0)
    near = remap_success(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.tensor([[0.0, 0.5, 1.0], [0.0, 0.4, 1.0]]))
    assert near[0, SUCCESS] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="increasing"):
        model.set_calibration(1.0, torch.tensor([[0.0, 0.5, 0.4, 1.0], [0.0, 0.2, 0.3, 1.0]]))
    with pytest.raises(ValueError, match=r"\(0, 0\) to \(1, 1\)"):
        model.set_calibration(1.0, torch.tensor([[0.0, 1.0], [0.1, 1.0]]))


def test_the_map_is_saved_with_its_knot_count_and_a_file_from_before_it_loads_as_the_identity(config,
                                                                                               tmp_path) -> None:
    model = ContinuousThoughtMachine(config)
    knots = torch.tensor([[0.0, 0.2, 0.5, 0.7, 1.0], [0.0, 0.1, 0.3, 0.6, 1.0]])
    model.set_calibration(1.4, knots)
    save_weights(model, tmp_path / "w.pt")
    back = load_weights(tmp_path / "w.pt", config)
    assert torch.equal(back.success_knots, knots) and float(back.output_temperature) == pytest.approx(1.4)
    old = {k: v for k, v in ContinuousThoughtMachine(config).state_dict().items() if k != "success_knots"}
    torch.save({"format": FORMAT, "config": config.model_dump(mode="json"), "sha256": weights_digest(old),
                "state_dict": old, "metadata": {}}, tmp_path / "old.pt")
    assert torch.equal(load_weights(tmp_path / "old.pt", config).success_knots,
                       torch.tensor([[0.0, 1.0], [0.0, 1.0]]))
    bad = dict(old, success_knots=torch.tensor([[0.0, 0.5, 1.0], [0.0, 0.7, 0.6]]))
    torch.save({"format": FORMAT, "config": config.model_dump(mode="json"), "sha256": weights_digest(bad),
                "state_dict": bad, "metadata": {}}, tmp_path / "bad.pt")
    from ctm_mcp.ctm import WeightsError

    with pytest.raises(WeightsError, match="map of P\\(success\\)"):
        load_weights(tmp_path / "bad.pt", config)


def test_ctm_mcp_calibrate_refits_on_the_validation_scenes_only_and_keeps_every_decision(
        config, make_dataset, tmp_path, capsys) -> None:
    from ctm_mcp.ctm import weights_metadata
    from ctm_mcp.ctm.training import write_dataset
    from ctm_mcp.ctm.training.calibrate import main as calibrate_main
    from ctm_mcp.ctm.training.train_cli import main as train_main

    data = make_dataset(config, 48)

    def write(path, idx):
        write_dataset(path, rgbd=data.rgbd[idx], proprio=data.proprio[idx], tactile=data.tactile[idx],
                      call=data.call[idx], label=data.label[idx], scene_id=data.scene_id[idx])

    write(tmp_path / "d.npz", np.arange(len(data.label)))
    (tmp_path / "c.json").write_text(config.model_dump_json())
    assert train_main(["--data", str(tmp_path / "d.npz"), "--out", str(tmp_path / "w.pt"), "--config",
                       str(tmp_path / "c.json"), "--epochs", "1", "--no-progress"]) == 0
    meta = weights_metadata(tmp_path / "w.pt")
    val = np.flatnonzero(np.isin(data.scene_id, meta["val_scene_ids"]))
    write(tmp_path / "val.npz", val)
    write(tmp_path / "all.npz", np.arange(len(data.label)))
    with pytest.raises(SystemExit):                                  # training scenes are refused
        calibrate_main(["--weights", str(tmp_path / "w.pt"), "--data", str(tmp_path / "all.npz"),
                        "--out", str(tmp_path / "x.pt")])
    assert "not the weights' validation scenes" in capsys.readouterr().err
    assert calibrate_main(["--weights", str(tmp_path / "w.pt"), "--data", str(tmp_path / "val.npz"),
                           "--out", str(tmp_path / "w2.pt")]) == 0
    new = weights_metadata(tmp_path / "w2.pt")
    # the same validation data as the training run's: the same uncalibrated NLL and the same γ
    assert new["calibration"]["matches_training_validation"] is True
    assert new["calibration"]["gamma"] == pytest.approx(meta["calibration"]["gamma"])
    assert new["calibration"]["success_map"] in ("identity", "platt", "isotonic")
    assert new["calibrated_from_sha256"] == meta["sha256"] and new["val_scene_ids"] == meta["val_scene_ids"]
    a, b = CTMGate(load_weights(tmp_path / "w.pt")), CTMGate(load_weights(tmp_path / "w2.pt"))
    x = data.inputs(np.arange(8))
    for i in range(8):
        one = type(x)(**{k: (v[i : i + 1] if isinstance(v, torch.Tensor) else v) for k, v in vars(x).items()})
        va, vb = a.decide(one, deadline_s=10.0), b.decide(one, deadline_s=10.0)
        assert (va.predicted, va.certainty, va.slabs) == (vb.predicted, vb.certainty, vb.slabs)


def test_ctm_mcp_calibrate_takes_fresh_scenes_past_the_training_data_and_no_others(
        config, make_dataset, tmp_path, capsys) -> None:
    from ctm_mcp.ctm import weights_metadata
    from ctm_mcp.ctm.training import write_dataset
    from ctm_mcp.ctm.training.calibrate import main as calibrate_main
    from ctm_mcp.ctm.training.train_cli import main as train_main

    data = make_dataset(config, 48)
    top = int(data.scene_id.max()) + 1

    def write(path, idx, shift=0):
        write_dataset(path, rgbd=data.rgbd[idx], proprio=data.proprio[idx], tactile=data.tactile[idx],
                      call=data.call[idx], label=data.label[idx], scene_id=data.scene_id[idx] + shift)

    write(tmp_path / "d.npz", np.arange(len(data.label)))
    (tmp_path / "c.json").write_text(config.model_dump_json())
    assert train_main(["--data", str(tmp_path / "d.npz"), "--out", str(tmp_path / "w.pt"), "--config",
                       str(tmp_path / "c.json"), "--epochs", "1", "--no-progress"]) == 0
    meta = weights_metadata(tmp_path / "w.pt")
    write(tmp_path / "val.npz", np.flatnonzero(np.isin(data.scene_id, meta["val_scene_ids"])))
    write(tmp_path / "fresh.npz", np.arange(len(data.label)), shift=top)  # the same calls, as unseen scene ids
    train_only = np.flatnonzero(np.isin(data.scene_id, meta["train_scene_ids"]))
    write(tmp_path / "trained.npz", train_only)
    assert meta["train_scene_ids"] and not set(meta["train_scene_ids"]) & set(meta["val_scene_ids"])
    base = ["--weights", str(tmp_path / "w.pt"), "--data", str(tmp_path / "val.npz")]
    with pytest.raises(SystemExit):                                  # scenes the network was trained on
        calibrate_main([*base, "--fresh-data", str(tmp_path / "trained.npz"), "--out", str(tmp_path / "x.pt")])
    assert "training or validation scenes" in capsys.readouterr().err
    # a file that does not record its training scenes (the shipped one) needs to be told where they stopped
    from ctm_mcp.ctm import load_weights, save_weights
    from ctm_mcp.ctm.weights import read_weights_file

    old_meta = {k: v for k, v in (read_weights_file(tmp_path / "w.pt").get("metadata") or {}).items()
                if k != "train_scene_ids"}
    save_weights(load_weights(tmp_path / "w.pt"), tmp_path / "old.pt", old_meta)
    old = ["--weights", str(tmp_path / "old.pt"), "--data", str(tmp_path / "val.npz")]
    with pytest.raises(SystemExit):
        calibrate_main([*old, "--fresh-data", str(tmp_path / "fresh.npz"), "--out", str(tmp_path / "x.pt")])
    assert "--fresh-from" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        calibrate_main([*old, "--fresh-data", str(tmp_path / "fresh.npz"), "--fresh-from", str(top + 1),
                        "--out", str(tmp_path / "x.pt")])
    assert "below --fresh-from" in capsys.readouterr().err
    assert calibrate_main([*old, "--fresh-data", str(tmp_path / "fresh.npz"), "--fresh-from", str(top),
                           "--keep-gamma", "--keep-temperature", "--out", str(tmp_path / "x.pt")]) == 0
    assert calibrate_main([*base, "--fresh-data", str(tmp_path / "fresh.npz"),
                           "--keep-gamma", "--keep-temperature", "--out", str(tmp_path / "w2.pt")]) == 0
    new = weights_metadata(tmp_path / "w2.pt")
    n_val = int(np.isin(data.scene_id, meta["val_scene_ids"]).sum())
    assert new["calibration"]["val_calls"] == n_val + len(data.label)
    assert new["calibration_fresh_scene_ids"] == sorted(set((data.scene_id + top).tolist()))
    assert new["calibration"]["gamma"] == pytest.approx(meta["calibration"]["gamma"])
    assert len(new["calibration_data_files"]) == 2
    assert new["calibration"]["temperature"] == pytest.approx(meta["calibration"]["temperature"], rel=1e-6)
    assert new["calibration"]["temperature_kept"] is True
