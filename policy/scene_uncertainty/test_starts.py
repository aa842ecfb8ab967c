"""Test start poses: traversable positions far from where the relocaliser already succeeds.

The paper's rule (Sec. 4.1): 100 start poses per test scene, at least 1 m
away from every position with U_cd <= 0.5, random heading. Distances are
Euclidean between traversable-map cell centres. Should no cell be that far
(a scene that is easy almost everywhere), the distance is relaxed in 0.25 m
steps down to 0 (any cell with U_cd above the threshold), and if every cell
is easy, all traversable cells qualify; the distance used is recorded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aclkit.conventions import PlanarPose
from aclkit.scene_format import TraversableMap

RELAX_STEP_M = 0.25


@dataclass
class StartSelection:
    poses: list[PlanarPose]
    qualifying: np.ndarray  # (H, W) bool cells the starts were drawn from
    qualifying_fraction: float  # of the traversable area, at the requested distance
    min_distance_used_m: float  # the requested distance unless it had to be relaxed
    distance_m: np.ndarray  # (H, W) float64 distance of every cell to the nearest easy cell (inf: none)


def easy_distance(u_cd: np.ndarray, tmap: TraversableMap, max_uncertainty: float) -> np.ndarray:
    """(H, W) metres from each cell centre to the nearest traversable cell with U_cd <= max_uncertainty."""
    from scipy.ndimage import distance_transform_edt

    easy = tmap.free & (u_cd <= max_uncertainty)
    if not easy.any():
        return np.full(tmap.shape, np.inf)
    return distance_transform_edt(~easy) * tmap.resolution


def select_test_starts(u_cd: np.ndarray, tmap: TraversableMap, count: int, min_distance_m: float,
                       max_uncertainty: float, rng: np.random.Generator) -> StartSelection:
    """``count`` start poses at cell centres of qualifying cells (distinct cells when there are
    enough), headings uniform in [0, 2 pi)."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    free = tmap.free
    if not free.any():
        raise ValueError("the traversable map has no free cell")
    dist = easy_distance(u_cd, tmap, max_uncertainty)
    # A small tolerance: a cell exactly 1 m away in cell units must not fall out by rounding.
    qualifies = free & (dist >= min_distance_m - 1e-9)
    fraction = float(qualifies.sum() / free.sum())
    used = min_distance_m
    while not qualifies.any() and used > 0:
        used = max(0.0, used - RELAX_STEP_M)
        qualifies = free & ((dist >= used - 1e-9) if used > 0 else (dist > 0))
    if not qualifies.any():
        qualifies = free.copy()
        used = 0.0
    cells = np.argwhere(qualifies)
    pick = cells[rng.choice(len(cells), count, replace=len(cells) < count)]
    xy = tmap.cell_to_world(pick)
    yaw = rng.uniform(0.0, 2.0 * math.pi, count)
    poses = [PlanarPose(float(x), float(y), float(a)) for (x, y), a in zip(xy, yaw)]
    return StartSelection(poses, qualifies, fraction, used, dist)
