"""The policy's observation: camera-driven map, world-driven point cloud, camera uncertainty.

Camera-driven map ``M_cd`` (paper section 3.2), channels first, ``(3, S, S)``:

0. ``U_cd``, the per-position uncertainty of the scene, in [0, 1];
1. a distance map around the current estimated camera position;
2. a distance map around the last ``N_f`` estimated positions (the nearest of them).

Distances are metres divided by the window side, clipped to 1; a frame with no
estimate contributes no position (its channel is 1 everywhere). Cells off the
traversable area hold -1 in every channel. The map is a square top view
(``MapWindow``) covering the scene's traversable map and its scene points, so
it never crops the scene and keeps the metric aspect ratio; row 0 is the
largest y, like ``TraversableMap``.

World-driven point cloud ``M_wd``, ``(P, 6)``: x, y, z (normalised, below),
``U_wd``, ``F_current`` (1 where a point of the current frame, back-projected
with the *estimated* pose, lies within ``hit_radius_m`` of the scene point) and
``F_history`` (the mean of ``F_current`` over the last ``N_f`` frames; frames
before the first one of the episode count as misses).

With ``motion_feedback`` (not in the paper), ``last_motion``, ``(4,)``: the
one-hot of the action that led to this frame (zeros at the start) and 1 if a
wall blocked it.

Stored compactly: the map as uint8 (0 = -1 off the traversable area, 1 + 254 v
for a value v in [0, 1]; ``decode_map`` inverts it), the points as float16.
x and y are normalised to [-1, 1] over the map window, z to [-1, 1] over the
scene points' height range, so both maps share one frame per scene.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces
from scipy.spatial import cKDTree

from aclkit.conventions import Intrinsics
from aclkit.scene_format import TraversableMap
from policy.agent.motion import ACTION_NAMES

MAP_KEY, POINTS_KEY, CU_KEY, VALID_KEY = "camera_map", "world_points", "camera_uncertainty", "has_estimate"
MOTION_KEY = "last_motion"  # with ObservationConfig.motion_feedback: the last action (one-hot) and its collision flag
N_ACTIONS = len(ACTION_NAMES)
CU_MAX = 100.0  # the camera uncertainty of a failed ICP or a missing estimate (deg, cm)
MAX_SUBSAMPLES = 8  # per axis, when averaging U_cd into one map cell
ANCHOR_CACHE_BYTES = 32 * 2 ** 20  # per scene: distance maps of the map cells estimates fell in (1024 at 64 x 64)


@dataclass(frozen=True)
class ObservationConfig:
    """What the policy sees and at what size. The paper: 256 x 256 map, 16384 points, N_f = 5."""

    map_size: int = 64  # S; a multiple of 64, the CNN's six 2x2 poolings
    n_points: int = 1024  # P, drawn once per scene from its world-driven points
    history: int = 5  # N_f
    hit_radius_m: float = 0.10  # a scene point is hit within this distance of a frame point
    hit_frame_width: int = 80  # frame points for the hits: pixels per row (the frame subsampled to this width)
    use_camera_map: bool = True  # ablation switch: without the camera-driven map
    use_world_map: bool = True  # ablation switch: without the world-driven map
    # Not in the paper: the last action (one-hot) and whether it was blocked by a wall. Without it a
    # deterministic policy cannot tell that its forward step failed and keeps pushing into the wall.
    motion_feedback: bool = False

    def __post_init__(self) -> None:
        if self.map_size < 64 or self.map_size % 64:
            raise ValueError(f"ObservationConfig.map_size must be a positive multiple of 64, got {self.map_size}")
        if self.n_points < 1:
            raise ValueError(f"ObservationConfig.n_points must be >= 1, got {self.n_points}")
        if self.history < 1:
            raise ValueError(f"ObservationConfig.history must be >= 1, got {self.history}")
        if not self.hit_radius_m > 0:
            raise ValueError(f"ObservationConfig.hit_radius_m must be positive, got {self.hit_radius_m}")
        if self.hit_frame_width < 4:
            raise ValueError(f"ObservationConfig.hit_frame_width must be >= 4, got {self.hit_frame_width}")
        if not (self.use_camera_map or self.use_world_map):
            raise ValueError("ObservationConfig: the policy needs at least one of the camera- and world-driven maps")


def observation_space(config: ObservationConfig) -> spaces.Dict:
    """The Dict space of ``Observer.observe``; keys absent when an ablation switch turns a map off."""
    s, p = config.map_size, config.n_points
    parts: dict[str, spaces.Space] = {}
    if config.use_camera_map:
        parts[MAP_KEY] = spaces.Box(0, 255, (3, s, s), np.uint8)
    if config.use_world_map:
        parts[POINTS_KEY] = spaces.Box(-1.0, 1.0, (p, 6), np.float16)
    parts[CU_KEY] = spaces.Box(0.0, CU_MAX, (2,), np.float32)
    parts[VALID_KEY] = spaces.Box(0.0, 1.0, (1,), np.float32)
    if config.motion_feedback:
        parts[MOTION_KEY] = spaces.Box(0.0, 1.0, (N_ACTIONS + 1,), np.float32)
    return spaces.Dict(parts)


def motion_vector(action: int | None, collided: bool) -> np.ndarray:
    """``MOTION_KEY``'s value: one-hot of the last action (all zero before the first one), then 1 if it collided."""
    out = np.zeros(N_ACTIONS + 1, np.float32)
    if action is not None:
        out[int(action)] = 1.0
    out[N_ACTIONS] = 1.0 if collided else 0.0
    return out


