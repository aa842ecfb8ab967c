"""Traversable map of a triangle mesh for an agent moving on the floor (no bpy).

Shared by the procedural scenes and by imported scans. Frames: world z up,
metres; the map is a ``aclkit.scene_format.TraversableMap`` (row 0 = largest y).

A cell is free when

1. it has floor: a ray cast down from ``step_height`` above the floor level
   meets an up-facing surface within ``step_height + floor_tolerance``, or
   (for a real scan, given ``known_floor_xy``) it lies within
   ``known_floor_radius_m`` of where the operator carried the camera, whose
   floor a handheld sensor looking ahead never sees; for scans, holes up to
   ``floor_fill_radius`` in that floor are closed;
2. no geometry in the agent's height band
   [floor + step_height, floor + body_height] comes closer to the cell centre
   than ``agent_radius``: band geometry is rasterised conservatively (every
   cell a clipped triangle touches is blocked) and the free test asks for
   ``agent_radius + resolution / sqrt(2)`` between cell centres, which bounds
   the distance from a free centre to any band geometry from below by
   ``agent_radius``; cells without floor are kept at the same distance;
3. it lies in the largest 4-connected component of such cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from aclkit.recipe import MapParams
from aclkit.scene_format import TraversableMap


@numba.njit(cache=True)
def _clip_z(px: np.ndarray, py: np.ndarray, pz: np.ndarray, n: int, z: float, keep_above: bool,
            ox: np.ndarray, oy: np.ndarray, oz: np.ndarray) -> int:
    """Sutherland-Hodgman clip of an n-gon against the plane z = const; returns the new vertex count."""
    m = 0
    for i in range(n):
        j = (i + 1) % n
        di = pz[i] - z if keep_above else z - pz[i]
        dj = pz[j] - z if keep_above else z - pz[j]
        if di >= 0:
            ox[m], oy[m], oz[m] = px[i], py[i], pz[i]
            m += 1
        if (di >= 0) != (dj >= 0):
            t = di / (di - dj)
            ox[m] = px[i] + t * (px[j] - px[i])
            oy[m] = py[i] + t * (py[j] - py[i])
            oz[m] = pz[i] + t * (pz[j] - pz[i])
            m += 1
    return m


@numba.njit(cache=True)
def _rasterise_band(vertices: np.ndarray, faces: np.ndarray, z_lo: float, z_hi: float, x0: float, y0: float,
                    res: float, height: int, width: int) -> np.ndarray:
    """(height, width) bool, row 0 at y0: cells whose square meets a triangle clipped to [z_lo, z_hi]."""
    grid = np.zeros((height, width), dtype=np.bool_)
    ax, ay, az = np.empty(8), np.empty(8), np.empty(8)
    bx, by, bz = np.empty(8), np.empty(8), np.empty(8)
    eps = 1e-9
    for f in range(faces.shape[0]):
        for k in range(3):
            v = vertices[faces[f, k]]
            ax[k], ay[k], az[k] = v[0], v[1], v[2]
        if min(az[0], az[1], az[2]) > z_hi or max(az[0], az[1], az[2]) < z_lo:
            continue
        n = _clip_z(ax, ay, az, 3, z_lo, True, bx, by, bz)
        if n == 0:
            continue
        n = _clip_z(bx, by, bz, n, z_hi, False, ax, ay, az)
        if n == 0:
            continue
        xmin, xmax, ymin, ymax = ax[0], ax[0], ay[0], ay[0]
        for k in range(1, n):
            xmin, xmax = min(xmin, ax[k]), max(xmax, ax[k])
            ymin, ymax = min(ymin, ay[k]), max(ymax, ay[k])
        i0 = max(int(math.floor((xmin - x0) / res - eps)), 0)
        i1 = min(int(math.floor((xmax - x0) / res + eps)), width - 1)
        j0 = max(int(math.floor((ymin - y0) / res - eps)), 0)
        j1 = min(int(math.floor((ymax - y0) / res + eps)), height - 1)
        for j in range(j0, j1 + 1):
            for i in range(i0, i1 + 1):
                if grid[j, i]:
                    continue
                cx0, cy0 = x0 + i * res, y0 + j * res
                overlap = True
                # Separating-axis test of the (possibly degenerate) convex polygon against the cell square.
                for k in range(n):
                    l = (k + 1) % n
                    nx, ny = -(ay[l] - ay[k]), ax[l] - ax[k]
                    if nx * nx + ny * ny < 1e-18:
                        continue
                    pmin, pmax = 1e300, -1e300
                    for q in range(n):
                        p = nx * ax[q] + ny * ay[q]
                        pmin, pmax = min(pmin, p), max(pmax, p)
                    smin, smax = 1e300, -1e300
                    for cx, cy in ((cx0, cy0), (cx0 + res, cy0), (cx0, cy0 + res), (cx0 + res, cy0 + res)):
                        p = nx * cx + ny * cy
                        smin, smax = min(smin, p), max(smax, p)
                    tol = 1e-9 * math.sqrt(nx * nx + ny * ny)
                    if pmax < smin - tol or smax < pmin - tol:
                        overlap = False
                        break
                if overlap:
                    grid[j, i] = True
    return grid


@dataclass
class MapResult:
    """The map and the intermediate layers (all (H, W) bool, row 0 = largest y)."""

    tmap: TraversableMap
    obstacles: np.ndarray  # band geometry touches the cell
    has_floor: np.ndarray
    clear: np.ndarray  # has floor and far enough from obstacles, before the component step
    floor_z: float
    known_floor: np.ndarray | None = None  # floor given by known_floor_xy (compute_map), None without
    observed_floor: np.ndarray | None = None  # has_floor from the mesh alone (holes filled), without known_floor


def grid_frame(xy_min: np.ndarray, xy_max: np.ndarray, res: float) -> tuple[tuple[float, float], int, int]:
    """Map origin (lower-left corner, snapped to the resolution, one cell of margin), height, width."""
    ox = math.floor(float(xy_min[0]) / res) * res - res
    oy = math.floor(float(xy_min[1]) / res) * res - res
    width = int(math.ceil((float(xy_max[0]) - ox) / res)) + 1
    height = int(math.ceil((float(xy_max[1]) - oy) / res)) + 1
    return (ox, oy), height, width


def floor_support(vertices: np.ndarray, faces: np.ndarray, origin: tuple[float, float], height: int, width: int,
                  res: float, floor_z: float, params: MapParams) -> np.ndarray:
    """(H, W) bool, row 0 = largest y: an up-facing surface lies just below the band at the cell centre."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    cols = origin[0] + (np.arange(width) + 0.5) * res
    rows = origin[1] + (height - 1 - np.arange(height) + 0.5) * res
    xx, yy = np.meshgrid(cols, rows)
    start = floor_z + params.step_height_m
    rays = np.zeros((height * width, 6), np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2] = xx.ravel(), yy.ravel(), start
    rays[:, 5] = -1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    nz = np.abs(hit["primitive_normals"].numpy()[:, 2])  # either winding counts: scans are not consistently oriented
    ok = (t <= params.step_height_m + params.floor_tolerance_m) & (nz > 0.7)
    return ok.reshape(height, width)


