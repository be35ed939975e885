"""Callbacks due every so often in simulated time while a body steps (the telemetry's joint states and snapshots),
shared by the planar :class:`~.sim.Simulation` and the floating :class:`~.humanoid.FloatingRobot`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


class Observers:
    """The observers of one body. ``next_s`` is the earliest time any is due, so a step loop pays one comparison
    while none is (they fire at tens of Hz, the loop runs at 500)."""

    __slots__ = ("_entries", "next_s")

    def __init__(self) -> None:
        self._entries: list[list[Any]] = []    # [period_s, next_time_s, fn]
        self.next_s = float("inf")

    def add(self, period_s: float, fn: Callable[[Any], None], now_s: float) -> None:
        """Call ``fn(body)`` every ``period_s`` from ``now_s`` on."""
        self._entries.append([period_s, now_s, fn])
        self.next_s = min(self.next_s, now_s)

    def run(self, body: Any, now_s: float) -> None:
        """Call the observers that are due (each at most once), and note when the next one is."""
        for obs in self._entries:
            if now_s >= obs[1]:
                obs[1] += obs[0]
                if obs[1] < now_s:
                    obs[1] = now_s + obs[0]
                obs[2](body)
        self._update()

    def rewind(self, now_s: float) -> None:
        """Time went back (a restore): an observer due later than one period from now would stay silent until time
        caught up."""
        for obs in self._entries:
            obs[1] = min(obs[1], now_s + obs[0])
        self._update()

    def _update(self) -> None:
        self.next_s = min((obs[1] for obs in self._entries), default=float("inf"))


__all__ = ["Observers"]
