"""Fixtures shared across the test folders, and the rule that keeps the tests that start Ray on one worker.

The default suite runs on pytest-xdist workers (``-n auto --dist loadgroup`` in pyproject's addopts), a module
at a time: each module's tests form one xdist group, run in order on one worker, because many share a
module-scoped server or robot and some read what the module's earlier tests left in its log. Two local Rays on
one machine both claim Ray's fixed dashboard-agent port, so every test that starts one (through the ``local_ray``
fixture, or marked ``ray`` because the code it runs starts one) goes in one group of its own, whatever its module.
Under xdist a test outside that group that starts a local Ray fails at once and says why, instead of racing
another worker for the port.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest

#: The xdist group of the tests that start a local Ray.
RAY_GROUP = "ray"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "ray: the test starts a local Ray (run on one xdist worker with the others)")


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        ray = "local_ray" in getattr(item, "fixturenames", ()) or item.get_closest_marker("ray") is not None
        item.add_marker(pytest.mark.xdist_group(RAY_GROUP if ray else item.nodeid.split("::")[0]))


@pytest.fixture(autouse=True)
def _ray_only_in_its_group(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """Under xdist, a local Ray started by a test outside the Ray group is an error (see the module docstring)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        return
    if any(m.kwargs.get("name", m.args[0] if m.args else None) == RAY_GROUP
           for m in request.node.iter_markers("xdist_group")):
        return
    import ctm_mcp.cluster as cluster

    def refuse(address: str | None = None, num_cpus: int | None = None) -> None:
        if address:
            return real(address, num_cpus)
        pytest.fail(f"{request.node.nodeid} starts a local Ray: mark it with @pytest.mark.ray (tests/conftest.py)")

    real = cluster.init_ray
    monkeypatch.setattr(cluster, "init_ray", refuse)


@pytest.fixture(scope="module")
def local_ray() -> Iterator[Any]:
    """One local Ray (two CPUs, whatever the machine) for a module's runs, which use it and leave it up (each run
    would otherwise start and stop its own: seconds each). A Ray already connected is used and left as it is."""
    import ray

    from ctm_mcp.cluster import init_ray, shutdown_ray

    if ray.is_initialized():
        yield ray
        return
    init_ray(num_cpus=2)
    yield ray
    shutdown_ray()
