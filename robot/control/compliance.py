"""Compliance filter on the torque command."""

from __future__ import annotations

import numpy as np


class ComplianceFilter:
    """τ_f[k] = (1/N) Σ_{i<N} τ[k−i]  +  κ (τ[k] − τ[k−1])

    A moving average over the last N commands softens the step-to-step chatter of the QP; the forward-difference
    term gives back part of the phase the average costs, so the loop keeps its damping. Holds its history so that
    snapshots can save and restore it.
    """

    def __init__(self, n_joints: int, window: int = 4, lead_gain: float = 0.5) -> None:
        if window < 1:
            raise ValueError("window must be at least 1")
        self.window = window
        self.lead_gain = lead_gain
        self.history = np.zeros((window, n_joints))
        self._sum = np.zeros(n_joints)
        self._scratch = np.zeros(n_joints)
        self._index = 0
        self._primed = False

    def reset(self, tau: np.ndarray | None = None) -> None:
        self.history[:] = 0.0 if tau is None else tau
        self._sum[:] = self.history.sum(axis=0)
        self._primed = tau is not None

    def __call__(self, tau: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The filtered command for ``tau`` (written into ``out`` when given: the control loop allocates nothing)."""
        if not self._primed:
            self.reset(tau)
        if out is None:
            out = np.empty_like(self._sum)
        previous = self.history[(self._index - 1) % self.window]
        np.subtract(tau, previous, out=out)
        out *= self.lead_gain
        # A running sum: add the newest command, drop the oldest.
        newest = self.history[self._index]
        scratch = self._scratch
        np.subtract(tau, newest, out=scratch)
        self._sum += scratch
        newest[:] = tau
        self._index = (self._index + 1) % self.window
        np.divide(self._sum, self.window, out=scratch)
        out += scratch
        return out

    def state(self) -> tuple[np.ndarray, np.ndarray, int, bool]:
        # The running sum is saved, not recomputed: a restored run must repeat the original bit for bit.
        return self.history.copy(), self._sum.copy(), self._index, self._primed

    def set_state(self, state: tuple[np.ndarray, np.ndarray, int, bool]) -> None:
        self.history[:], self._sum[:], self._index, self._primed = state