def compute_map(vertices: np.ndarray, faces: np.ndarray, params: MapParams, floor_z: float = 0.0,
                xy_bounds: tuple[np.ndarray, np.ndarray] | None = None, known_floor_xy: np.ndarray | None = None,
                known_floor_radius_m: float = 0.0) -> MapResult:
    """The traversable map of a mesh (vertices (N, 3) metres, faces (M, 3)) with its floor at ``floor_z``.

    ``known_floor_xy`` (K, 2) world x, y (metres): places known to stand on the floor (a real scan's camera
    path); every cell within ``known_floor_radius_m`` of one counts as floor, and the map's extent includes
    them. Obstacles still come from the mesh alone.
    """
    vertices = np.ascontiguousarray(vertices, np.float64)
    faces = np.ascontiguousarray(faces, np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"need vertices (N, 3) and a non-empty faces (M, 3), got {vertices.shape}, {faces.shape}")
    res = params.resolution_m
    lo, hi = xy_bounds if xy_bounds is not None else (vertices[:, :2].min(0), vertices[:, :2].max(0))
    known_xy = None
    if known_floor_xy is not None and len(known_floor_xy):
        known_xy = np.asarray(known_floor_xy, np.float64).reshape(-1, 2)
        if not (np.all(np.isfinite(known_xy)) and known_floor_radius_m >= 0):
            raise ValueError("known_floor_xy must be finite (K, 2) metres and known_floor_radius_m >= 0")
        lo = np.minimum(lo, known_xy.min(0) - known_floor_radius_m)
        hi = np.maximum(hi, known_xy.max(0) + known_floor_radius_m)
    origin, height, width = grid_frame(np.asarray(lo), np.asarray(hi), res)
    if height * width > 40_000_000:
        raise ValueError(f"map of {height}x{width} cells is too large: check the mesh scale or the resolution")
    band = _rasterise_band(vertices, faces, floor_z + params.step_height_m, floor_z + params.body_height_m,
                           origin[0], origin[1], res, height, width)
    obstacles = band[::-1]  # to row 0 = top
    has_floor = floor_support(vertices, faces, origin, height, width, res, floor_z, params)
    known = None
    if known_xy is not None:
        seeds = np.zeros((height, width), bool)
        cols = np.floor((known_xy[:, 0] - origin[0]) / res).astype(int)
        rows = height - 1 - np.floor((known_xy[:, 1] - origin[1]) / res).astype(int)
        seeds[rows, cols] = True
        known = ndimage.distance_transform_edt(~seeds) * res <= known_floor_radius_m
    observed = _fill_floor(has_floor, params)
    has_floor = observed if known is None else _fill_floor(has_floor | known, params)
    blocked = obstacles | ~has_floor
    dist_m = ndimage.distance_transform_edt(~blocked) * res
    clear = dist_m >= params.agent_radius_m + res / math.sqrt(2.0)
    labels, n = ndimage.label(clear)  # 4-connectivity
    if n == 0:
        free = np.zeros_like(clear)
    else:
        sizes = np.bincount(labels.ravel())[1:]
        free = labels == (1 + int(np.argmax(sizes)))
    return MapResult(TraversableMap(free, res, origin), obstacles, has_floor, clear, floor_z, known, observed)


