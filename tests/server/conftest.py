"""Fixtures of the server tests (the harness itself is ``server_harness.py``)."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

# A shell that starts the tests in the background without job control (``cmd &``) makes them ignore SIGINT, and an
# ignored signal stays ignored across fork and exec: the servers these tests start and then interrupt would never
# see the SIGINT. A handled signal goes back to its default in a child, so handle it here.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="module")
def module_dir(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Path:
    """A temporary directory shared by one test module (its servers' logs and stderr)."""
    return tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
