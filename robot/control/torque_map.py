"""Torque mapper: joint torque to a motor PWM duty in [−1, 1]."""

from __future__ import annotations

import numpy as np


class TorqueMapper:
    """duty = sat(interp(τ / τ_max; breakpoints)) ∈ [−1, 1]

    A piecewise-linear map of the normalised torque, saturated at full duty. The default breakpoints are the
    identity on [−1, 1], i.e. the simulated motor is linear up to its rated torque; a motor with a dead band or a
    non-linear torque constant is modelled by other breakpoints (``torque_of`` inverts the map, for logging the
    torque the motor really applies).
    """

    def __init__(self, effort_limits: np.ndarray, breakpoints: tuple[tuple[float, float], ...] = ((-1.0, -1.0),
                                                                                             (1.0, 1.0))) -> None:
        self.tau_max = np.asarray(effort_limits, dtype=float)
        pts = sorted(breakpoints)
        self._x = np.array([p[0] for p in pts])
        self._y = np.array([p[1] for p in pts])
        if np.any(np.diff(self._y) <= 0):
            raise ValueError("torque-to-duty breakpoints must be strictly increasing")
        self._identity = bool(np.array_equal(self._x, self._y))
        self._inv_tau_max = 1.0 / self.tau_max

    def __call__(self, tau: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The duty for ``tau`` (written into ``out`` when given)."""
        x = np.multiply(tau, self._inv_tau_max, out=out)
        if not self._identity:
            x[:] = np.interp(x, self._x, self._y)
        return np.minimum(np.maximum(x, -1.0, out=x), 1.0, out=x)

    def torque_of(self, duty: np.ndarray) -> np.ndarray:
        return np.interp(duty, self._y, self._x) * self.tau_max

    def saturated(self, tau: np.ndarray) -> np.ndarray:
        """Which joints ask for more than their rated torque."""
        return np.abs(tau) > self.tau_max
