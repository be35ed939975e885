"""SIGINT and SIGTERM finalise the session log first: :func:`install_signal_handlers` (the CLI calls it; importing
this module installs nothing). The public name is re-exported by :mod:`ctm_mcp.server.mcap_log`.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from ctm_mcp.server.log_writer import SessionLog


def install_signal_handlers(
    log: SessionLog,
    signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
    *,
    default_action: Literal["kill", "exit"] = "kill",
) -> Callable[[], None]:
    """Make SIGINT and SIGTERM finalise ``log`` first (everything queued is written), then let the signal do what
    it would have done.

    Call it from the main thread (Python's rule for ``signal.signal``) before starting the event loop; only the CLI
    should (importing this module installs nothing). On a signal the handler closes the log, then:

    * if the signal had a Python handler before (SIGINT's default raises ``KeyboardInterrupt``, which asyncio and
      anyio unwind normally, ``finally`` blocks included), it calls that handler;
    * if it had the OS default (SIGTERM): ``default_action="kill"`` restores the default and re-sends the signal,
      so the process dies by it as it would have (exit status -15 / 143), without running ``finally`` blocks or
      atexit; ``"exit"`` raises ``SystemExit(128 + signum)`` instead (note: raised inside an anyio task group it
      arrives wrapped in a ``BaseExceptionGroup``);
    * signals that were ignored stay ignored (not installed).

    If the signal lands while the main thread is inside a log call (the event loop logging a call), handling waits
    for the end of that call. A server that later installs its own handlers for these signals (uvicorn does)
    replaces these: then close the log in a ``finally`` after the server returns. Returns a function restoring the
    previous handlers.
    """
    if default_action not in ("kill", "exit"):
        raise ValueError("default_action must be 'kill' or 'exit'")
    previous: dict[int, Any] = {}

    def finish(signum: int, frame: Any) -> None:
        log.close()
        prev = previous.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif default_action == "exit":
            raise SystemExit(128 + int(signum))
        else:
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)

    def handler(signum: int, frame: Any) -> None:
        if log._depth() > 0:  # the main thread was inside a log call: finish at its end
            log._deferred = lambda: finish(signum, frame)
            return
        finish(signum, frame)

    for sig in signals:
        prev = signal.getsignal(sig)
        if prev == signal.SIG_IGN:
            continue
        previous[sig] = prev
        signal.signal(sig, handler)

    def uninstall() -> None:
        for sig, prev in previous.items():
            try:
                signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
            except (ValueError, OSError, TypeError):
                pass

    return uninstall


__all__ = ["install_signal_handlers"]
