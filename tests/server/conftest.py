"""Fixtures of the server tests (the harness itself is ``server_harness.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def module_dir(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Path:
    """A temporary directory shared by one test module (its servers' logs and stderr)."""
    return tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
