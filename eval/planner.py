"""Geodesic shortest paths on the traversable map to a goal region (the Scene-descent planner).

The paper's code uses fast marching on the camera-driven map. We use the
equivalent discrete geodesic: Dijkstra over the free cells of the
traversable map, 8-connected (edge length = resolution x 1 or sqrt 2; a
diagonal step needs both cells beside it free, so paths never cut a
corner), from every goal cell at once. The result is the distance of every
free cell to the nearest goal cell along the free space and, per cell, the
next cell towards it, so a path from any cell is read off by following the
predecessors. The 8-connected metric overestimates Euclidean distances by at
most 8% (fast marching's error is smaller but its paths are the same up to
ties on our maps).

A pure shortest path hugs walls and corners, where a robot that moves with
noise and dead-reckons bumps into them. Like a fast-marching planner with a
speed map, the edge cost is raised within ``clearance_m`` of an obstacle
(by up to ``clearance_cost`` times at the wall), so paths keep a margin where
the free space allows it and still pass narrow doors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aclkit.scene_format import TraversableMap

_NEIGHBOURS = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]


@dataclass
class GeodesicField:
    """Distances (weighted metres, inf where unreachable) and next cells towards the goal, on ``tmap``'s grid."""

    tmap: TraversableMap
    distance: np.ndarray  # (H, W) float64
    next_cell: np.ndarray  # (H, W) int64 flat index of the next cell towards the goal; -1 at a goal / unreachable
    goal: np.ndarray  # (H, W) bool
    clearance: np.ndarray  # (H, W) metres from each cell centre to the nearest non-free cell (0 off the free space)

    def clearance_at(self, xy: np.ndarray) -> float:
        rc = self.tmap.world_to_cell(np.asarray(xy, np.float64)[None])[0]
        h, w = self.tmap.shape
        return float(self.clearance[rc[0], rc[1]]) if 0 <= rc[0] < h and 0 <= rc[1] < w else 0.0

    def nearest_free_cell(self, xy: np.ndarray) -> tuple[int, int]:
        """The free cell nearest to world ``xy`` (itself when it is free)."""
        from scipy.ndimage import distance_transform_edt

        rc = self.tmap.world_to_cell(np.asarray(xy, np.float64)[None])[0]
        h, w = self.tmap.shape
        if 0 <= rc[0] < h and 0 <= rc[1] < w and self.tmap.free[rc[0], rc[1]]:
            return int(rc[0]), int(rc[1])
        if not hasattr(self, "_nearest"):
            _, idx = distance_transform_edt(~self.tmap.free, return_indices=True)
            self._nearest = idx
        r, c = int(np.clip(rc[0], 0, h - 1)), int(np.clip(rc[1], 0, w - 1))
        return int(self._nearest[0, r, c]), int(self._nearest[1, r, c])

    def path_from(self, xy: np.ndarray) -> np.ndarray:
        """(K, 2) world x, y of the cell centres from the free cell nearest to ``xy`` to the nearest goal cell
        (K = 1 when that cell is a goal); empty (0, 2) when no goal is reachable."""
        r, c = self.nearest_free_cell(xy)
        w = self.tmap.shape[1]
        if not math.isfinite(self.distance[r, c]):
            return np.zeros((0, 2))
        cells = [r * w + c]
        while self.next_cell.flat[cells[-1]] >= 0:
            cells.append(int(self.next_cell.flat[cells[-1]]))
            if len(cells) > self.distance.size:  # a cycle would be a bug in the field, not a long path
                raise RuntimeError("geodesic field: predecessor cycle")
        rc = np.stack([np.asarray(cells) // w, np.asarray(cells) % w], axis=1)
        return self.tmap.cell_to_world(rc)


def geodesic_field(tmap: TraversableMap, goal: np.ndarray, clearance_m: float = 0.0,
                   clearance_cost: float = 3.0) -> GeodesicField:
    """Distance along the free cells of ``tmap`` from every cell to the nearest ``goal`` cell ((H, W) bool).

    With ``clearance_m`` > 0 the distance is the weighted one (see the module docstring): metres times
    1 + (clearance_cost - 1) * (1 - d / clearance_m) for cells at d < clearance_m from an obstacle.
    """
    from scipy.ndimage import distance_transform_edt
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    free = tmap.free
    h, w = free.shape
    weight = np.ones((h, w))
    # Distance of each free cell centre to the nearest non-free cell (the map's border counts as one).
    d = distance_transform_edt(np.pad(free, 1, constant_values=False))[1:-1, 1:-1] * tmap.resolution
    if clearance_m > 0:
        near = np.clip(1.0 - d / clearance_m, 0.0, 1.0)
        weight = 1.0 + (clearance_cost - 1.0) * near
    goal = np.asarray(goal, bool) & free
    index = np.full((h, w), -1, np.int64)
    rows, cols = np.nonzero(free)
    index[rows, cols] = np.arange(len(rows))
    src, dst, cost = [], [], []
    for dr, dc in _NEIGHBOURS:
        r2, c2 = rows + dr, cols + dc
        ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
        ok[ok] &= free[r2[ok], c2[ok]]
        if dr and dc:  # no corner cutting: both orthogonal neighbours free
            ra, ca = rows + dr, cols
            rb, cb = rows, cols + dc
            for rr, cc in ((ra, ca), (rb, cb)):
                inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                ok &= inside
                ok[ok] &= free[rr[ok], cc[ok]]
        src.append(index[rows[ok], cols[ok]])
        dst.append(index[r2[ok], c2[ok]])
        step = tmap.resolution * (math.sqrt(2.0) if dr and dc else 1.0)
        # An edge costs its length times the mean weight of its two cells.
        cost.append(step * 0.5 * (weight[rows[ok], cols[ok]] + weight[r2[ok], c2[ok]]))
    n = len(rows)
    distance = np.full((h, w), np.inf)
    next_cell = np.full((h, w), -1, np.int64)
    goals = index[goal]
    if n and len(goals):
        graph = coo_matrix((np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)).tocsr()
        # The graph is symmetric, so the predecessor on the shortest path from the goal set is the next cell
        # from this cell towards the goal.
        dist, pred, _ = dijkstra(graph, directed=True, indices=goals, min_only=True, return_predecessors=True)
        distance[rows, cols] = dist
        ok = pred >= 0
        flat = rows * w + cols
        next_cell.flat[flat[ok]] = flat[pred[ok]]
    return GeodesicField(tmap, distance, next_cell, goal, d)
