"""Uniform-grid spatial hashes: the replacement for highway-env's O(lanes) closest-lane
lookup and O(N^2) neighbour search.

* `PointGrid` indexes a static point set (the dense lane samples of a map) once; a query
  returns the indices of the points in the cells around a position, in O(1).
* `DynamicGrid` is rebuilt every step from the actors' positions (O(N)) and answers radius
  queries in O(k).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np


class PointGrid:
    """Static points bucketed into square cells of side `cell` metres."""

    def __init__(self, pts: np.ndarray, cell: float = 8.0):
        self.cell = float(cell)
        self.pts = np.asarray(pts, np.float64)
        ij = np.floor(self.pts / self.cell).astype(np.int64)
        buckets: dict[tuple[int, int], list[int]] = defaultdict(list)
        for n, (i, j) in enumerate(map(tuple, ij)):
            buckets[(i, j)].append(n)
        self._buckets = {k: np.asarray(v, np.int64) for k, v in buckets.items()}
        self._empty = np.zeros(0, np.int64)

    def near(self, xy, radius: float = 0.0) -> np.ndarray:
        """Indices of points in the cells overlapping the square of half-side `radius` (at
        least the cell containing xy and its 8 neighbours)."""
        r = max(1, int(np.ceil(radius / self.cell)))
        ci, cj = int(np.floor(xy[0] / self.cell)), int(np.floor(xy[1] / self.cell))
        parts = [self._buckets[k] for di in range(-r, r + 1) for dj in range(-r, r + 1)
                 if (k := (ci + di, cj + dj)) in self._buckets]
        if not parts:
            return self._empty
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


class DynamicGrid:
    """Objects with positions, rebuilt each step; `query(xy, r)` returns the objects within r.

    The actor population is bounded (spawned in a ring around the ego), so a vectorised scan
    of one position array beats hashing in pure Python here; `cell` is kept for API
    compatibility. Neighbour search along lanes uses the per-lane buckets of actors.py."""

    def __init__(self, cell: float = 16.0):
        self.cell = float(cell)
        self._objs: list = []
        self._xy = np.zeros((0, 2))

    def rebuild(self, objects, positions) -> None:
        self._objs = list(objects)
        self._xy = np.asarray(positions, np.float64).reshape(-1, 2) if len(self._objs) else np.zeros((0, 2))

    def query(self, xy, radius: float) -> list:
        if not self._objs:
            return []
        d = self._xy - np.asarray(xy, np.float64)[None]
        idx = np.nonzero(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] <= radius * radius)[0]
        objs = self._objs
        return [objs[i] for i in idx]
