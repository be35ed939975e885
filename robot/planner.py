"""Base path planning on a floor grid: furniture footprints grown by the robot's radius, A*, line-of-sight smoothing."""

from __future__ import annotations

import copy
import heapq
import math
from dataclasses import dataclass

import numpy as np

from .catalog import LOCATIONS
from .kitchen import ROOM_CENTER_M, ROOM_HALF_EXTENT_M, surface_frame

# The standing G1 with arms at its sides fits in a 0.30 m circle around the pelvis (shoulders 0.2 m, hands 0.25 m).
ROBOT_RADIUS_M = 0.30
GRID_RESOLUTION_M = 0.05


@dataclass(frozen=True)
class Footprint:
    """An axis-aligned rectangle on the floor that the base must keep out of."""

    name: str
    center_xy: tuple[float, float]
    half_xy: tuple[float, float]


def furniture_footprints() -> list[Footprint]:
    """The floor area of each location's furniture (the same numbers :mod:`.kitchen` builds the geoms from)."""
    prints = []
    for loc in LOCATIONS.values():
        prints.append(Footprint(loc.name, loc.center_xy_m, loc.half_extents_m))
        if loc.name == "user":
            _, inward, _, _ = surface_frame(loc)
            op = np.array(loc.center_xy_m) + inward * (max(loc.half_extents_m) + 0.35)
            prints.append(Footprint("operator", (float(op[0]), float(op[1])), (0.2, 0.2)))
    return prints


class FloorMap:
    """Free space for the base centre: the room minus the walls and the furniture, both grown by the robot radius."""

    def __init__(self, robot_radius_m: float = ROBOT_RADIUS_M, resolution_m: float = GRID_RESOLUTION_M) -> None:
        self.radius = robot_radius_m
        self.res = resolution_m
        cx, cy = ROOM_CENTER_M
        hx, hy = ROOM_HALF_EXTENT_M
        self.origin = np.array([cx - hx, cy - hy])
        self.shape = (int(round(2 * hx / resolution_m)) + 1, int(round(2 * hy / resolution_m)) + 1)
        xs = self.origin[0] + np.arange(self.shape[0]) * resolution_m
        ys = self.origin[1] + np.arange(self.shape[1]) * resolution_m
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        blocked = (np.abs(X - cx) > hx - robot_radius_m) | (np.abs(Y - cy) > hy - robot_radius_m)
        for fp in furniture_footprints():
            dx = np.maximum(np.abs(X - fp.center_xy[0]) - fp.half_xy[0], 0.0)
            dy = np.maximum(np.abs(Y - fp.center_xy[1]) - fp.half_xy[1], 0.0)
            blocked |= dx**2 + dy**2 < robot_radius_m**2
        self.blocked = blocked

    def with_obstacles(self, discs: list[tuple[np.ndarray, float]]) -> FloorMap:
        """A copy that also keeps the base clear of each disc on the floor (its centre and radius, grown by the robot
        radius): an object lying on the floor, which the legs would kick."""
        out = copy.copy(self)
        out.blocked = self.blocked.copy()
        for centre, radius in discs:
            reach = radius + self.radius
            lo = np.maximum(np.floor((np.asarray(centre) - reach - self.origin) / self.res).astype(int), 0)
            hi = np.minimum(np.ceil((np.asarray(centre) + reach - self.origin) / self.res).astype(int) + 1,
                            self.shape)
            if np.any(hi <= lo):
                continue
            xs = self.origin[0] + np.arange(lo[0], hi[0]) * self.res
            ys = self.origin[1] + np.arange(lo[1], hi[1]) * self.res
            X, Y = np.meshgrid(xs, ys, indexing="ij")
            out.blocked[lo[0]:hi[0], lo[1]:hi[1]] |= (X - centre[0]) ** 2 + (Y - centre[1]) ** 2 < reach**2
        return out

    def in_room(self, xy: np.ndarray) -> bool:
        cx, cy = ROOM_CENTER_M
        hx, hy = ROOM_HALF_EXTENT_M
        return abs(xy[0] - cx) < hx and abs(xy[1] - cy) < hy

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        i, j = np.round((np.asarray(xy) - self.origin) / self.res).astype(int)
        return int(np.clip(i, 0, self.shape[0] - 1)), int(np.clip(j, 0, self.shape[1] - 1))

    def point(self, cell: tuple[int, int]) -> np.ndarray:
        return self.origin + np.array(cell) * self.res

    def is_free(self, xy: np.ndarray) -> bool:
        return self.in_room(xy) and not self.blocked[self.cell(xy)]

    def segment_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / (self.res / 2))))
        return all(not self.blocked[self.cell(a + (b - a) * t)] for t in np.linspace(0.0, 1.0, n))

    def nearest_free(self, xy: np.ndarray) -> np.ndarray | None:
        free = np.argwhere(~self.blocked)
        if len(free) == 0:
            return None
        d = np.linalg.norm(self.origin + free * self.res - xy, axis=1)
        return self.point(tuple(free[int(np.argmin(d))]))

    def plan(self, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray] | None:
        """A collision-free polyline from ``start`` to ``goal`` (both must be free), or None if there is none."""
        s, g = self.cell(start), self.cell(goal)
        if self.blocked[s] or self.blocked[g]:
            return None
        if self.segment_free(start, goal):
            return [np.asarray(start, float), np.asarray(goal, float)]
        came: dict[tuple[int, int], tuple[int, int]] = {}
        cost = {s: 0.0}
        frontier = [(0.0, s)]
        steps = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
        while frontier:
            _, cur = heapq.heappop(frontier)
            if cur == g:
                break
            for di, dj, w in steps:
                nxt = (cur[0] + di, cur[1] + dj)
                if not (0 <= nxt[0] < self.shape[0] and 0 <= nxt[1] < self.shape[1]) or self.blocked[nxt]:
                    continue
                c = cost[cur] + w
                if c < cost.get(nxt, math.inf):
                    cost[nxt] = c
                    came[nxt] = cur
                    heapq.heappush(frontier, (c + math.hypot(g[0] - nxt[0], g[1] - nxt[1]), nxt))
        if g not in came:
            return None
        cells = [g]
        while cells[-1] != s:
            cells.append(came[cells[-1]])
        points = [np.asarray(start, float)] + [self.point(c) for c in reversed(cells[1:-1])] + [np.asarray(goal, float)]
        return self._shortcut(points)

    def _shortcut(self, points: list[np.ndarray]) -> list[np.ndarray]:
        """Drop every waypoint that a straight free segment can skip."""
        out = [points[0]]
        i = 0
        while i < len(points) - 1:
            j = len(points) - 1
            while j > i + 1 and not self.segment_free(points[i], points[j]):
                j -= 1
            out.append(points[j])
            i = j
        return out
