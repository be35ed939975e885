"""The one thread that owns the simulation: every robot call runs here, never on the event loop.

MuJoCo's offscreen (EGL) contexts belong to the thread that made them, and a motion steps the physics for seconds:
so all robot work goes through one dedicated thread, and the event loop stays free to answer ping, queries of
cached state and ``stop`` while a motion runs.

Cancellation: when the awaiting task is cancelled (the client sent ``notifications/cancelled``, or the server shuts
down), :meth:`RobotThread.run` calls ``on_cancel`` at once (the dispatcher passes ``robot.request_stop``, which is
thread-safe), then waits, shielded, until the job has really finished, so the simulation is never left
mid-motion with a second job about to start. A job still queued when its caller is cancelled never runs.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import anyio

T = TypeVar("T")


class RobotThread:
    """A single worker thread with an async front: ``await thread.run(fn, *args)``."""

    def __init__(self, name: str = "robot") -> None:
        self._executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self._ident: int | None = None
        self._executor.submit(self._remember_ident).result()

    def _remember_ident(self) -> None:
        self._ident = threading.get_ident()

    @property
    def is_current(self) -> bool:
        """Whether the caller is running on this thread."""
        return threading.get_ident() == self._ident

    def call(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn(*args)`` on the thread and block until it returns (for start-up and shutdown, not the loop)."""
        if self.is_current:
            return fn(*args)
        return self._executor.submit(fn, *args).result()

    async def run(self, fn: Callable[..., T], *args: Any, on_cancel: Callable[[], None] | None = None) -> T:
        """Run ``fn(*args)`` on the thread; see the module docstring for what a cancellation does."""
        future = self._executor.submit(fn, *args)
        try:
            return await asyncio.wrap_future(future)
        except anyio.get_cancelled_exc_class():
            if future.cancel():  # still queued: it never ran, nothing to stop
                raise
            if on_cancel is not None:
                on_cancel()
            with anyio.CancelScope(shield=True):
                try:
                    await asyncio.wrap_future(future)
                except Exception:
                    pass
            raise

    def shutdown(self, wait: bool = True) -> None:
        """Refuse new jobs; drop the queued ones; with ``wait``, let the running one finish."""
        self._executor.shutdown(wait=wait, cancel_futures=True)


__all__ = ["RobotThread"]
