"""The architecture's figures (``bench/architecture.py``, read from the source with ``ast``) stay where the redesign
put them: no import circle, one file that spells out the motion tools (the vocabulary), no comparison on a motion
tool's name outside the registry, the layer rules kept, no module past the line budget. And the thinking layer's
runtime loads none of its training code."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: The longest a module may grow (the longest was 1196 lines before the redesign).
MAX_MODULE_LINES = 800


@pytest.fixture(scope="module")
def figures():
    spec = importlib.util.spec_from_file_location("architecture_figures", ROOT / "bench" / "architecture.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules[spec.name] = module          # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module.figures(ROOT)


def test_no_import_circles(figures):
    assert figures.circles == []


def test_only_the_vocabulary_spells_out_the_motion_tools(figures):
    assert figures.files_naming_motion_tools == ["ctm_mcp.schemas.vocabulary"]


def test_no_motion_tool_name_is_compared_outside_the_registry(figures):
    assert figures.motion_tool_comparisons == []


def test_the_layer_rules_hold(figures):
    assert figures.layer_violations == []


def test_the_longest_module_is_within_the_budget(figures):
    name, lines = figures.longest
    assert name.startswith("ctm_mcp.") and 0 < lines <= MAX_MODULE_LINES, figures.longest


def test_the_runtime_gate_loads_no_training_code():
    code = ("import sys; from ctm_mcp.ctm import CTMGate; import ctm_mcp.server.gate.thinking; "
            "print(sorted(m for m in sys.modules if m.startswith(('ctm_mcp.ctm.training', 'ctm_mcp.evaluation'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_the_registry_is_the_vocabulary():
    from ctm_mcp.robot.tools import REGISTRY
    from ctm_mcp.schemas import tools as T
    from ctm_mcp.schemas.vocabulary import MOTION_TOOLS

    assert tuple(REGISTRY) == MOTION_TOOLS
    for name, tool in REGISTRY.items():
        assert tool.name == name and tool.args_model is T.TOOL_ARGS[name]
        assert tool.subject in tool.args_model.model_fields
