"""World-driven scene uncertainty U_wd: how well the forest routes the pixels that see each scene point.

The paper (Sec. 3.2, "World-driven scene map"): render N_wd_r frames at random
traversable poses; a pixel's uncertainty is 0 when its back-projected world
point lies within lambda_wd of some 3D point of the leaf it is routed to, else
1; a scene point's U_wd is the mean over the pixels whose world points lie
within lambda_wd of it. N_wd_p scene-model points with x, y, z, U_wd form the
policy's world-driven map.

Choices made here:

* The leaf's 3D points are its stored *examples* (``Relocaliser.reservoirs``:
  up to 1024 world points per leaf from the basis stream), as in the paper's
  formula, not its modes. Measured on the synthetic half-textured room and on
  mini-test-00 (80 random frames each): the 5 cm test against mode means
  almost never passes (mean pixel U 0.95 and 0.985), because the modes of
  flat surfaces are means of large clusters; against the examples the mean
  is 0.35 and 0.77 and it correlates with the frame's localisation failure at
  least as well (0.38-0.51 against 0.38-0.49).
* The forest has several trees; a pixel reaches one leaf per tree, and it is
  well routed (0) when any of them holds an example within lambda_wd (the
  relocaliser draws its correspondences from all trees' leaves).
* "Each pixel" is every ``pixel_step``-th pixel on a grid: step 8 by default,
  the keypoint grid the relocaliser routes at query time (``FAST_QUERY``):
  4800 pixels per 640x480 frame, which over 1000 frames still gives each
  observed scene point a couple of hundred associated pixels.
* Scene points are a seeded random pool of the scene model's point cloud
  (``model/points.ply``, ``candidate_factor`` x N_wd_p of them); the N_wd_p
  stored points are drawn from the pool's points that some pixel associates
  with. Should fewer be observed, the rest are drawn from the unobserved ones
  with U_wd = 1 (a point no traversable camera sees cannot help).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

from aclkit.conventions import Intrinsics, PlanarPose, transform_points, world_from_cam_planar
from aclkit.scene_format import TraversableMap


@dataclass
class LeafExamples:
    """All leaves' reservoir examples in CSR form: leaf l owns ``points[start[l]:start[l + 1]]`` (world m),
    sorted by x within each leaf, so a radius test scans only the examples of a thin x slab."""

    start: np.ndarray  # (n_leaves + 1,) int64
    points: np.ndarray  # (E, 3) float32

    @classmethod
    def from_relocaliser(cls, reloc) -> "LeafExamples":
        res = reloc.reservoirs
        fill = res.fill
        start = np.zeros(res.n_leaves + 1, dtype=np.int64)
        start[1:] = np.cumsum(fill)
        used = np.nonzero(fill)[0]
        slots = np.arange(res.capacity)[None, :] < fill[used, None]
        points = res.positions[used][slots]
        order = np.lexsort((points[:, 0], np.repeat(used, fill[used])))
        return cls(start, np.ascontiguousarray(points[order], dtype=np.float32))


@nb.njit(cache=True)
def _routing_misses(world, leaves, start, points, r, out):
    r2 = r * r
    for i in range(world.shape[0]):
        x, y, z = world[i, 0], world[i, 1], world[i, 2]
        miss = 1
        for j in range(leaves.shape[1]):
            leaf = leaves[i, j]
            # First example with x >= x - r (examples are x-sorted within the leaf), then the slab.
            lo, hi = start[leaf], start[leaf + 1]
            while lo < hi:
                mid = (lo + hi) // 2
                if points[mid, 0] < x - r:
                    lo = mid + 1
                else:
                    hi = mid
            k = lo
            end = start[leaf + 1]
            while k < end and points[k, 0] <= x + r:
                dx = points[k, 0] - x
                dy = points[k, 1] - y
                dz = points[k, 2] - z
                if dx * dx + dy * dy + dz * dz < r2:
                    miss = 0
                    break
                k += 1
            if miss == 0:
                break
        out[i] = miss


def routing_misses(world: np.ndarray, leaves: np.ndarray, examples: LeafExamples, radius_m: float) -> np.ndarray:
    """(N,) uint8 per pixel: 1 when none of its leaves (``leaves`` (N, T)) holds an example within
    ``radius_m`` of its world point (``world`` (N, 3) metres), else 0."""
    world = np.ascontiguousarray(world, dtype=np.float32)
    leaves = np.ascontiguousarray(leaves, dtype=np.int64)
    if world.shape != (len(leaves), 3):
        raise ValueError(f"routing_misses: world {world.shape} does not match leaves {leaves.shape}")
    out = np.empty(len(world), dtype=np.uint8)
    _routing_misses(world, leaves, examples.start, examples.points, np.float32(radius_m), out)
    return out


def pixel_uncertainty(color: np.ndarray, depth: np.ndarray, world_from_cam: np.ndarray, intr: Intrinsics,
                      forest, examples: LeafExamples, radius_m: float,
                      pixel_step: int) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) float32 of a frame's grid pixels with valid depth and their routing U (N,) uint8."""
    from policy.relocaliser.features import grid_keypoints

    kp = grid_keypoints(color, depth, intr, pixel_step)
    if len(kp) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.uint8)
    leaves = forest.route(color, depth, kp)
    world = transform_points(world_from_cam, kp.cam.astype(np.float64)).astype(np.float32)
    return world, routing_misses(world, leaves, examples, radius_m)


