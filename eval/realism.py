"""Per-frame realism statistics of an RGB-D frame, to set our Cycles frames beside real captures.

Each statistic is defined on one frame (colour uint8 H x W x 3, depth in
metres with 0 = invalid, pinhole intrinsics) so that a rendered basis frame
and a 7-Scenes frame are measured by the same code:

* ``valid_depth_share``: share of pixels with depth > 0.
* ``depth_edge_density``: share of valid pixels at a depth discontinuity: a
  valid pixel whose depth differs from a valid 4-neighbour's by more than
  ``EDGE_RELATIVE_JUMP`` times the nearer of the two depths. A relative jump,
  because the step between neighbouring pixels on a slanted surface grows with
  depth; 5 % is only reached on a plane seen within ~2 deg of grazing at these
  focal lengths (the jump per pixel is about tan(incidence) / f), so it marks
  occlusion boundaries, not slopes. Both sides of a boundary count.
* ``hole_boundary_density``: share of valid pixels with an invalid 4-neighbour.
  Kept apart from depth edges: a Kinect loses depth along occlusion
  boundaries (the projector's shadow), a renderer does not, and mixing the two
  would hide that difference.
* ``sift_keypoints``: SIFT keypoints of the grey image (pycolmap's CPU
  extractor, its default detection thresholds, capped at ``SIFT_MAX_FEATURES``
  so the cap rarely binds), what feature-based tracking and pycolmap QA feed on.
* ``up_angle_histogram``: the distribution of surface normals relative to
  gravity. Normals are plane fits (the smallest principal axis) over
  ``NORMAL_WINDOW`` x ``NORMAL_WINDOW`` windows of back-projected points, kept
  only where the window is entirely valid depth and crosses no depth edge, and
  turned towards the camera. The angle between each normal and the world's up
  direction, expressed in the camera frame from the frame's pose (0 deg:
  floor and table tops, 90 deg: walls and cabinet fronts, 180 deg: ceiling),
  is histogrammed in ``ANGLE_BIN_DEG`` bins centred on multiples of 5 deg, as
  shares of the normals.
  Gravity-relative rather than camera-relative, because the camera-frame
  direction mixes the scene's shape with how the camera was held.
  ``off_axis_normal_share`` is the share more than ``AXIS_TOLERANCE_DEG`` from
  0, 90 and 180 deg: the image-side counterpart of the scenes'
  ``off_axis_area_fraction`` (which also needs a surface's azimuth to be on an
  axis; gravity alone cannot say that of a real scene).
* colour: mean and standard deviation of luminance (0-255), mean gradient
  magnitude of luminance (grey levels per pixel), mean HSV saturation (0-1).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
from scipy import ndimage

from aclkit.conventions import Intrinsics

EDGE_RELATIVE_JUMP = 0.05
NORMAL_WINDOW = 9  # pixels: wide enough to average Kinect depth quantisation (~2 cm at 3 m), narrow enough for furniture
NORMAL_STRIDE = 4  # normals are evaluated on every 4th pixel in each direction (windows overlap; 19200 at 640x480)
ANGLE_BIN_DEG = 5.0
AXIS_TOLERANCE_DEG = 10.0
AXIS_ANGLES_DEG = (0.0, 90.0, 180.0)  # up, horizontal, down: the directions of an axis-aligned room
SIFT_MAX_FEATURES = 16384
LUMA = np.array([0.299, 0.587, 0.114])
SCALARS = ("valid_depth_share", "depth_edge_density", "hole_boundary_density", "sift_keypoints",
           "normals_measured", "off_axis_normal_share", "luminance_mean", "luminance_std",
           "gradient_mean", "saturation_mean")


@dataclasses.dataclass(frozen=True)
class FrameStatistics:
    """What ``frame_statistics`` measures on one frame (definitions in the module docstring)."""

    valid_depth_share: float
    depth_edge_density: float
    hole_boundary_density: float
    sift_keypoints: int
    normals_measured: int  # how many window normals the histogram holds
    off_axis_normal_share: float  # NaN when no normal could be measured
    up_angle_histogram: np.ndarray  # shares per ANGLE_BIN_DEG bin over [0, 180] deg; zeros when none
    luminance_mean: float
    luminance_std: float
    gradient_mean: float
    saturation_mean: float


def angle_bin_edges() -> np.ndarray:
    """Bins centred on 0, 5, ..., 180 deg (half-width at the ends), so that a wall at exactly 90 deg, the commonest
    angle in a scene of boxes, fills one bin instead of straddling an edge."""
    half = ANGLE_BIN_DEG / 2.0
    return np.concatenate([[0.0], np.arange(half, 180.0, ANGLE_BIN_DEG), [180.0]])


def camera_up(world_from_cam: np.ndarray, up_world: np.ndarray) -> np.ndarray:
    """The world's up direction in the camera frame of ``world_from_cam`` (4x4 camera-to-world)."""
    pose = np.asarray(world_from_cam, dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"world_from_cam must be a finite 4x4 matrix, got shape {pose.shape}")
    return pose[:3, :3].T @ _unit(up_world, "up_world")


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {v!r}")
    return v / np.linalg.norm(v)