def _fill_floor(has_floor: np.ndarray, params: MapParams) -> np.ndarray:
    """Scans miss floor patches (occlusion, dark or shiny floors): close holes up to the fill radius."""
    if params.floor_fill_radius_m <= 0:
        return has_floor
    k = int(math.ceil(params.floor_fill_radius_m / params.resolution_m))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    return ndimage.binary_closing(has_floor, structure=xx * xx + yy * yy <= k * k, border_value=0)


def free_area_in(tmap: TraversableMap, x0: float, y0: float, x1: float, y1: float) -> float:
    """Free area (m^2) of the map cells whose centres lie in [x0, x1] x [y0, y1]."""
    h, w = tmap.free.shape
    xs = tmap.origin[0] + (np.arange(w) + 0.5) * tmap.resolution
    ys = tmap.origin[1] + (h - 1 - np.arange(h) + 0.5) * tmap.resolution
    cols = (xs >= x0) & (xs <= x1)
    rows = (ys >= y0) & (ys <= y1)
    return float(tmap.free[np.ix_(rows, cols)].sum()) * tmap.resolution ** 2


def estimate_floor_height(vertices: np.ndarray, faces: np.ndarray, bin_m: float = 0.02) -> float:
    """Height (m) of the lowest substantial horizontal surface: the floor of a scan.

    Area of near-horizontal triangles is histogrammed over height; the floor is
    the lowest bin holding at least 30% of the largest bin's area, and its
    height the area-weighted median of that bin.
    """
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces)]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        horizontal = np.abs(n[:, 2]) / np.maximum(2 * area, 1e-30) > 0.9
    if not horizontal.any():
        raise ValueError("the mesh has no horizontal surfaces: is the up axis right?")
    z = tri[horizontal, :, 2].mean(1)
    edges = np.arange(z.min(), z.max() + 2 * bin_m, bin_m)
    hist, edges = np.histogram(z, bins=edges, weights=area[horizontal])
    k = int(np.nonzero(hist >= 0.3 * hist.max())[0][0])
    sel = (z >= edges[k]) & (z < edges[k + 1])
    # Area-weighted median inside the bin: rugs and low steps do not pull the floor up.
    zs, ws = z[sel], area[horizontal][sel]
    order = np.argsort(zs, kind="stable")
    cum = np.cumsum(ws[order])
    return float(zs[order][np.searchsorted(cum, 0.5 * cum[-1])])


def clearance_by_rays(tmap: TraversableMap, vertices: np.ndarray, faces: np.ndarray, heights: np.ndarray,
                      rng: np.random.Generator, max_cells: int = 500, directions: int = 48) -> np.ndarray:
    """Distance (m) from sampled free cells to the nearest surface hit by horizontal rays.

    Rays leave each sampled free cell centre at every height in ``heights``
    (absolute z, metres) in ``directions`` evenly spaced headings; the result
    (K,) is each cell's shortest hit (inf when nothing is hit). An independent
    check of a map against its mesh: every value should be >= the agent radius.
    """
    import open3d as o3d

    cells = np.argwhere(tmap.free)
    if len(cells) == 0:
        return np.zeros(0)
    if len(cells) > max_cells:
        cells = cells[rng.choice(len(cells), max_cells, replace=False)]
    xy = tmap.cell_to_world(cells)
    ang = np.arange(directions) * (2 * np.pi / directions)
    d = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1)
    heights = np.asarray(heights, np.float64)
    k, nh, nd = len(xy), len(heights), directions
    origins = np.zeros((k, nh, nd, 3))
    origins[..., 0] = xy[:, None, None, 0]
    origins[..., 1] = xy[:, None, None, 1]
    origins[..., 2] = heights[None, :, None]
    rays = np.concatenate([origins, np.broadcast_to(d, (k, nh, nd, 3))], axis=-1).reshape(-1, 6).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(k, nh * nd)
    return t.min(axis=1)
