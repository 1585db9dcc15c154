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
    """Objects with positions, rebuilt each step; `query(xy, r)` returns the objects within r."""

    def __init__(self, cell: float = 16.0):
        self.cell = float(cell)
        self._b: dict[tuple[int, int], list] = defaultdict(list)

    def rebuild(self, objects, positions) -> None:
        self._b = defaultdict(list)
        c = self.cell
        for o, p in zip(objects, positions):
            self._b[(int(p[0] // c), int(p[1] // c))].append((o, p[0], p[1]))

    def query(self, xy, radius: float) -> list:
        c = self.cell
        r = int(np.ceil(radius / c))
        ci, cj = int(xy[0] // c), int(xy[1] // c)
        r2 = radius * radius
        out = []
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                for o, x, y in self._b.get((ci + di, cj + dj), ()):
                    if (x - xy[0]) ** 2 + (y - xy[1]) ** 2 <= r2:
                        out.append(o)
        return out