def random_traversable_poses(tmap: TraversableMap, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 x, y, yaw: uniform over the free cells (uniform inside the cell), uniform heading."""
    cells = np.argwhere(tmap.free)
    if len(cells) == 0:
        raise ValueError("the traversable map has no free cell")
    pick = cells[rng.integers(0, len(cells), n)]
    xy = tmap.cell_to_world(pick) + (rng.random((n, 2)) - 0.5) * tmap.resolution
    return np.column_stack([xy, rng.uniform(0.0, 2.0 * math.pi, n)])


def candidate_points(points_ply: Path | str, n_max: int, rng: np.random.Generator) -> np.ndarray:
    """(M, 3) float32: the scene model's points, or a seeded random subset of ``n_max`` of them."""
    import open3d as o3d

    from aclkit.fileio import FormatError

    points_ply = Path(points_ply)
    if not points_ply.is_file():
        raise FormatError(points_ply, "scene-model point cloud not found (run the model stage)")
    pts = np.asarray(o3d.io.read_point_cloud(str(points_ply)).points)
    if len(pts) == 0:
        raise FormatError(points_ply, "the scene-model point cloud is empty or unreadable")
    if len(pts) > n_max:
        pts = pts[np.sort(rng.choice(len(pts), n_max, replace=False))]
    return np.ascontiguousarray(pts, dtype=np.float32)


@dataclass
class ChunkCounts:
    """Per candidate point: pixels associated with it (``seen``) and those of them badly routed (``missed``)."""

    seen: np.ndarray  # (M,) int64
    missed: np.ndarray  # (M,) int64
    pixels: int  # grid pixels with valid depth in the chunk's frames
    pixels_missed: int


def associate(candidates: np.ndarray, world: np.ndarray, miss: np.ndarray, radius_m: float) -> ChunkCounts:
    """Count, for every candidate point (M, 3), the pixels (world (N, 3), miss (N,)) within ``radius_m`` of it."""
    from scipy.spatial import cKDTree

    m = len(candidates)
    if len(world) == 0:
        return ChunkCounts(np.zeros(m, np.int64), np.zeros(m, np.int64), 0, 0)
    # Trees over the pixels, queried at the candidates: per-candidate counts come back from C in one call.
    pts = candidates
    seen = np.asarray(cKDTree(world).query_ball_point(pts, radius_m, return_length=True), dtype=np.int64)
    bad = world[miss.astype(bool)]
    if len(bad):
        missed = np.asarray(cKDTree(bad).query_ball_point(pts, radius_m, return_length=True), dtype=np.int64)
    else:
        missed = np.zeros(m, np.int64)
    return ChunkCounts(seen, missed, len(world), int(miss.sum()))


def render_chunk_counts(renderer, forest, examples: LeafExamples, intr: Intrinsics, candidates: np.ndarray,
                        poses: np.ndarray, radius_m: float, pixel_step: int) -> ChunkCounts:
    """Render the planar poses (n, 3) x, y, yaw, route their pixels and count them onto the candidates."""
    worlds, misses = [], []
    for x, y, yaw in poses:
        pose = world_from_cam_planar(PlanarPose(float(x), float(y), float(yaw)))
        frame = renderer.render(pose)
        w, u = pixel_uncertainty(frame.color, frame.depth, pose, intr, forest, examples, radius_m, pixel_step)
        worlds.append(w)
        misses.append(u)
    return associate(candidates, np.concatenate(worlds), np.concatenate(misses), radius_m)


def select_points(candidates: np.ndarray, seen: np.ndarray, missed: np.ndarray, n_points: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """(P, 4) float32 x, y, z, U_wd of ``n_points`` candidates (observed ones first, see the module
    docstring) and how many of them were observed."""
    observed = np.nonzero(seen > 0)[0]
    unobserved = np.nonzero(seen == 0)[0]
    take_obs = min(n_points, len(observed))
    idx = rng.choice(observed, take_obs, replace=False) if take_obs else np.zeros(0, np.int64)
    if take_obs < n_points:
        extra = rng.choice(unobserved, min(n_points - take_obs, len(unobserved)), replace=False)
        idx = np.concatenate([idx, extra])
    idx = np.sort(idx)
    u = np.where(seen[idx] > 0, missed[idx] / np.maximum(seen[idx], 1), 1.0)
    return np.column_stack([candidates[idx], u]).astype(np.float32), take_obs
