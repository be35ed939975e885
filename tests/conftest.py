"""Fixtures shared across the test folders."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest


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
