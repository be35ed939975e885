"""Weights file: round trip, and refusal of a missing, corrupted or mismatched file."""

from __future__ import annotations

import pytest
import torch

from ctm_mcp.ctm import ContinuousThoughtMachine, CTMGate, WeightsError, load_weights, save_weights, weights_metadata
from ctm_mcp.ctm.weights import weights_digest


def test_round_trip(config, inputs, tmp_path) -> None:
    model = ContinuousThoughtMachine(config)
    with torch.no_grad():
        model.head.W_c.weight.normal_()  # weights that differ from a fresh build
    path = tmp_path / "w.pt"
    digest = save_weights(model, path, {"note": "test"})
    loaded = load_weights(path, config)
    assert weights_digest(loaded.state_dict()) == digest
    assert weights_metadata(path)["note"] == "test" and weights_metadata(path)["sha256"] == digest
    a, b = CTMGate(model), CTMGate.from_weights(path)
    assert a.decide(inputs, deadline_s=10.0).probabilities == b.decide(inputs, deadline_s=10.0).probabilities
    # runtime fields may differ from the training config
    assert CTMGate.from_weights(path, config.with_overrides({"gamma": 0.9})).config.gamma == 0.9


def test_missing_file(tmp_path) -> None:
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "nothing.pt")


def test_corrupted_files(config, tmp_path) -> None:
    path = tmp_path / "w.pt"
    save_weights(ContinuousThoughtMachine(config), path)
    raw = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(WeightsError, match="corrupted"):
        load_weights(tmp_path / "trunc.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a weights file at all")
    with pytest.raises(WeightsError, match="corrupted"):
        load_weights(tmp_path / "junk.pt")
    # a file that still unpickles but whose tensors were altered
    payload = torch.load(path, weights_only=True)
    payload["state_dict"]["neurons.b0"] += 1.0
    torch.save(payload, tmp_path / "altered.pt")
    with pytest.raises(WeightsError, match="hash"):
        load_weights(tmp_path / "altered.pt")


def test_config_mismatch_is_refused(config, make_config, tmp_path) -> None:
    path = tmp_path / "w.pt"
    save_weights(ContinuousThoughtMachine(config), path)
    with pytest.raises(WeightsError, match="n_branches: file 3 vs requested 5"):
        load_weights(path, make_config(n_branches=5))
    with pytest.raises(WeightsError, match="sync_norm"):
        load_weights(path, make_config(sync_norm="raw"))

