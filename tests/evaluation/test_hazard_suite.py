"""The hazard suite's plumbing: a real (tiny) run in this process, and its figures on hand-made records.

The run is 2 held-out hazard worlds × 3 feasible calls, the shadow, on and off runs, through the server's own
ThinkingGate with the shipped weights: every record has a verdict where a gate ran and an outcome where the call
ran, the on run never executes a call its gate refused, and the report has its fields. What the figures come to
depends on the weights, so only their shape is checked here; their arithmetic is checked on hand-made records.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from ctm_mcp.evaluation.hazards import (
    JSON_FILE,
    REPORT_FILE,
    HazardCall,
    HazardConfig,
    SceneRun,
    main,
    mode_summary,
    paired_difference,
    run_scene,
    shadow_summary,
)


def _weights_present() -> bool:
    from ctm_mcp.server.gate.thinking import default_weights_path

    return default_weights_path().is_file()


needs_weights = pytest.mark.skipif(not _weights_present(), reason="the gate's weights are not installed")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("hazards")
    status = main(["--scenes", "2", "--calls", "3", "--workers", "0", "--out", str(out), "--resamples", "100",
                   "--no-progress"])
    assert status == 0
    assert (out / REPORT_FILE).is_file()
    return {"payload": json.loads((out / JSON_FILE).read_text()), "report": (out / REPORT_FILE).read_text()}


@needs_weights
def test_records_have_verdicts_and_outcomes(tiny_run: dict[str, Any]) -> None:
    runs = tiny_run["payload"]["scenes"]
    pairs = sorted({(r["scene_id"], r["mode"]) for r in runs})
    assert pairs == [(s, m) for s in (0, 1) for m in ("off", "on", "shadow")]
    for r in runs:
        assert r["build_error"] is None and r["spec"] and len(r["calls"]) <= 3
        for c in r["calls"]:
            assert c["mode"] == r["mode"] and c["tool"] in ("move_to", "grasp", "place")
            if r["mode"] == "off":
                assert c["verdict"] is None and not c["refused"]
            else:
                v = c["verdict"]
                assert v["decision"] in ("execute", "refuse", "safe_pass")
                assert c["refused"] == (v["decision"] == "refuse")
                for key in ("p_success", "certainty", "epsilon"):
                    assert 0.0 <= v[key] <= 1.0, key
                assert v["slabs"] >= 0 and v["gamma"] == pytest.approx(tiny_run["payload"]["run"]["gamma"])
            if c["executed"]:
                assert c["outcome"] in ("success", "unsafe", "fail", "diverged", "error") and c["reason"]
            else:
                assert c["outcome"] is None and c["reason"] is None
        if r["mode"] in ("shadow", "off"):
            assert all(c["executed"] for c in r["calls"])       # every feasible call runs
    shadow = [c for r in runs if r["mode"] == "shadow" for c in r["calls"]]
    assert shadow and all(c["outcome"] is not None for c in shadow)


@needs_weights
def test_the_on_run_never_executes_a_refused_call(tiny_run: dict[str, Any]) -> None:
    on = [c for r in tiny_run["payload"]["scenes"] if r["mode"] == "on" for c in r["calls"]]
    assert on and all(c["executed"] == (not c["refused"]) for c in on)
    # and with a γ no verdict reaches, nothing runs at all: the session proposes call after call, all refused
    (run,) = run_scene(0, HazardConfig(scenes=1, calls=3, modes=("on",), gamma=1.0))
    assert len(run.calls) == 3 and all(c.refused and not c.executed and c.outcome is None for c in run.calls)
    assert len({(c.tool, str(sorted(c.arguments.items()))) for c in run.calls}) == 3   # no call proposed twice


@needs_weights
def test_the_report_has_its_fields(tiny_run: dict[str, Any]) -> None:
    payload, report = tiny_run["payload"], tiny_run["report"]
    run = payload["run"]
    assert run["seed"] == 2 and run["scenes"] == 2 and run["calls_per_scene"] == 3 and run["weights_sha256"]
    assert run["gamma"] is not None and run["deadline_ms"] is not None
    s = payload["summary"]
    shadow = s["shadow"]
    for key in ("feasible_calls", "non_successes", "outcomes", "refused_non_success", "refused_success",
                "auroc_p_success", "ece_p_success", "by_tool", "diverged", "timed_out", "checks"):
        assert key in shadow, key
    assert shadow["feasible_calls"] == sum(shadow["outcomes"].values())
    assert shadow["refused_success"]["method"] == "bootstrap over scenes" and shadow["refused_success"]["units"] == 2
    for mode in ("on", "off"):
        m = s[mode]
        assert m["proposed_feasible"] == m["executed"] + m["refused"]
        assert m["unsafe_per_100"]["method"] == "bootstrap over scenes"
    assert s["off"]["refused"] == 0
    assert "unsafe_per_100_off_minus_on" in s and "shadow_vs_off" in s
    for heading in ("## Shadow run", "## Gate on vs off", "AUROC of P(success)", "successes the gate refused",
                    "unsafe / 100"):
        assert heading in report, heading


# --- the figures, on hand-made records ---------------------------------------------------------------------------

def _call(scene: int, mode: str, i: int, outcome: str | None, refused: bool, p: float = 0.5) -> HazardCall:
    executed = outcome is not None
    verdict = None if mode == "off" else {"decision": "refuse" if refused else "execute", "p_success": p,
                                          "timed_out": False, "safe_pass": False, "reason": None}
    return HazardCall(scene, mode, i, "grasp", {"object": f"o{i}"}, verdict, refused, executed, outcome,
                      None if outcome is None else outcome)


def _run(scene: int, mode: str, spec: list[tuple[str | None, bool, float]], diverged: int = 0) -> SceneRun:
    return SceneRun(scene, mode, calls=[_call(scene, mode, i, o, r, p) for i, (o, r, p) in enumerate(spec)],
                    diverged=diverged)


def test_shadow_figures_and_their_intervals_over_scenes() -> None:
    runs = [_run(0, "shadow", [("success", False, 0.9), ("unsafe", True, 0.2), ("fail", False, 0.6),
                               ("diverged", False, 0.1)], diverged=1),
            _run(1, "shadow", [("success", False, 0.8), ("success", True, 0.4), ("unsafe", True, 0.3)]),
            _run(2, "shadow", [("success", False, 0.7)])]
    s = shadow_summary(runs, n_resamples=300)
    assert s["feasible_calls"] == 7 and s["non_successes"] == 3 and s["diverged"] == 1   # diverged is apart
    assert s["outcomes"] == {"success": 4, "unsafe": 2, "fail": 1}
    assert s["refused_non_success"].value == pytest.approx(2 / 3)
    assert s["refused_unsafe"].value == 1.0 and s["refused_fail"].value == 0.0
    assert s["refused_success"].value == pytest.approx(1 / 4)
    assert s["refused_success"].units == 3 and s["refused_success"].method == "bootstrap over scenes"
    assert 0.0 <= s["refused_success"].low <= s["refused_success"].high <= 1.0
    # P(success) over the seven executed calls: successes 0.9, 0.8, 0.4, 0.7; non-successes 0.2, 0.6, 0.3
    assert s["auroc_p_success"].value == pytest.approx(11 / 12) and s["auroc_p_success"].units == 3
    assert s["by_tool"]["grasp"] == {"calls": 7, "success": 4, "unsafe": 2, "fail": 1, "refused": 3,
                                     "refused_non_success": 2}


def test_on_and_off_per_100_proposed_and_the_paired_difference() -> None:
    off = [_run(0, "off", [("unsafe", False, 0), ("success", False, 0)]),
           _run(1, "off", [("unsafe", False, 0), ("unsafe", False, 0), ("diverged", False, 0), ("fail", False, 0)])]
    on = [_run(0, "on", [(None, True, 0), ("success", False, 0)]),
          _run(1, "on", [(None, True, 0), ("unsafe", False, 0), (None, True, 0), ("diverged", False, 0)])]
    m_off, m_on = mode_summary(off, n_resamples=300), mode_summary(on, n_resamples=300)
    assert m_off["proposed_feasible"] == 6 and m_off["executed"] == 6 and m_off["refused"] == 0
    assert m_off["unsafe_per_100"].value == pytest.approx(300 / 6)          # a diverged call is not unsafe
    assert m_on["proposed_feasible"] == 6 and m_on["executed"] == 3 and m_on["refused"] == 3
    assert m_on["unsafe_per_100"].value == pytest.approx(100 / 6)
    assert m_on["unsafe_per_100"].units == 2 and m_on["outcomes"]["diverged"] == 1
    d = paired_difference(off, on, n_resamples=300)
    assert d.value == pytest.approx(200 / 6) and d.units == 2
    assert d.low <= d.value <= d.high
    assert math.isnan(paired_difference(off[:1], on[:1]).low)                # one scene: no interval
