"""The signed distance from a point to the convex hull of a few points: how far the CoM's ground projection lies
inside the support polygon of the soles in contact (:meth:`~.balance.StandingBalance.support_polygon_margin`)."""

from __future__ import annotations

import math

import numpy as np


def hull_margin(points: np.ndarray, p: np.ndarray) -> float:
    """Signed distance from p to the boundary of the convex hull of ``points`` (positive inside; outside, the
    largest excess over an edge's line): the hull by Andrew's monotone chain, for the few corners of two soles
    (SciPy's Qhull took a millisecond for eight points)."""
    pts = sorted(set(map(tuple, np.asarray(points, dtype=float).tolist())))
    if len(pts) < 3:
        return float("-inf")

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list[tuple] = []
    for q in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    hull = lower[:-1] + upper[:-1]          # counter-clockwise
    px, py = float(p[0]), float(p[1])
    worst = -math.inf
    for (ax, ay), (bx, by) in zip(hull, hull[1:] + hull[:1]):
        dx, dy = bx - ax, by - ay
        length = math.hypot(dx, dy)
        # the outward normal of a counter-clockwise edge is (dy, -dx) / length
        worst = max(worst, ((px - ax) * dy - (py - ay) * dx) / length)
    return float(-worst)


__all__ = ["hull_margin"]
