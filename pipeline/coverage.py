"""How much of a scene's surface a set of camera poses sees (no bpy).

Surface points are sampled uniformly by area from the scene mesh; a point is
seen by a pose when it lies in the image, in front of the camera within the
sensor's range, and the depth rendered at its pixel agrees with its own depth
(so occluded points do not count).

Coverage is measured against the *observable* surface: the points that some
camera at the scan's height, anywhere on the traversable map and looking in
any direction, can see. (A level camera 1 m above the floor never sees the
top of a wardrobe or the floor under a bed; counting those would make every
target unreachable.)

How far the scan's keyframes reach over the floor is measured on the
traversable map: the *far area* is the traversable area farther than a radius
(geodesic, along the free space) from every keyframe position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from aclkit.conventions import Intrinsics, invert_pose, transform_points
from aclkit.scene_format import TraversableMap


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly distributed over the mesh surface (area-weighted)."""
    tri = vertices[triangles].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if area.sum() <= 0:
        raise ValueError("the mesh has no surface area")
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def seen_by(points: np.ndarray, world_from_cam: np.ndarray, depth: np.ndarray, intr: Intrinsics,
            max_range: float, tolerance: float) -> np.ndarray:
    """(N,) bool: which world points (N, 3) are visible in a frame with rendered planar ``depth``."""
    cam = transform_points(invert_pose(world_from_cam), points)
    z = cam[:, 2]
    ok = (z > 0.05) & (z < max_range)
    uv = np.full((len(points), 2), -1.0)
    uv[ok] = intr.project(cam[ok])
    u = np.floor(uv[:, 0]).astype(np.int64)
    v = np.floor(uv[:, 1]).astype(np.int64)
    ok &= (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    d = np.zeros(len(points))
    d[ok] = depth[v[ok], u[ok]]
    return ok & (d > 0) & (np.abs(d - z) < tolerance)


def observable_points(points: np.ndarray, tmap, height: float, render_depth, intr: Intrinsics,
                      max_range: float, tolerance: float, spacing: float = 0.5, headings: int = 12) -> np.ndarray:
    """(N,) bool: points seen from a grid of free positions (every ``spacing`` metres) x ``headings`` yaws."""
    from aclkit.conventions import world_from_cam_look

    step = max(1, int(round(spacing / tmap.resolution)))
    rows, cols = np.nonzero(tmap.free[::step, ::step])
    cells = np.stack([rows * step, cols * step], axis=1)
    seen = np.zeros(len(points), dtype=bool)
    for xy in tmap.cell_to_world(cells):
        for yaw in np.arange(headings) * (2 * np.pi / headings):
            pose = world_from_cam_look(np.array([xy[0], xy[1], height]), float(yaw))
            seen |= seen_by(points, pose, render_depth(pose), intr, max_range, tolerance)
    return seen


@dataclass
class FarArea:
    """The traversable area beyond ``radius_m`` (geodesic) of every keyframe position."""

    radius_m: float
    share: float  # of the traversable area
    area_m2: float
    largest_m2: float  # the largest connected far region
    far: np.ndarray  # (H, W) bool on the traversable map
    distance: np.ndarray  # (H, W) geodesic metres to the nearest keyframe position (inf off the free space)


def far_area(tmap: TraversableMap, positions_xy: np.ndarray, radius_m: float) -> FarArea:
    """Far area of keyframe positions (N, 2) world metres, on the map's own grid (8-connected geodesics;
    a position off the free space counts from its nearest free cell)."""
    from pipeline.scan_trajectory import geodesic_from, snap_to_free

    d = geodesic_from(tmap.free, snap_to_free(tmap, positions_xy), tmap.resolution)
    far = tmap.free & (d > radius_m)
    cell = tmap.resolution ** 2
    labels, n = ndimage.label(far, structure=np.ones((3, 3), dtype=bool))
    largest = float(np.bincount(labels.ravel())[1:].max()) * cell if n else 0.0
    total = max(int(tmap.free.sum()), 1)
    return FarArea(float(radius_m), float(far.sum()) / total, float(far.sum()) * cell, largest, far, d)


def point_regions(points: np.ndarray, tmap: TraversableMap, labels: np.ndarray) -> np.ndarray:
    """(N,) the region (``labels`` (H, W) on the map, -1 off the free space) of the free cell nearest to each
    point's (x, y): a wall belongs to the room it faces."""
    rc = tmap.world_to_cell(points[:, :2])
    h, w = tmap.shape
    rc[:, 0] = np.clip(rc[:, 0], 0, h - 1)
    rc[:, 1] = np.clip(rc[:, 1], 0, w - 1)
    _, (ir, ic) = ndimage.distance_transform_edt(labels < 0, return_indices=True)
    return labels[ir[rc[:, 0], rc[:, 1]], ic[rc[:, 0], rc[:, 1]]]


def seen_mask(points: np.ndarray, poses: list[np.ndarray], render_depth, intr: Intrinsics,
              max_range: float, tolerance: float) -> np.ndarray:
    """(len(poses), N) bool: which points each pose sees."""
    return np.array([seen_by(points, pose, render_depth(pose), intr, max_range, tolerance) for pose in poses]
                    ).reshape(len(poses), len(points))