def _check(color: np.ndarray, depth: np.ndarray, intr: Intrinsics) -> None:
    if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(f"color must be an H x W x 3 uint8 array, got {getattr(color, 'dtype', type(color))} "
                         f"of shape {getattr(color, 'shape', None)}")
    if not isinstance(depth, np.ndarray) or depth.ndim != 2 or depth.dtype.kind != "f":
        raise ValueError(f"depth must be an H x W float array in metres, got {getattr(depth, 'dtype', type(depth))} "
                         f"of shape {getattr(depth, 'shape', None)}")
    if depth.shape != color.shape[:2]:
        raise ValueError(f"depth {depth.shape} and color {color.shape[:2]} differ in size")
    if (intr.height, intr.width) != depth.shape:
        raise ValueError(f"intrinsics are {intr.width}x{intr.height} but the frame is {depth.shape[1]}x{depth.shape[0]}")
    if np.any(~np.isfinite(depth)) or np.any(depth < 0):
        raise ValueError("depth must be finite and >= 0 (0 = invalid)")


def depth_edges(depth: np.ndarray, relative_jump: float = EDGE_RELATIVE_JUMP) -> tuple[np.ndarray, np.ndarray]:
    """(edge, hole_boundary) masks over valid pixels: a depth jump to a valid 4-neighbour, an invalid 4-neighbour."""
    valid = depth > 0
    edge = np.zeros(depth.shape, bool)
    hole = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        da, db = depth[tuple(a)], depth[tuple(b)]
        va, vb = valid[tuple(a)], valid[tuple(b)]
        both = va & vb
        jump = both & (np.abs(da - db) > relative_jump * np.minimum(da, db))
        edge[tuple(a)] |= jump
        edge[tuple(b)] |= jump
        hole[tuple(a)] |= va & ~vb
        hole[tuple(b)] |= vb & ~va
    return edge, hole


def window_normals(depth: np.ndarray, intr: Intrinsics, edge: np.ndarray) -> np.ndarray:
    """Unit camera-frame normals (N, 3), facing the camera, from plane fits over fully valid, edge-free windows."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    z = depth.astype(np.float64)
    x = (u + 0.5 - intr.cx) / intr.fx * z
    y = (v + 0.5 - intr.cy) / intr.fy * z
    size = NORMAL_WINDOW
    box = lambda a: ndimage.uniform_filter(a, size=size, mode="constant")  # noqa: E731
    # A window qualifies when every pixel is valid and none is a depth edge; then the box means are exact means.
    usable = box(((depth > 0) & ~edge).astype(np.float64)) > 1.0 - 0.5 / size ** 2
    r = size // 2
    usable[:r], usable[-r:], usable[:, :r], usable[:, -r:] = False, False, False, False
    grid = np.zeros_like(usable)
    grid[r::NORMAL_STRIDE, r::NORMAL_STRIDE] = True
    pick = usable & grid
    if not pick.any():
        return np.zeros((0, 3))
    coords = (x, y, z)
    means = np.stack([box(c)[pick] for c in coords], axis=1)
    cov = np.empty((len(means), 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = box(coords[i] * coords[j])[pick] - means[:, i] * means[:, j]
    normals = np.linalg.eigh(cov)[1][:, :, 0]  # eigenvalues ascending: the smallest spread is the normal
    facing = np.einsum("ij,ij->i", normals, means) > 0  # the camera is at the origin: normals point back at it
    normals[facing] *= -1.0
    return normals


@functools.lru_cache(maxsize=1)
def _sift_extractor():
    import pycolmap

    options = pycolmap.FeatureExtractionOptions()
    options.sift.max_num_features = SIFT_MAX_FEATURES
    return pycolmap.Sift(options, pycolmap.Device.cpu)


def sift_keypoints(gray: np.ndarray) -> int:
    """Number of SIFT keypoints pycolmap's CPU extractor finds in a uint8 grey image."""
    if not isinstance(gray, np.ndarray) or gray.dtype != np.uint8 or gray.ndim != 2:
        raise ValueError(f"gray must be an H x W uint8 array, got {getattr(gray, 'dtype', type(gray))} "
                         f"of shape {getattr(gray, 'shape', None)}")
    keypoints, _ = _sift_extractor().extract(np.ascontiguousarray(gray))
    return int(len(keypoints))


