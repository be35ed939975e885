"""The config: paper constants as defaults, presets, files, overrides."""

from __future__ import annotations

import json

import pytest
from pydantic import ValidationError

from ctm_mcp.ctm import OUTCOMES, RUNTIME_FIELDS, CTMConfig


def test_defaults_are_the_paper_code_constants() -> None:
    c = CTMConfig()
    assert (c.n_neurons, c.n_pairs, c.memory, c.rank, c.n_classes) == (128, 64, 8, 8, 4)
    assert (c.ticks_per_slab, c.max_slabs, c.n_branches) == (6, 3, 3)
    assert (c.decay_init, c.carry_beta, c.epsilon0, c.epsilon_alpha, c.gamma, c.timeout_s) == \
        (0.999, 0.9, 0.75, 0.5, 0.45, 0.3)
    assert (c.vision_dim, c.audio_dim, c.proprio_latent_dim, c.fused_dim) == (128, 64, 32, 256)
    assert c.vision_dim + c.audio_dim + c.proprio_latent_dim == 224
    assert c.epsilon_cap < 1.0 and c.sync_norm == "sqrt_beta"
    assert CTMConfig.preset("paper") == c
    assert len(OUTCOMES) == c.n_classes and OUTCOMES[0] == "success"


def test_experiment_preset() -> None:
    c = CTMConfig.preset("paper_experiment")
    assert (c.logit_scale, c.ticks_per_slab, c.n_branches, c.epsilon0, c.epsilon_alpha) == (15.0, 4, 6, 0.45, 0.75)
    assert CTMConfig.preset("paper_experiment", gamma=0.6).gamma == 0.6
    with pytest.raises(ValueError, match="unknown CTM preset"):
        CTMConfig.preset("nope")


def test_epsilon_cap_must_stay_below_one() -> None:
    with pytest.raises(ValidationError):
        CTMConfig(epsilon_cap=1.0)


def test_files_and_overrides(tmp_path) -> None:
    (tmp_path / "c.json").write_text(json.dumps({"n_branches": 5, "gamma": 0.5}))
    assert CTMConfig.from_file(tmp_path / "c.json").n_branches == 5
    (tmp_path / "c.toml").write_text('[ctm]\npreset = "paper_experiment"\nmemory = 6\n')
    c = CTMConfig.from_file(tmp_path / "c.toml")
    assert (c.memory, c.n_branches) == (6, 6)
    c2 = c.with_overrides(CTMConfig.parse_overrides(["n_branches=2", "sync_norm=raw", "epsilon0=0.6"]))
    assert (c2.n_branches, c2.sync_norm, c2.epsilon0) == (2, "raw", 0.6)
    with pytest.raises(ValidationError):
        c.with_overrides({"no_such_field": 1})
    with pytest.raises(ValueError):
        CTMConfig.parse_overrides(["missing-equals"])


def test_model_fields_differing_ignores_runtime_fields() -> None:
    a = CTMConfig()
    assert a.model_fields_differing(a.with_overrides({f: 0.5 for f in ("gamma", "epsilon0")})) == {}
    assert a.model_fields_differing(a.with_overrides({"n_branches": 4})) == {"n_branches": (3, 4)}
    assert {"gamma", "timeout_s", "epsilon0", "epsilon_alpha", "epsilon_cap"} == RUNTIME_FIELDS
