"""The shipped gate must use its camera and its touch: a regression test against the first version's failure, where
blinding the camera changed P(success) by 0.007 because the call encoding carried the answers.

On a fixed, seeded sample of whole scenes of the held-out test set shipped in ``tests/data/`` (written with the
floors by ``ctm-mcp-gate-table --test heldout.npz --write-sample tests/data/gate_heldout_sample.npz --n 240``), the
shipped weights decide every call in session mode three times: as they are, with the camera blinded (RGB-D zeros),
and with proprioception and touch held at their training mean. The AUROC of P(success) for real success must drop
by at least the floor recorded next to the sample (half the drop measured when the floors were written, rounded
down) each time. New weights that stop looking, or stop feeling, fail here; new weights that rely on the sensors
more pass, and their own floors can be recorded by rerunning the command.

An input whose recorded drop is below ``MEANINGFUL_DROP`` is reported as an expected failure (the shipped weights
do not use it), not guarded by a floor of noise. The first weights did not use the camera (drop 0.004); the
shipped ones lose 0.136 without it on this sample (floor 0.067), and 0.119 with proprioception and touch at their
mean (floor 0.059).

Skipped, saying why, while no sample is shipped, while no floors are recorded, or while the shipped weights' input
sizes do not fit the sample (until retrained weights are shipped).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import ctm_mcp.ctm as ctm
from ctm_mcp.ctm import load_weights
from ctm_mcp.ctm.training import GateDataset
from ctm_mcp.ctm.training.ablation import sensor_auroc_drops
from ctm_mcp.ctm.weights import weights_metadata

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "gate_heldout_sample.npz"
RECORD = SAMPLE.with_suffix(".json")
SHIPPED = Path(ctm.__file__).parent / "weights" / "gate.pt"
WRITE = ("ctm-mcp-gate-table --test heldout.npz --weights ctm/weights/gate.pt --write-sample "
         "tests/data/gate_heldout_sample.npz --n 240")


@pytest.fixture(scope="module")
def measured() -> dict:
    if not SAMPLE.is_file() or not RECORD.is_file():
        pytest.skip(f"no held-out sample shipped in {SAMPLE.parent}; write it with: {WRITE}")
    record = json.loads(RECORD.read_text())
    if not record.get("floors"):
        pytest.skip(f"{RECORD.name} records no floors (no fitting weights when it was written); record them with: "
                    f"{WRITE}")
    model = load_weights(SHIPPED)
    cfg = model.config
    with np.load(SAMPLE) as d:
        shapes = {k: d[k].shape[1:] for k in ("rgbd", "proprio", "tactile", "call")}
    expected = {"rgbd": (cfg.image_channels, cfg.image_size, cfg.image_size), "proprio": (cfg.proprio_dim,),
                "tactile": (cfg.tactile_dim,), "call": (cfg.call_dim,)}
    differing = {k: (expected[k], shapes[k]) for k in expected if tuple(shapes[k]) != expected[k]}
    if differing:
        detail = ", ".join(f"{k}: weights {a} vs sample {b}" for k, (a, b) in differing.items())
        pytest.skip(f"the shipped weights' input sizes do not fit the held-out sample ({detail}); ship weights "
                    f"trained on the current sensor and call encoding, then: {WRITE}")
    data = GateDataset.load(SAMPLE, cfg)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)          # as the floors were measured
    try:
        drops = sensor_auroc_drops(model, data, mode=record.get("mode", "session"))
    finally:
        torch.set_num_threads(threads)
    sha = weights_metadata(SHIPPED)["sha256"]
    note = "" if sha == record.get("weights_sha256") else (
        f" (the floors were recorded for weights {str(record.get('weights_sha256'))[:12]}…, these are {sha[:12]}…;"
        f" if the new weights are meant to be shipped and use their sensors, record their floors: {WRITE})")
    return {"drops": drops, "floors": record["floors"], "n": len(data), "note": note,
            "recorded": record.get("measured", {})}


#: A recorded drop below this is within the noise of a 240-call sample: the input is not shown to matter, and a
#: floor of half of it would guard nothing.
MEANINGFUL_DROP = 0.02


@pytest.mark.parametrize(("floor_key", "drop_key", "what"), [
    ("camera", "drop_camera", "blinding the camera"),
    ("proprio_touch", "drop_proprio_touch", "holding proprioception and touch at their mean"),
])
def test_the_gate_uses_its_sensors(measured, floor_key, drop_key, what) -> None:
    drops, floor = measured["drops"], measured["floors"][floor_key]
    recorded = measured["recorded"].get(drop_key)
    if recorded is not None and recorded < MEANINGFUL_DROP:
        # Known shortfall of the shipped weights (README, "What the gate sees"): say so instead of guarding noise.
        pytest.xfail(f"{what} lowered the held-out AUROC by only {recorded:.4f} when these weights' floors were "
                     f"recorded: the shipped gate does not use that input yet")
    assert floor > 0, (f"the recorded floor for {what} is {floor}: when it was recorded that input did not raise "
                       f"the held-out AUROC at all; the gate was not using it")
    assert drops[drop_key] >= floor, (
        f"{what} lowers the held-out AUROC of P(success) by only {drops[drop_key]:.4f} (full "
        f"{drops['auroc_full']:.3f}) on {measured['n']} calls; the recorded floor is {floor}: the gate stopped "
        f"using that input{measured['note']}")
