"""The rule of ``tests/conftest.py``: under xdist, each module's tests run together on one worker, and a local Ray
is started only by the tests of the Ray group."""

from __future__ import annotations

import os

import pytest


def test_every_test_is_in_its_modules_group(request: pytest.FixtureRequest) -> None:
    groups = [m.args[0] if m.args else m.kwargs["name"] for m in request.node.iter_markers("xdist_group")]
    assert groups == ["tests/test_xdist_groups.py"]


@pytest.mark.skipif("PYTEST_XDIST_WORKER" not in os.environ, reason="the rule holds under xdist only")
def test_a_local_ray_outside_the_ray_group_is_refused() -> None:
    from ctm_mcp.cluster import ray_session

    with pytest.raises(pytest.fail.Exception, match="starts a local Ray: mark it with @pytest.mark.ray"):
        with ray_session():
            pass
