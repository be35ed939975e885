"""The baseline and ablation table's parts on tiny synthetic data: the bootstrap over scenes, the call-only MLP, the
affect target and its loss, the splits, the forced-slab gates, the sample and the command line. Unit tests of the
code, not results."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ctm_mcp.ctm import ContinuousThoughtMachine, CTMGate, GateInputs, load_weights
from ctm_mcp.ctm.training import TrainSettings, train, write_dataset
from ctm_mcp.ctm.training import ablation
from ctm_mcp.ctm.training.baselines import MLPSettings, train_call_mlp
from ctm_mcp.ctm.training.metrics import (
    auroc,
    bootstrap_interval,
    group_bootstrap_indices,
    group_bootstrap_interval,
)
from ctm_mcp.ctm.training.train import (
    affect_loss,
    affect_target,
    affect_target_max,
    slab_affect_norm,
    split_train_val_test,
    unroll_with_slab_sync,
)
from ctm_mcp.ctm.training.train_cli import main as train_main

# --- bootstrap over scenes ----------------------------------------------------------------------------------------


def test_group_bootstrap_draws_whole_scenes() -> None:
    groups = np.array([3, 3, 3, 7, 9, 9, 4, 4, 4, 4])
    rows = {g: set(np.flatnonzero(groups == g).tolist()) for g in np.unique(groups)}
    draws = group_bootstrap_indices(groups, 200, seed=1)
    assert len(draws) == 200
    for i in draws:
        drawn = groups[i]
        counts = {g: int((drawn == g).sum()) for g in rows}
        # each scene appears a whole number of times, all its rows each time; G scenes are drawn
        assert all(counts[g] % len(rows[g]) == 0 for g in rows)
        assert sum(counts[g] // len(rows[g]) for g in rows) == len(rows)
        for g in rows:
            if counts[g]:
                assert set(i[drawn == g].tolist()) == rows[g]
    # the same seed, the same draws; every scene drawn some time
    again = group_bootstrap_indices(groups, 200, seed=1)
    assert all(np.array_equal(a, b) for a, b in zip(draws, again, strict=True))
    assert set(np.concatenate(draws).tolist()) == set(range(len(groups)))


def test_scene_bootstrap_is_wider_than_the_example_bootstrap_for_clustered_outcomes() -> None:
    # 20 scenes of 10 calls, each scene all-success or all-failure: 20 independent units, not 200
    rng = np.random.default_rng(0)
    scene_outcome = rng.random(20) < 0.5
    groups = np.repeat(np.arange(20), 10)
    y = np.repeat(scene_outcome, 10).astype(float)
    lo_g, hi_g = group_bootstrap_interval(lambda i: float(y[i].mean()), groups, 500)
    lo_e, hi_e = bootstrap_interval(lambda i: float(y[i].mean()), len(y), 500)
    assert lo_g <= y.mean() <= hi_g
    assert (hi_g - lo_g) > 2 * (hi_e - lo_e)
    # a statistic that is NaN on some resamples (AUROC with one class) is dropped, not propagated
    lo, hi = group_bootstrap_interval(lambda i: auroc(y[i], y[i] > 0.5), groups, 200)
    assert math.isfinite(lo) and math.isfinite(hi)


def test_table_rows_symbolic_checks_and_paired_delta() -> None:
    y = np.array([0, 0, 2, 3, 0, 2, 0, 0])
    scenes = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    perfect = np.zeros((8, 4))
    perfect[np.arange(8), y] = 1.0
    preds = {
        "symbolic": ("checks", ablation.symbolic_predictions(8)),
        ablation.FULL: ("perfect", ablation.predictions_from_probs(perfect, 0.45)),
    }
    rows = {r.key: r for r in ablation.table_rows(preds, y, scenes, n_bootstrap=100)}
    s = rows["symbolic"]
    assert s.auroc == 0.5 and s.accuracy == pytest.approx(5 / 8) and s.ece == pytest.approx(3 / 8)
    assert s.non_success_executed == 1.0 and s.success_refused == 0.0 and s.n == 8 and s.scenes == 4
    assert s.delta_auroc == pytest.approx(-0.5) and s.auroc_ci95 == (0.5, 0.5)
    p = rows[ablation.FULL]
    assert p.auroc == 1.0 and p.accuracy == 1.0 and p.non_success_executed == 0.0 and p.delta_auroc is None


# --- the call-only MLP --------------------------------------------------------------------------------------------


def test_call_mlp_learns_a_separable_call_set(make_config, make_dataset) -> None:
    config = make_config()
    data = make_dataset(config, 600, seed=3)           # labels are a function of the call vector
    train_idx, val_idx, test_idx = split_train_val_test(data.scene_id, 0.15, 0.2, seed=0)
    model, report = train_call_mlp(data.call, data.label, train_idx, val_idx,
                                   MLPSettings(epochs=150, patience=15, seed=0))
    assert report.val_loss and 1 <= report.best_epoch <= report.epochs_run
    assert min(report.val_loss) == pytest.approx(report.val_loss[report.best_epoch - 1])
    probs = model.predict_proba(data.call[test_idx])
    y = data.label[test_idx]
    chance = np.bincount(y).max() / len(y)
    assert (probs.argmax(1) == y).mean() > max(0.8, chance + 0.2)
    assert auroc(probs[:, 0], y == 0) > 0.95
    # deterministic for a seed
    again, _ = train_call_mlp(data.call, data.label, train_idx, val_idx, MLPSettings(epochs=150, patience=15, seed=0))
    assert np.allclose(again.predict_proba(data.call[test_idx]), probs)


# --- the affect target ----------------------------------------------------------------------------------------------


def test_affect_target_and_loss_by_hand(make_config) -> None:
    config = make_config(epsilon0=0.75, epsilon_alpha=0.5, epsilon_cap=0.95)
    e_max = (0.95 / 0.75 - 1) / 0.5
    assert affect_target_max(config) == pytest.approx(e_max)
    # at ‖e‖ = e_max, ε reaches the cap exactly
    assert config.epsilon0 * (1 + config.epsilon_alpha * e_max) == pytest.approx(config.epsilon_cap)
    labels = torch.tensor([0, 2, 3, 0])                             # success, unsafe, fail, success
    assert affect_target(labels, config).tolist() == pytest.approx([0.0, e_max, e_max, 0.0])
    norm = torch.tensor([[0.1, 0.3], [0.5, 0.6], [0.0, 0.0], [0.2, 0.2]])   # (B, S slabs)
    per = [(0.01 + 0.09) / 2, ((0.5 - e_max) ** 2 + (0.6 - e_max) ** 2) / 2, e_max**2, 0.04]
    assert float(affect_loss(norm, labels, config)) == pytest.approx(np.mean(per), rel=1e-5)
    w = torch.tensor([1.0, 0.0, 2.0, 3.0])
    expected = (w[labels] * torch.tensor(per)).sum() / w[labels].sum()
    assert float(affect_loss(norm, labels, config, w)) == pytest.approx(float(expected), rel=1e-5)
    assert affect_target_max(make_config(epsilon_alpha=0.0)) == 0.0


def test_affect_is_read_where_the_runtime_reads_it(make_config) -> None:
    """slab_affect_norm of the training unroll equals the ‖e‖ the runtime traces at every slab end."""
    config = make_config(branch_noise_std=0.0, epsilon0=0.99, epsilon_cap=0.995, epsilon_alpha=0.0)
    model = ContinuousThoughtMachine(config).eval()
    inputs = GateInputs.random(config, 3, torch.Generator().manual_seed(2))
    with torch.no_grad():
        f = model.encode(inputs)
        z, h = model.starts(model.start_state(3), noise=False)
        plain = model.unroll(f, z, h)
        run, slab_sync = unroll_with_slab_sync(model, f, z, h)
        norm = slab_affect_norm(model, slab_sync, run)               # (B, S)
    assert torch.equal(plain.logits, run.logits) and slab_sync.shape == (3, config.n_branches, config.max_slabs,
                                                                         config.n_pairs)
    for fast in (True, False):
        verdicts = CTMGate(model, fast=fast).affordance(inputs, deadline_s=math.inf)
        for b, v in enumerate(verdicts):
            assert len(v.trace) == config.max_slabs                  # nobody halts: ε0 is out of reach
            traced = [t.affect_norm for t in v.trace]
            assert traced == pytest.approx(norm[b].tolist(), abs=1e-5)


def test_affect_training_raises_epsilon_on_risky_calls(make_config, make_dataset) -> None:
    config = make_config()
    data = make_dataset(config, 384, seed=5)
    data.label[data.label == 1] = 2                                   # the gate's data have no infeasible calls
    settings = TrainSettings(epochs=5, batch_size=32, lr=3e-3, affect_weight=2.0, progress=False, threads=1)
    model, report = train(data, config, settings)
    assert report.affect_target_max == pytest.approx(affect_target_max(config))
    assert report.epoch_affect_loss[-1] < report.epoch_affect_loss[0]
    verdicts = CTMGate(model).affordance(data.inputs(np.arange(len(data))), deadline_s=math.inf)
    eps = np.array([v.trace[0].epsilon for v in verdicts])
    risky = data.label != 0
    assert eps[risky].mean() > eps[~risky].mean() + 0.02
    assert auroc(-eps, ~risky) > 0.75


def test_affect_weight_zero_leaves_the_decoder_untouched(make_config, make_dataset) -> None:
    config = make_config()
    data = make_dataset(config, 64)
    model, report = train(data, config, TrainSettings(epochs=1, batch_size=32, affect_weight=0.0, progress=False))
    untrained = ContinuousThoughtMachine(config)
    assert torch.equal(model.affect.W1.weight, untrained.affect.W1.weight)
    assert report.epoch_affect_loss == [0.0]


# --- splits ---------------------------------------------------------------------------------------------------------


def test_val_split_never_includes_test_scenes() -> None:
    scene_id = np.repeat(np.arange(40), 5)
    for seed in range(5):
        tr, va, te = split_train_val_test(scene_id, 0.15, 0.2, seed)
        s_tr, s_va, s_te = (set(scene_id[i].tolist()) for i in (tr, va, te))
        assert not (s_tr & s_va) and not (s_tr & s_te) and not (s_va & s_te)
        assert s_tr | s_va | s_te == set(range(40)) and len(s_te) == 8 and len(s_va) == 5
        assert sorted(np.concatenate([tr, va, te]).tolist()) == list(range(len(scene_id)))
    tr, va, te = split_train_val_test(scene_id, 0.0, 0.0)
    assert len(tr) == len(scene_id) and not len(va) and not len(te)


def test_train_cli_records_a_val_split_apart_from_the_internal_test_split(make_config, make_dataset,
                                                                          tmp_path) -> None:
    from ctm_mcp.ctm.weights import weights_metadata

    config = make_config()
    data = make_dataset(config, 160)                                   # 20 scenes
    half = data.scene_id < 10
    for name, m in (("a", half), ("b", ~half)):
        write_dataset(tmp_path / f"{name}.npz", rgbd=data.rgbd[m], proprio=data.proprio[m],
                      tactile=data.tactile[m], call=data.call[m], label=data.label[m], scene_id=data.scene_id[m])
    (tmp_path / "c.json").write_text(config.model_dump_json())
    rc = train_main(["--data", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--out", str(tmp_path / "w.pt"),
                     "--config", str(tmp_path / "c.json"), "--epochs", "2", "--no-progress", "--threads", "1",
                     "--val-fraction", "0.2", "--test-fraction", "0.2"])
    assert rc == 0
    meta = weights_metadata(tmp_path / "w.pt")
    val, test = set(meta["val_scene_ids"]), set(meta["heldout_scene_ids"])
    assert val and test and not val & test and len(test) == 4 and len(val) == 3
    assert len(meta["data_file_sha256"]) == 2 and meta["train_report"]["best_epoch"] in (1, 2)
    assert (tmp_path / "w_val.json").is_file() and (tmp_path / "w_heldout.json").is_file()


# --- forced slab counts, the sample, the command line ----------------------------------------------------------------


def test_fixed_slab_gates_read_their_verdict_at_that_slab(make_config) -> None:
    config = make_config()
    model = ContinuousThoughtMachine(config).eval()
    inputs = GateInputs.random(config, 1, torch.Generator().manual_seed(0))
    for slabs in (1, config.max_slabs):
        gate = ablation.fixed_slab_gate(model, slabs)
        for _ in range(3):
            v = gate.decide(inputs, deadline_s=math.inf)
            assert v.slabs == slabs and v.ticks == slabs * config.ticks_per_slab and not v.halted
    # forced to the limit, the verdict is the adaptive gate's when that one does not halt
    never = make_config(epsilon0=0.99, epsilon_cap=0.995, epsilon_alpha=0.0)
    adaptive = CTMGate(model, never).decide(inputs, deadline_s=math.inf)
    forced = ablation.fixed_slab_gate(model, config.max_slabs).decide(inputs, deadline_s=math.inf)
    assert not adaptive.halted
    assert forced.probabilities == pytest.approx(adaptive.probabilities, abs=1e-6)


def test_scene_grouped_sample_is_fixed_and_made_of_whole_scenes() -> None:
    scene_id = np.repeat(np.arange(30), np.arange(30) % 7 + 1)
    a = ablation.scene_grouped_sample(scene_id, 40, seed=0)
    assert len(a) == 40 and np.array_equal(a, ablation.scene_grouped_sample(scene_id, 40, seed=0))
    assert np.all(np.diff(a) > 0)                                      # file order
    counts = {int(s): int((scene_id[a] == s).sum()) for s in np.unique(scene_id[a])}
    full = {s: int((scene_id == s).sum()) for s in counts}
    assert sum(counts[s] < full[s] for s in counts) <= 1               # at most the last scene is cut
    assert not np.array_equal(a, ablation.scene_grouped_sample(scene_id, 40, seed=1))


def test_proprio_touch_ablation_feeds_zeros_after_normalisation(make_config, make_dataset) -> None:
    config = make_config()
    data = make_dataset(config, 32)
    model, _ = train(data, config, TrainSettings(epochs=1, batch_size=32, progress=False))
    ablated = ablation.proprio_touch_at_mean(data, model)
    x = torch.cat([torch.as_tensor(ablated.proprio), torch.as_tensor(ablated.tactile)], dim=-1)
    assert torch.allclose(model.perception.proprio.norm(x), torch.zeros_like(x), atol=1e-5)
    assert np.array_equal(ablated.rgbd, data.rgbd) and not ablation.blind_camera(data).rgbd.any()


def _write(path, data, index) -> None:
    write_dataset(path, rgbd=data.rgbd[index], proprio=data.proprio[index], tactile=data.tactile[index],
                  call=data.call[index], label=data.label[index], scene_id=data.scene_id[index])


def test_gate_table_cli_end_to_end(make_config, make_dataset, tmp_path, capsys) -> None:
    config = make_config()
    data = make_dataset(config, 240, seed=1)
    data.label[data.label == 1] = 2
    is_test = data.scene_id >= 24                                      # 6 of 30 scenes
    _write(tmp_path / "train.npz", data, ~is_test)
    _write(tmp_path / "test.npz", data, is_test)
    (tmp_path / "c.json").write_text(config.model_dump_json())
    assert train_main(["--data", str(tmp_path / "train.npz"), "--out", str(tmp_path / "w.pt"), "--config",
                       str(tmp_path / "c.json"), "--epochs", "1", "--no-progress", "--threads", "1"]) == 0
    capsys.readouterr()
    rc = ablation.main(["--weights", str(tmp_path / "w.pt"), "--train", str(tmp_path / "train.npz"), "--test",
                        str(tmp_path / "test.npz"), "--out-dir", str(tmp_path), "--n-bootstrap", "50",
                        "--no-progress"])
    assert rc == 0
    table = json.loads((tmp_path / "gate_table.json").read_text())
    keys = [r["key"] for r in table["rows"]]
    # ctm-mcp-train fitted an output temperature (and a map of P(success) unless the identity won on validation):
    # the table shows the gate without them too
    mapped = int(load_weights(tmp_path / "w.pt").success_knots.shape[1]) > 2
    # ... and chose ε0 there: unless it kept the paper's, the table shows the gate at the paper's too
    chosen = load_weights(tmp_path / "w.pt").config.epsilon0 != 0.75
    assert keys == ["symbolic", "call_mlp", "no_camera", "no_touch", "slabs_1", "slabs_3",
                    *(["epsilon0_paper"] if chosen else []), "uncalibrated",
                    *(["temperature_only"] if mapped else []), "full"]
    rows = {r["key"]: r for r in table["rows"]}
    same = ("auroc", "non_success_executed", "success_refused", "mean_slabs")  # calibration moves no decision
    for key in ("uncalibrated", "temperature_only") if mapped else ("uncalibrated",):
        assert {k: rows[key][k] for k in same[1:]} == {k: rows["full"][k] for k in same[1:]}
    if mapped:           # g is strictly increasing: T's order of P(success), so T's AUROC
        assert rows["temperature_only"]["auroc"] == pytest.approx(rows["full"]["auroc"])
    assert rows["symbolic"]["auroc"] == 0.5 and rows["symbolic"]["non_success_executed"] == 1.0
    assert all(r["n"] == int(is_test.sum()) and r["scenes"] == 6 for r in rows.values())
    assert rows["slabs_1"]["mean_slabs"] == 1.0 and rows["slabs_3"]["mean_slabs"] == config.max_slabs
    assert rows["call_mlp"]["auroc"] > 0.8                             # labels are a function of the call
    full = table["full_model"]
    assert set(full["epsilon_at_verdict"]) == {"all", "success", "not_success"}
    assert sum(d["calls"] for d in full["slabs_used"].values()) == int(is_test.sum())
    assert "| (a) symbolic checks alone" in (tmp_path / "gate_table.md").read_text()
    assert "ΔAUROC" in capsys.readouterr().out
    # the test file is never a training file
    assert ablation.main(["--weights", str(tmp_path / "w.pt"), "--train", str(tmp_path / "test.npz"), "--test",
                          str(tmp_path / "test.npz"), "--out-dir", str(tmp_path), "--no-progress"]) == 2
    # the sensor test's sample and floors
    rc = ablation.main(["--weights", str(tmp_path / "w.pt"), "--test", str(tmp_path / "test.npz"), "--write-sample",
                        str(tmp_path / "sample.npz"), "--n", "20"])
    assert rc == 0
    record = json.loads((tmp_path / "sample.json").read_text())
    assert record["n"] == 20 and set(record["floors"]) == {"camera", "proprio_touch"}
    for key, drop in (("camera", "drop_camera"), ("proprio_touch", "drop_proprio_touch")):
        assert record["floors"][key] == math.floor(record["measured"][drop] / 2 * 1000) / 1000
    assert np.load(tmp_path / "sample.npz")["label"].shape == (20,)
    # the same network recalibrated, without the training files: the MLP row comes from the earlier table
    from ctm_mcp.ctm import save_weights

    model = load_weights(tmp_path / "w.pt")
    # (the same T and another map: g keeps T's order of P(success), so the full CTM's AUROC is the table's)
    model.set_calibration(float(model.output_temperature), torch.tensor([[0.0, 0.4, 1.0], [0.0, 0.2, 1.0]]))
    save_weights(model, tmp_path / "recal.pt")
    assert ablation.main(["--weights", str(tmp_path / "recal.pt"), "--test", str(tmp_path / "test.npz"),
                          "--out-dir", str(tmp_path / "recal"), "--n-bootstrap", "50", "--no-progress",
                          "--rows-from", str(tmp_path / "gate_table.json")]) == 0
    again = {r["key"]: r for r in json.loads((tmp_path / "recal" / "gate_table.json").read_text())["rows"]}
    assert again["call_mlp"] == rows["call_mlp"] and again["full"]["auroc"] == rows["full"]["auroc"]
    assert list(again)[:2] == ["symbolic", "call_mlp"]
    notes = json.loads((tmp_path / "recal" / "gate_table.json").read_text())["notes"]
    assert any("copied from" in n for n in notes) and not any("has no row" in n for n in notes)
    # a different network ranks the calls otherwise: its table takes no rows from this one
    other = ContinuousThoughtMachine(config)
    save_weights(other, tmp_path / "other.pt", {"val_scene_ids": [], "train_settings": {}})
    assert ablation.main(["--weights", str(tmp_path / "other.pt"), "--test", str(tmp_path / "test.npz"), "--out-dir",
                          str(tmp_path / "other"), "--n-bootstrap", "50", "--no-progress", "--rows-from",
                          str(tmp_path / "gate_table.json")]) == 2
    assert "ranks the calls differently" in capsys.readouterr().err
