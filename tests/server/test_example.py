"""``examples/coke_task.py`` runs as documented: it starts the server over stdio and brings the user the coke."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from server_harness import server_env

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "coke_task.py"


def test_coke_task_example(tmp_path: Path):
    p = subprocess.run([sys.executable, str(EXAMPLE), "--log-dir", str(tmp_path)], capture_output=True, text=True,
                       timeout=300, env=server_env(), stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stdout + p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].startswith("connected: 10 tools")
    for step in ("query_scene:", "move_to {'target': 'table'}: move_to: reached",
                 "grasp {'object': 'coke'}: grasp: grasped", "move_to {'target': 'user'}: move_to: reached",
                 "place {'location': 'user'}: place: placed", "done: the coke is on the user"):
        assert any(line.startswith(step) for line in lines), step
    assert len(list(tmp_path.glob("session-*.mcap"))) == 1
