"""Ray for the work that outgrows one machine: the gate's data generation and the SayCan evaluation.

There is one code path whatever the number of workers. :func:`ray_session` connects this process to Ray for the
length of a ``with`` block:

* already connected (a test fixture, a notebook that called :func:`init_ray`): that connection is used and left up;
* ``address`` given (``--ray-address HEAD:6379``): it joins that cluster (``ray start --head`` on one machine,
  ``ray start --address HEAD:6379`` on the others) and disconnects at the end;
* otherwise it starts a fresh local Ray (``address="local"``: never a cluster someone else started on this machine),
  one CPU per core, without the dashboard and without usage statistics, and shuts it down at the end. It needs no
  network beyond loopback.

Every task and actor runs with :func:`runtime_env` (``MUJOCO_GL``, ``egl`` unless the driver set another) and one CPU;
:func:`worker_count` is how many run at once: one per CPU of the cluster, capped by ``--workers``. A worker process
that dies is rerun by Ray up to :data:`MAX_RETRIES` times; the callers say what happens after that.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

#: How many times Ray reruns a task, or restarts an actor and reruns its call, after its worker process died.
MAX_RETRIES = 3


def worker_env_vars() -> dict[str, str]:
    """The environment every Ray worker gets: headless MuJoCo rendering (EGL, or what the driver's MUJOCO_GL says)."""
    return {"MUJOCO_GL": os.environ.get("MUJOCO_GL") or "egl"}


def runtime_env() -> dict[str, Any]:
    """The ``runtime_env`` of every task and actor this project starts."""
    return {"env_vars": worker_env_vars()}


#: The process's SIGINT/SIGTERM handlers before ``ray.init`` replaced them, put back by :func:`shutdown_ray`.
_saved_handlers: dict[int, Any] = {}


def init_ray(address: str | None = None, num_cpus: int | None = None) -> None:
    """Connect to the cluster at ``address``, or start a local Ray (``num_cpus``, default one per core), quietly."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    # ray.init installs its own SIGTERM handler (exit status 15) and keeps it after ray.shutdown; the session
    # log's handlers, installed later by a server in this process, would chain to it.
    if threading.current_thread() is threading.main_thread():
        _saved_handlers.update({s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)})

    options: dict[str, Any] = {"include_dashboard": False, "logging_level": logging.ERROR,
                               "runtime_env": runtime_env()}
    if address:
        ray.init(address=address, **options)
    else:
        ray.init(address="local", num_cpus=num_cpus, **options)


@contextlib.contextmanager
def ray_session(address: str | None = None) -> Iterator[bool]:
    """Ray for the block (see the module docstring); yields whether this call connected (and so disconnects)."""
    import ray

    if ray.is_initialized():
        yield False
        return
    init_ray(address)
    try:
        yield True
    finally:
        shutdown_ray()


def shutdown_ray() -> None:
    """Disconnect (stopping a local Ray we started) and put back the signal handlers ``ray.init`` replaced."""
    import ray

    ray.shutdown()
    if threading.current_thread() is threading.main_thread():
        for sig, handler in _saved_handlers.items():
            if handler is not None:
                signal.signal(sig, handler)
    _saved_handlers.clear()


def cluster_cpus() -> int:
    """The CPUs of the connected cluster (at least 1)."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def worker_count(requested: int | None, jobs: int) -> int:
    """Workers to run at once: one per CPU of the cluster, at most ``requested`` (when given) and at most ``jobs``."""
    n = cluster_cpus()
    if requested is not None:
        n = min(n, max(1, requested))
    return max(1, min(n, jobs))


__all__ = ["MAX_RETRIES", "worker_env_vars", "runtime_env", "init_ray", "shutdown_ray", "ray_session",
           "cluster_cpus", "worker_count"]
