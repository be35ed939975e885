"""The gate's data generation on Ray: the real simulation, on one local Ray shared by the module's tests.

A tiny dataset (3 scenes x 2 calls) comes out the same, array for array, from one worker and from two; and again
when a worker's process is killed in the middle of a scene (Ray reruns the scene).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ctm_mcp.ctm.training.datagen import generate, scene_seed
from process_tree import cmdline, descendants

SCENES, CALLS, SEED = 3, 2, 0


def _arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def _assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert np.array_equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def one_worker(local_ray: Any, tmp_path_factory: pytest.TempPathFactory) -> dict[str, np.ndarray]:
    out = tmp_path_factory.mktemp("datagen-1") / "data.npz"
    summary = generate(SCENES, CALLS, SEED, 1, out, progress=False)
    assert summary["workers"] == 1 and json.loads(out.with_suffix(".json").read_text())["examples"] > 0
    return _arrays(out)


def test_scene_seeds_are_a_function_of_the_base_seed_and_the_scene_id() -> None:
    assert [scene_seed(0, i) for i in range(4)] == [0, 1, 2, 3]          # seed 0: the scene id, as before
    seeds = {scene_seed(b, i) for b in range(3) for i in range(50)}
    assert len(seeds) == 150 and all(0 <= s < 2**31 for s in seeds)


def test_two_workers_give_the_one_worker_arrays(one_worker: dict[str, np.ndarray], tmp_path: Path) -> None:
    out = tmp_path / "data.npz"
    summary = generate(SCENES, CALLS, SEED, 2, out, progress=False)
    assert summary["workers"] == 2
    two = _arrays(out)
    _assert_same(one_worker, two)
    assert list(two["scene_id"]) == sorted(two["scene_id"])       # listed by scene id, not by arrival


def test_a_worker_killed_mid_scene_is_rerun_and_nothing_changes(one_worker: dict[str, np.ndarray],
                                                                 tmp_path: Path) -> None:
    killed: list[int] = []

    def killer() -> None:
        # a worker of this process's Ray while it runs a scene (Ray titles it after the task)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            busy = [p for p in descendants(os.getpid()) if cmdline(p).startswith("ray::_scene_job")]
            if busy:
                time.sleep(0.5)
                os.kill(busy[0], signal.SIGKILL)
                killed.append(busy[0])
                return
            time.sleep(0.05)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    out = tmp_path / "data.npz"
    generate(SCENES, CALLS, SEED, 2, out, progress=False)
    thread.join(timeout=5)
    assert killed, "no worker was found to kill"
    _assert_same(one_worker, _arrays(out))


def test_a_failed_calls_aftermath_is_kept_or_undone_as_asked() -> None:
    """Scene 0's first call collides. Undone (``keep_failed=0``), the second call starts from the first one's state:
    the same proprioception. Kept (``keep_failed=1``), it starts where the collision left the robot."""
    from ctm_mcp.ctm.training.datagen import generate_scene

    undone, kept = (generate_scene(0, 2, SEED, keep_failed=p) for p in (0.0, 1.0))
    assert [e.reason for e in undone.examples[:1]] == [e.reason for e in kept.examples[:1]] == ["collision"]
    np.testing.assert_array_equal(undone.examples[0].proprio, kept.examples[0].proprio)
    np.testing.assert_array_equal(undone.examples[1].proprio, undone.examples[0].proprio)
    assert np.abs(kept.examples[1].proprio - kept.examples[0].proprio).max() > 0.1


def test_scene_ids_regenerate_exactly_those_scenes(one_worker: dict[str, np.ndarray], tmp_path: Path) -> None:
    """``--scene-ids`` (a weights file's validation scenes, say) gives those scenes' rows of the full run, bit for
    bit, whatever order they are named in."""
    out = tmp_path / "some.npz"
    summary = generate(0, CALLS, SEED, 2, out, progress=False, scene_ids=[2, 0])
    assert summary["scene_ids"] == [0, 2] and summary["scenes"] == 2 and "first_scene" not in summary
    keep = np.isin(one_worker["scene_id"], [0, 2])
    _assert_same({k: v[keep] for k, v in one_worker.items()}, _arrays(out))


@pytest.mark.parametrize("bad", ["", "1,x", "-1", " , "])
def test_a_bad_scene_id_list_is_one_clear_error(bad: str, capsys: pytest.CaptureFixture[str],
                                                tmp_path: Path) -> None:
    from ctm_mcp.ctm.training.datagen import main

    with pytest.raises(SystemExit) as exc:
        main(["--out", str(tmp_path / "x.npz"), "--scene-ids", bad])
    assert exc.value.code == 2 and "--scene-ids" in capsys.readouterr().err
