"""Geodesic distances in an episode's room: shortest paths for the agent's disc around the objects.

Dijkstra on a 10 cm grid with 16 neighbours (straight, diagonal and knight moves: within 2.7 % of
the Euclidean length in any direction) over the cells where the agent fits.

- ``DistanceField(episode, target)``: path length from anywhere to ``target``'s centre, its own
  disc counted as free, so ``surface(x, z)`` is the path length to its surface (the navigation
  error, and the expert's cost-to-go).
- ``shortest_path_length(episode, start)``: the length of the shortest path that comes within
  ``SUCCESS_DISTANCE`` of every goal in turn (SPL's reference length).
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from freqcache_nav.task import AGENT_RADIUS, OBJECT_RADIUS, SUCCESS_DISTANCE, Episode, NavObject

CELL = 0.1  # metres
_MOVES = [(di, dj) for di in range(-2, 3) for dj in range(-2, 3) if (di, dj) != (0, 0) and math.gcd(di, dj) == 1]


def grid_shape(episode: Episode) -> tuple[int, int]:
    return math.ceil(episode.width / CELL) + 1, math.ceil(episode.depth / CELL) + 1


def grid_points(episode: Episode) -> tuple[np.ndarray, np.ndarray]:
    nx, nz = grid_shape(episode)
    return np.meshgrid(np.arange(nx) * CELL, np.arange(nz) * CELL, indexing="ij")


def free_cells(episode: Episode, passable: NavObject | None = None) -> np.ndarray:
    """Cells where the agent's disc fits inside the room and clear of every object but
    ``passable``."""
    x, z = grid_points(episode)
    free = (x >= AGENT_RADIUS) & (x <= episode.width - AGENT_RADIUS)
    free &= (z >= AGENT_RADIUS) & (z <= episode.depth - AGENT_RADIUS)
    for obj in episode.objects:
        if obj is not passable:
            free &= np.hypot(x - obj.x, z - obj.z) >= AGENT_RADIUS + OBJECT_RADIUS
    return free


def dijkstra(free: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Path lengths over ``free`` cells from sources with the given ``initial`` costs (``inf``:
    not a source)."""
    nx, nz = free.shape
    best = np.where(free, initial, np.inf).tolist()
    passable = free.tolist()
    steps = [(di, dj, CELL * math.hypot(di, dj)) for di, dj in _MOVES]
    queue = [(best[i][j], i, j) for i, j in zip(*np.nonzero(np.isfinite(np.array(best))), strict=True)]
    heapq.heapify(queue)
    while queue:
        d, i, j = heapq.heappop(queue)
        if d > best[i][j]:
            continue
        for di, dj, length in steps:
            a, b = i + di, j + dj
            if 0 <= a < nx and 0 <= b < nz and passable[a][b] and d + length < best[a][b]:
                best[a][b] = d + length
                heapq.heappush(queue, (d + length, a, b))
    return np.array(best)


def _lookup(grid: np.ndarray, free: np.ndarray, x: float, z: float) -> float:
    """The value at (x, z): the best of the surrounding free cells plus the straight step to it.
    The four cells around the point first; where none is free (MiniWorld lets the agent a few
    cm closer to an object or a wall than this grid's discs do), the cells up to 3 away."""
    i, j = x / CELL, z / CELL
    for reach in (1, 2, 3):
        best = math.inf
        for a in range(math.ceil(i) - reach, math.floor(i) + reach + 1):
            for b in range(math.ceil(j) - reach, math.floor(j) + reach + 1):
                if 0 <= a < grid.shape[0] and 0 <= b < grid.shape[1] and free[a, b]:
                    best = min(best, float(grid[a, b]) + math.hypot(x - a * CELL, z - b * CELL))
        if math.isfinite(best):
            return best
    return best


class DistanceField:
    """Path length from any free point of the room to ``target``'s centre (``inf`` where the
    agent does not fit or cannot get there)."""

    def __init__(self, episode: Episode, target: NavObject) -> None:
        self.target = target
        self.free = free_cells(episode, passable=target)
        source = np.full(self.free.shape, np.inf)
        source[round(target.x / CELL), round(target.z / CELL)] = 0.0
        self.distance = dijkstra(self.free, source)

    def centre(self, x: float, z: float) -> float:
        return _lookup(self.distance, self.free, x, z)

    def surface(self, x: float, z: float) -> float:
        return max(0.0, self.centre(x, z) - OBJECT_RADIUS)

    def region(self) -> np.ndarray:
        """Cells within ``SUCCESS_DISTANCE`` (path length) of the target's surface."""
        return self.distance - OBJECT_RADIUS <= SUCCESS_DISTANCE


def shortest_path_length(episode: Episode, start: tuple[float, float], fields: list[DistanceField]) -> float:
    """Shortest path from ``start`` that enters each goal's success region in turn (``fields``:
    one per goal, in order)."""
    free = free_cells(episode)
    x, z = grid_points(episode)
    initial = np.hypot(x - start[0], z - start[1])
    initial = np.where(initial <= 1.5 * CELL, initial, np.inf)  # the cells next to the start
    reached = dijkstra(free, initial)
    for k, field in enumerate(fields):
        reached = np.where(field.region() & free, reached, np.inf)
        if k + 1 < len(fields):
            reached = dijkstra(free, reached)
    return float(reached.min())
