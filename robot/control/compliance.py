"""Compliance filter on the torque command."""

from __future__ import annotations

import numpy as np


class ComplianceFilter:
    """τ_f[k] = (1/N) Σ_{i<N} τ[k−i]  +  κ (τ[k] − τ[k−1])

    A moving average over the last N commands softens the step-to-step chatter of the QP; the forward-difference
    term gives back part of the phase the average costs, so the loop keeps its damping. Holds its history so that
    snapshots can save and restore it.

    The filter is linear in the last N + 1 commands (τ[k−N] only for N = 1, through the lead term), so one step is
    a ring buffer of those commands and one weighted sum over it: the weights of each position of the newest entry
    are computed once. The sum is formed afresh each step (nothing accumulates), and the output depends on the
    ring and its position alone, so a restored filter repeats the original bit for bit.
    """

    def __init__(self, n_joints: int, window: int = 4, lead_gain: float = 0.5) -> None:
        if window < 1:
            raise ValueError("window must be at least 1")
        self.window = window
        self.lead_gain = lead_gain
        size = window + 1
        self._ring = np.zeros((size, n_joints))
        self._index = 0          # the ring position of the newest command
        self._primed = False
        # _weights[k]: the weight of each ring position when the newest command sits at position k.
        self._weights = np.zeros((size, size))
        for k in range(size):
            for i in range(window):
                self._weights[k, (k - i) % size] += 1.0 / window
            self._weights[k, k] += lead_gain
            self._weights[k, (k - 1) % size] -= lead_gain

    @property
    def history(self) -> np.ndarray:
        """The last N commands, oldest first."""
        size = self.window + 1
        return self._ring[[(self._index - i) % size for i in range(self.window - 1, -1, -1)]]

    def reset(self, tau: np.ndarray | None = None) -> None:
        self._ring[:] = 0.0 if tau is None else tau
        self._primed = tau is not None

    def __call__(self, tau: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The filtered command for ``tau`` (written into ``out`` when given: the control loop allocates nothing)."""
        if not self._primed:
            self.reset(tau)
        k = self._index + 1
        if k == len(self._ring):
            k = 0
        self._index = k
        self._ring[k] = tau
        if out is None:
            return self._weights[k] @ self._ring
        np.dot(self._weights[k], self._ring, out=out)
        return out

    def state(self) -> tuple[np.ndarray, int, bool]:
        return self._ring.copy(), self._index, self._primed

    def set_state(self, state: tuple[np.ndarray, int, bool]) -> None:
        ring, self._index, self._primed = state
        self._ring[:] = ring