def encode_map(values: np.ndarray) -> np.ndarray:
    """Map values (-1 off the traversable area, else [0, 1]) -> uint8 (0, or 1 + 254 v)."""
    out = np.zeros(values.shape, np.uint8)
    on = values >= 0
    out[on] = 1 + np.rint(np.clip(values[on], 0.0, 1.0) * 254).astype(np.uint8)
    return out


def decode_map(encoded: np.ndarray) -> np.ndarray:
    """uint8 map -> float32 values: -1 off the traversable area, else [0, 1]."""
    e = np.asarray(encoded).astype(np.float32)
    return np.where(e == 0, -1.0, (e - 1.0) / 254.0).astype(np.float32)


# --------------------------------------------------------------------- map window


@dataclass(frozen=True)
class MapWindow:
    """A square top view of ``size`` x ``size`` cells centred on ``centre`` (world x, y), ``side_m`` wide."""

    centre: tuple[float, float]
    side_m: float
    size: int

    @property
    def cell_m(self) -> float:
        return self.side_m / self.size

    @property
    def origin(self) -> tuple[float, float]:
        """World x, y of the lower-left corner."""
        return self.centre[0] - self.side_m / 2, self.centre[1] - self.side_m / 2

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world x, y -> (N, 2) (row, col), clipped into the window; row 0 is the largest y."""
        xy = np.atleast_2d(xy)
        ox, oy = self.origin
        col = np.floor((xy[:, 0] - ox) / self.cell_m).astype(np.int64)
        row = self.size - 1 - np.floor((xy[:, 1] - oy) / self.cell_m).astype(np.int64)
        return np.clip(np.stack([row, col], axis=-1), 0, self.size - 1)

    def cell_centres(self) -> np.ndarray:
        """(S, S, 2) world x, y of every cell centre."""
        ox, oy = self.origin
        idx = np.arange(self.size) + 0.5
        x = ox + idx * self.cell_m
        y = oy + (self.size - idx) * self.cell_m
        xx, yy = np.meshgrid(x, y)  # rows follow y (top = largest), columns x
        return np.stack([xx, yy], axis=-1)

    def normalise_xy(self, xy: np.ndarray) -> np.ndarray:
        """World x, y -> [-1, 1] over the window (clipped)."""
        return np.clip((np.asarray(xy) - np.asarray(self.centre)) / (self.side_m / 2), -1.0, 1.0)


def map_window(tmap: TraversableMap, points_xy: np.ndarray | None, size: int) -> MapWindow:
    """The smallest square window holding the traversable grid and the scene points."""
    h, w = tmap.shape
    lo = np.array(tmap.origin, dtype=np.float64)
    hi = lo + np.array([w, h]) * tmap.resolution
    if points_xy is not None and len(points_xy):
        lo = np.minimum(lo, points_xy.min(axis=0))
        hi = np.maximum(hi, points_xy.max(axis=0))
    side = float(max(hi - lo)) * 1.001  # a hair wider, so the extreme points fall inside
    return MapWindow((float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2)), side, size)


def resample_camera_driven(u_cd: np.ndarray, tmap: TraversableMap, window: MapWindow) -> np.ndarray:
    """U_cd on the traversable-map grid (-1 off it) -> (S, S) float32 on the window.

    Each window cell averages U_cd over a k x k grid of sample points inside it
    (k covers the source resolution, at most ``MAX_SUBSAMPLES``); a cell is
    traversable when at least half its samples land on traversable source cells.
    """
    if u_cd.shape != tmap.shape:
        raise ValueError(f"U_cd grid {u_cd.shape} does not match the traversable map {tmap.shape}")
    k = int(min(MAX_SUBSAMPLES, max(1, math.ceil(window.cell_m / tmap.resolution))))
    s = window.size
    centres = window.cell_centres()  # (S, S, 2)
    offsets = ((np.arange(k) + 0.5) / k - 0.5) * window.cell_m
    ox, oy = np.meshgrid(offsets, offsets)
    samples = centres[:, :, None, :] + np.stack([ox.ravel(), oy.ravel()], -1)[None, None]  # (S, S, k*k, 2)
    rc = tmap.world_to_cell(samples.reshape(-1, 2))
    h, w = tmap.shape
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < h) & (rc[:, 1] >= 0) & (rc[:, 1] < w)
    vals = np.full(len(rc), -1.0, np.float32)
    vals[inside] = u_cd[rc[inside, 0], rc[inside, 1]]
    vals = vals.reshape(s, s, k * k)
    on = vals >= 0
    n_on = on.sum(axis=-1)
    mean = np.where(on, vals, 0.0).sum(axis=-1) / np.maximum(n_on, 1)
    return np.where(n_on * 2 >= k * k, np.clip(mean, 0.0, 1.0), -1.0).astype(np.float32)


def subsample_points(world_driven: np.ndarray, n: int) -> np.ndarray:
    """A fixed subset of ``n`` rows of the scene's (P, 4) world-driven points (with repeats when P < n).

    The choice belongs to the scene, not to an episode, so it uses its own
    fixed generator; max-pooling makes repeated points harmless.
    """
    if world_driven.ndim != 2 or world_driven.shape[1] != 4 or not len(world_driven):
        raise ValueError(f"world-driven points must be (P, 4) with P >= 1, got {world_driven.shape}")
    rng = np.random.default_rng(0)
    p = len(world_driven)
    idx = rng.permutation(p)[:n] if p >= n else rng.choice(p, n, replace=True)
    return world_driven[np.sort(idx)]


@functools.lru_cache(maxsize=16)
def _strided_rays(intr: Intrinsics, stride: int) -> np.ndarray:
    return intr.pixel_rays()[::stride, ::stride].copy()


def frame_points(depth: np.ndarray, intr: Intrinsics, width: int) -> np.ndarray:
    """(M, 3) camera-frame points of the valid pixels of a depth image, subsampled to about ``width`` columns."""
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth shape {depth.shape} does not match intrinsics {intr.height}x{intr.width}")
    stride = max(1, int(round(intr.width / width)))
    rays = _strided_rays(intr, stride)
    d = depth[::stride, ::stride]
    valid = d > 0
    return (rays[valid] * d[valid, None]).astype(np.float64)


def point_hits(scene_points: np.ndarray, world_points: np.ndarray, radius: float) -> np.ndarray:
    """(P,) bool: scene point within ``radius`` of any of the (M, 3) world points."""
    hits = np.zeros(len(scene_points), bool)
    if not len(world_points):
        return hits
    lo, hi = world_points.min(axis=0) - radius, world_points.max(axis=0) + radius
    near = np.all((scene_points >= lo) & (scene_points <= hi), axis=1)
    if not near.any():
        return hits
    dist, _ = cKDTree(world_points).query(scene_points[near], k=1, distance_upper_bound=radius)
    hits[np.nonzero(near)[0]] = dist < radius
    return hits


class PointHitter:
    """``point_hits`` against one fixed set of scene points, with their k-d tree built once.

    ``point_hits`` builds a tree over each frame's points (thousands) every step; this one queries the frame
    points against the scene points' tree (hundreds, built once) for their ``k`` nearest scene points within
    ``radius``. That finds every hit: the scene points within ``radius`` of one frame point lie within
    ``2 radius`` of each other, so there are at most ``k`` = the most scene points any scene point has within
    ``2 radius`` (itself included). The same distances are compared with the same strict ``< radius``, so
    the result is ``point_hits``'s exactly (tests/test_env.py).

    Most frame points are far from every scene point, so a frame point is first looked up in a voxel grid
    (voxels of ``radius`` / 2) that marks every voxel whose centre lies within ``radius`` plus the voxel's
    half-diagonal of a scene point: a point of an unmarked voxel is farther than ``radius`` from them all, so
    only the points of marked voxels are queried (a conservative filter: it never drops a hit).
    """

    def __init__(self, scene_points: np.ndarray, radius: float):
        self.points = np.asarray(scene_points, np.float64).reshape(-1, 3)
        self.radius = float(radius)
        self.tree = cKDTree(self.points) if len(self.points) else None
        counts = self.tree.query_ball_point(self.points, 2.0 * self.radius, return_length=True) if len(self.points) else [1]
        self.k = int(max(1, np.max(counts)))
        self._grid(self.radius / 2.0)

    def _grid(self, voxel: float) -> None:
        reach = self.radius + voxel * math.sqrt(3.0) / 2.0
        pad = int(math.ceil(reach / voxel)) + 1
        lo = (self.points.min(axis=0) if len(self.points) else np.zeros(3)) - pad * voxel
        hi = (self.points.max(axis=0) if len(self.points) else np.zeros(3)) + pad * voxel
        self.voxel, self.lo = voxel, lo
        self.shape = tuple(int(v) for v in np.ceil((hi - lo) / voxel).astype(np.int64) + 1)
        self.near = np.zeros(self.shape, bool)
        self._near_flat = self.near.reshape(-1)  # a view: marked below
        self._top = np.array(self.shape, np.float64) - 1
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], np.intp)
        if not len(self.points):
            return
        base = np.floor((self.points - lo) / voxel).astype(np.int64)  # (P, 3) voxel of each scene point
        r = np.arange(-pad, pad + 1)
        offsets = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)  # (O, 3)
        cells = base[:, None, :] + offsets[None]  # (P, O, 3)
        centres = lo + (cells + 0.5) * voxel
        close = np.linalg.norm(centres - self.points[:, None, :], axis=-1) <= reach
        c = cells[close]
        inside = np.all((c >= 0) & (c < np.array(self.shape)), axis=1)
        c = c[inside]
        self.near[c[:, 0], c[:, 1], c[:, 2]] = True

    def candidates(self, world_points: np.ndarray) -> np.ndarray:
        """(M,) bool: the frame points that may lie within ``radius`` of a scene point (the voxel filter)."""
        # A point outside the grid is clipped onto its border voxels, which are never marked (the padding puts
        # their centres more than ``reach`` from every scene point), so clipping gives the in-grid test's answer
        # with one flat look-up instead of a mask and three fancy indexings.
        v = np.floor((world_points - self.lo) / self.voxel)
        np.clip(v, 0, self._top, out=v)
        return self._near_flat[v.astype(np.intp) @ self._strides]

    def __call__(self, world_points: np.ndarray) -> np.ndarray:
        hits = np.zeros(len(self.points), bool)
        if not len(world_points) or not len(self.points):
            return hits
        near = world_points[self.candidates(world_points)]
        if not len(near):
            return hits
        dist, idx = self.tree.query(near, k=self.k, distance_upper_bound=self.radius)
        hits[idx[dist < self.radius]] = True
        return hits


# ----------------------------------------------------------------------- observer


class SceneMaps:
    """The static part of one scene's observation: its window, U_cd map and point cloud."""

    def __init__(self, u_cd: np.ndarray, tmap: TraversableMap, world_driven: np.ndarray, config: ObservationConfig):
        self.config = config
        self.points = subsample_points(np.asarray(world_driven, np.float64), config.n_points)
        self.xyz = self.points[:, :3]
        self.window = map_window(tmap, self.xyz[:, :2], config.map_size)
        self.u_cd = resample_camera_driven(np.asarray(u_cd, np.float32), tmap, self.window)
        self.traversable = self.u_cd >= 0
        self.centres = self.window.cell_centres()
        self._cx, self._cy = self.centres[..., 0].copy(), self.centres[..., 1].copy()
        self._hitters: dict[float, PointHitter] = {}
        self._anchor_maps: dict[tuple[int, int], np.ndarray] = {}
        z = self.xyz[:, 2]
        zlo, zhi = float(z.min()), float(z.max())
        zn = np.zeros_like(z) if zhi - zlo < 1e-6 else (z - zlo) / (zhi - zlo) * 2 - 1
        self.static_points = np.zeros((len(self.points), 6), np.float32)
        self.static_points[:, :2] = self.window.normalise_xy(self.xyz[:, :2])
        self.static_points[:, 2] = zn
        self.static_points[:, 3] = np.clip(self.points[:, 3], 0.0, 1.0)

    def distance_map(self, positions: list[np.ndarray]) -> np.ndarray:
        """(S, S) distance (metres / window side, clipped to 1) to the nearest of the cells of ``positions``."""
        if not positions:
            return np.ones(self.u_cd.shape, np.float32)
        rc = self.window.world_to_cell(np.array(positions))
        # The minimum over the anchors' distance maps (exact, so their order does not matter); each anchor
        # cell's map is computed once and kept, since an episode's estimates revisit few cells.
        d = self._anchor_distance(int(rc[0, 0]), int(rc[0, 1]))
        for r, c in rc[1:]:
            d = np.minimum(d, self._anchor_distance(int(r), int(c)))
        return np.clip(d / self.window.side_m, 0.0, 1.0).astype(np.float32)

    def _anchor_distance(self, r: int, c: int) -> np.ndarray:
        """(S, S) metres from every cell centre to the centre of cell (r, c) (read-only, cached)."""
        key = (r, c)
        d = self._anchor_maps.get(key)
        if d is None:
            if len(self._anchor_maps) >= max(1, ANCHOR_CACHE_BYTES // (8 * self._cx.size)):
                self._anchor_maps.pop(next(iter(self._anchor_maps)))  # the oldest entry
            a = self.centres[r, c]
            d = np.hypot(self._cx - a[0], self._cy - a[1])
            d.flags.writeable = False
            self._anchor_maps[key] = d
        return d

    def hitter(self, radius: float) -> "PointHitter":
        """The scene points' ``PointHitter`` at ``radius`` (built on first use)."""
        if radius not in self._hitters:
            self._hitters[radius] = PointHitter(self.xyz, radius)
        return self._hitters[radius]


class Observer:
    """Builds observations of one episode and keeps its history (reset every episode)."""

    def __init__(self, config: ObservationConfig):
        self.config = config
        self.maps: SceneMaps | None = None
        self._positions: deque = deque(maxlen=config.history)  # estimated x, y of the last N_f frames (or None)
        self._hits: deque = deque(maxlen=config.history)

    def reset(self, maps: SceneMaps) -> None:
        self.maps = maps
        self._positions.clear()
        self._hits.clear()

    def observe(self, estimate_world_from_cam: np.ndarray | None, points_cam: np.ndarray | None,
                cu_deg: float, cu_cm: float, last_action: int | None = None,
                collided: bool = False) -> dict[str, np.ndarray]:
        """The observation of the current frame, then the frame joins the history.

        estimate_world_from_cam: (4, 4) hypothesis 0, or None when there is no estimate.
        points_cam: (M, 3) camera-frame points of the current frame (``frame_points``), or None.
        last_action, collided: the step that led to this frame (None, False at the episode's start); seen
        only with ``motion_feedback``.
        """
        if self.maps is None:
            raise RuntimeError("Observer.observe before reset")
        m, cfg = self.maps, self.config
        has = estimate_world_from_cam is not None
        position = np.asarray(estimate_world_from_cam)[:2, 3].copy() if has else None
        obs: dict[str, np.ndarray] = {}
        if cfg.use_camera_map:
            layers = np.stack([m.u_cd,
                               m.distance_map([position] if has else []),
                               m.distance_map([p for p in self._positions if p is not None])])
            layers[:, ~m.traversable] = -1.0
            obs[MAP_KEY] = encode_map(layers)
        if has and points_cam is not None and len(points_cam):
            est = np.asarray(estimate_world_from_cam)
            world = points_cam @ est[:3, :3].T + est[:3, 3]
            hits = m.hitter(cfg.hit_radius_m)(world)  # = point_hits(m.xyz, world, cfg.hit_radius_m)
        else:
            hits = np.zeros(len(m.xyz), bool)
        if cfg.use_world_map:
            pts = m.static_points.copy()
            pts[:, 4] = hits
            pts[:, 5] = np.sum(self._hits, axis=0) / cfg.history if self._hits else 0.0
            obs[POINTS_KEY] = pts.astype(np.float16)
        cu = np.nan_to_num(np.array([cu_deg, cu_cm], np.float32), nan=CU_MAX, posinf=CU_MAX)
        obs[CU_KEY] = np.clip(cu, 0.0, CU_MAX)
        obs[VALID_KEY] = np.array([1.0 if has else 0.0], np.float32)
        if cfg.motion_feedback:
            obs[MOTION_KEY] = motion_vector(last_action, collided)
        self._positions.append(position)
        self._hits.append(hits)
        return obs
