"""The shipped gate's data still comes from this code: one scene of its held-out set, generated again, bit for bit.

The README says the shipped ``ctm/weights/gate.pt`` and its tables came from the commands it lists, and those
commands regenerate ``heldout.npz`` to its recorded SHA-256 (``docs/gate/gate_table.json``, ``test_sha256``; checked
again, whole, in the session that wrote this test). Regenerating all 825 calls takes a quarter of an hour, so this
test takes one scene of it: scene 26 of ``ctm-mcp-datagen --scenes 50 --calls 20 --seed 1 --keep-failed 0``, 11
feasible calls of all three tools, 4 that succeed, 1 unsafe and 6 that fail. Its rows were read out of that file.

The default suite checks what became of each call (tool, outcome class, reason); ``-m slow`` checks every number
of the rows (camera, proprioception, touch, call encoding) against their digest. Both were recorded on this
project's machine: floating point can differ on a CPU of another kind, which is why the exact check is not in the
default suite. A change to the planar body's physics, its skills, its sensors or the hazard worlds that moves them
fails here. If it is meant, the shipped gate was trained on data this code no longer makes: say so in the README (or
retrain), and record the new rows.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from ctm_mcp.ctm.config import OUTCOMES
from ctm_mcp.ctm.training.datagen import SceneReport, generate_scene

SCENE, BASE_SEED, CALLS = 26, 1, 20
#: sha256 over (name, dtype, shape, bytes) of the scene's rgbd, proprio, tactile, call and label rows in heldout.npz
DIGEST = "8af561d88add777ba608288a4e680ee799d1077ed96eeff0e90d014366ce9e25"
LABELS = ["unsafe", "success", "success", "success", "success", "fail", "fail", "fail", "fail", "fail", "fail"]
REASONS = ["collision", "grasped", "grasped", "reached", "reached", *["slipped"] * 6]
TOOLS = ["grasp", "grasp", "grasp", "move_to", "move_to", "place", "place", "place", "move_to", "move_to", "move_to"]
DTYPES = {"rgbd": np.uint8, "proprio": np.float32, "tactile": np.float32, "call": np.float32, "label": np.int64}


def _digest(rows: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name, dtype in DTYPES.items():
        a = np.ascontiguousarray(rows[name], dtype=dtype)
        h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def scene() -> SceneReport:
    return generate_scene(SCENE, CALLS, BASE_SEED, "planar", keep_failed=0.0)


def test_a_scene_of_the_shipped_heldout_set_has_the_same_outcomes(scene: SceneReport) -> None:
    examples = scene.examples
    assert [e.tool for e in examples] == TOOLS
    assert [OUTCOMES[e.label] for e in examples] == LABELS
    assert [e.reason for e in examples] == REASONS
    assert scene.diverged == 0


@pytest.mark.slow
def test_a_scene_of_the_shipped_heldout_set_regenerates_bit_for_bit(scene: SceneReport) -> None:
    rows = {name: np.stack([np.asarray(getattr(e, name)) for e in scene.examples]) for name in DTYPES}
    assert _digest(rows) == DIGEST, (
        f"scene {SCENE} of heldout.npz no longer regenerates bit for bit: the shipped gate's data do not come from "
        "this code any more (see this module's docstring)")