def frame_statistics(color: np.ndarray, depth: np.ndarray, intr: Intrinsics, up_cam: np.ndarray) -> FrameStatistics:
    """Every statistic of one frame; ``up_cam`` is the world's up direction in this camera's frame (``camera_up``)."""
    _check(color, depth, intr)
    up = _unit(up_cam, "up_cam")
    valid = depth > 0
    n_valid = int(valid.sum())
    edge, hole = depth_edges(depth)
    normals = window_normals(depth, intr, edge)
    edges_deg = angle_bin_edges()
    if len(normals):
        angles = np.degrees(np.arccos(np.clip(normals @ up, -1.0, 1.0)))
        hist = np.histogram(angles, bins=edges_deg)[0] / len(angles)
        near_axis = np.min(np.abs(angles[:, None] - np.array(AXIS_ANGLES_DEG)[None, :]), axis=1)
        off_axis = float(np.mean(near_axis > AXIS_TOLERANCE_DEG))
    else:
        hist, off_axis = np.zeros(len(edges_deg) - 1), float("nan")
    rgb = color.astype(np.float64)
    luma = rgb @ LUMA
    gy, gx = np.gradient(luma)
    cmax, cmin = rgb.max(axis=2), rgb.min(axis=2)
    saturation = np.where(cmax > 0, (cmax - cmin) / np.maximum(cmax, 1e-9), 0.0)
    return FrameStatistics(
        valid_depth_share=n_valid / depth.size,
        depth_edge_density=float(edge.sum() / n_valid) if n_valid else 0.0,
        hole_boundary_density=float(hole.sum() / n_valid) if n_valid else 0.0,
        sift_keypoints=sift_keypoints(np.clip(np.rint(luma), 0, 255).astype(np.uint8)),
        normals_measured=int(len(normals)),
        off_axis_normal_share=off_axis,
        up_angle_histogram=hist,
        luminance_mean=float(luma.mean()),
        luminance_std=float(luma.std()),
        gradient_mean=float(np.hypot(gx, gy).mean()),
        saturation_mean=float(saturation.mean()),
    )


def summarise(stats: list[FrameStatistics]) -> dict:
    """Mean and median of every scalar over the frames, and the histogram pooled over frames (normal-weighted)."""
    if not stats:
        raise ValueError("no frames to summarise")
    out: dict = {"frames": len(stats)}
    for name in SCALARS:
        values = np.array([getattr(s, name) for s in stats], dtype=np.float64)
        values = values[np.isfinite(values)]
        out[name] = {"mean": float(values.mean()) if len(values) else None,
                     "median": float(np.median(values)) if len(values) else None}
    counts = sum(s.up_angle_histogram * s.normals_measured for s in stats)
    total = float(np.sum(counts))
    out["up_angle_histogram"] = {"bin_edges_deg": angle_bin_edges().tolist(),
                                 "share": (counts / total).tolist() if total > 0 else [0.0] * len(counts)}
    return out
