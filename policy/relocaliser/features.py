"""Depth-adaptive RGB-D pixel-difference features and keypoints (Cavallari et al. 2017).

Definitions follow the public grove/scoreforests code, which differs from the
papers' two-offset form: each feature compares ONE offset pixel with the
keypoint itself.

* Depth feature k:  ``max(D(q_k), 0) * 1000 - D(p) * 1000``  (millimetres), where
  ``q_k = p + trunc(o_k / D(p))`` is clamped to the image. An invalid (0)
  depth at the offset pixel reads as 0 mm.
* Colour feature k: ``I_c(q_k) - I_c(p)`` for one channel ``c`` of the RGB image
  (uint8 levels), same depth-normalised offset.

``o_k`` is in pixel-metres: divided by the keypoint depth in metres it gives a
pixel offset, so the feature probes a fixed metric neighbourhood whatever the
distance to the camera (a 65 pixel-metre offset is 65 px at 1 m, 32 px at 2 m).

Keypoints sit on a regular grid with a stride of ``step`` pixels (4 in the
original: 160x120 keypoints for 640x480); pixel ``(x, y)`` is the integer
column/row of the sample, whose centre is at ``(x + 0.5, y + 0.5)`` in the
``aclkit.conventions.Intrinsics`` pixel convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from aclkit.conventions import Intrinsics

DEPTH_CHANNEL = -1  # ``FeatureSet.channels`` value marking a depth feature


@dataclass(frozen=True)
class FeatureSet:
    """The feature bank: offsets (F, 2) float32 pixel-metres and channels (F,) int8.

    ``channels[k] == DEPTH_CHANNEL`` for depth features, else the RGB channel
    (0, 1, 2) of a colour feature.
    """

    offsets: np.ndarray
    channels: np.ndarray

    def __post_init__(self) -> None:
        off = np.ascontiguousarray(self.offsets, dtype=np.float32)
        ch = np.ascontiguousarray(self.channels, dtype=np.int8)
        if off.ndim != 2 or off.shape[1] != 2 or len(off) == 0:
            raise ValueError(f"FeatureSet.offsets must be (F, 2) with F > 0, got {off.shape}")
        if ch.shape != (len(off),):
            raise ValueError(f"FeatureSet.channels must be ({len(off)},), got {ch.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError("FeatureSet.offsets must be finite")
        if not np.all((ch == DEPTH_CHANNEL) | ((ch >= 0) & (ch <= 2))):
            raise ValueError("FeatureSet.channels must be -1 (depth) or 0..2 (RGB)")
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "channels", ch)

    @property
    def count(self) -> int:
        return len(self.channels)


def random_feature_set(rng: np.random.Generator, n_depth: int = 128, n_colour: int = 128,
                       max_depth_offset: float = 65.0, max_colour_offset: float = 130.0) -> FeatureSet:
    """Draw the original's bank: offsets uniform in a square, colour channels uniform.

    ``max_*_offset`` in pixel-metres (the reference: ~65 px for depth and
    ~130 px for colour at 1 m, 640x480).
    """
    if n_depth < 0 or n_colour < 0 or n_depth + n_colour == 0:
        raise ValueError(f"need a positive number of features, got {n_depth} depth + {n_colour} colour")
    d_off = rng.uniform(-max_depth_offset, max_depth_offset, size=(n_depth, 2))
    c_off = rng.uniform(-max_colour_offset, max_colour_offset, size=(n_colour, 2))
    channels = np.concatenate([np.full(n_depth, DEPTH_CHANNEL), rng.integers(0, 3, size=n_colour)])
    return FeatureSet(np.concatenate([d_off, c_off]).astype(np.float32), channels.astype(np.int8))


# ------------------------------------------------------------------- keypoints


@dataclass
class Keypoints:
    """Valid grid keypoints of one RGB-D frame.

    xs, ys: (N,) int32 pixel column / row. depth: (N,) float32 metres (> 0).
    cam: (N, 3) float32 camera-frame points (OpenCV axes, metres).
    colour: (N, 3) uint8 RGB at the keypoint.
    """

    xs: np.ndarray
    ys: np.ndarray
    depth: np.ndarray
    cam: np.ndarray
    colour: np.ndarray

    def __len__(self) -> int:
        return len(self.xs)


def check_rgbd(color: np.ndarray, depth: np.ndarray, intr: Intrinsics | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Validate an RGB-D pair and return contiguous (uint8 (H, W, 3), float32 (H, W)) arrays.

    NaN, infinite or negative depths become 0 (invalid); the original treats
    every non-positive depth as missing and so do we.
    """
    color = np.asarray(color)
    depth = np.asarray(depth)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"colour must be (H, W, 3) uint8, got {color.shape} {color.dtype}")
    if depth.ndim != 2 or depth.shape != color.shape[:2]:
        raise ValueError(f"depth must be (H, W) matching colour {color.shape[:2]}, got {depth.shape}")
    if intr is not None and depth.shape != (intr.height, intr.width):
        raise ValueError(f"image is {depth.shape[1]}x{depth.shape[0]}, intrinsics say {intr.width}x{intr.height}")
    depth = np.asarray(depth, dtype=np.float32)
    bad = ~np.isfinite(depth) | (depth < 0)
    if bad.any():
        depth = np.where(bad, np.float32(0.0), depth)
    return np.ascontiguousarray(color), np.ascontiguousarray(depth)


def grid_keypoints(color: np.ndarray, depth: np.ndarray, intr: Intrinsics, step: int = 4) -> Keypoints:
    """Keypoints at pixels ``(step*j + step//2, step*i + step//2)`` with valid depth."""
    if step < 1:
        raise ValueError(f"keypoint step must be >= 1, got {step}")
    color, depth = check_rgbd(color, depth, intr)
    off = step // 2
    ys_g, xs_g = np.mgrid[off:intr.height:step, off:intr.width:step]
    d = depth[ys_g, xs_g]
    ok = d > 0
    xs = xs_g[ok].astype(np.int32)
    ys = ys_g[ok].astype(np.int32)
    dz = d[ok].astype(np.float32)
    cam = np.empty((len(xs), 3), dtype=np.float32)
    cam[:, 0] = (xs + 0.5 - intr.cx) / intr.fx * dz
    cam[:, 1] = (ys + 0.5 - intr.cy) / intr.fy * dz
    cam[:, 2] = dz
    return Keypoints(xs, ys, dz, cam, np.ascontiguousarray(color[ys, xs]))


# -------------------------------------------------------------------- features


@nb.njit(cache=True, inline="always")
def feature_value(depth: np.ndarray, color: np.ndarray, x: int, y: int, d: float,
                  ox: float, oy: float, channel: int) -> float:
    """One feature of the keypoint at integer pixel (x, y) with depth d > 0 metres."""
    h, w = depth.shape
    # C-style truncation toward zero, as the original's static_cast<int>.
    qx = x + int(ox / d)
    qy = y + int(oy / d)
    qx = min(max(qx, 0), w - 1)
    qy = min(max(qy, 0), h - 1)
    # float32 throughout, so routing on the fly and routing stored (N, F)
    # float32 features compare bit-identical values with the thresholds.
    if channel < 0:
        return np.float32(max(np.float32(depth[qy, qx] * np.float32(1000.0)), np.float32(0.0))
                          - np.float32(d * np.float32(1000.0)))
    return np.float32(np.float32(color[qy, qx, channel]) - np.float32(color[y, x, channel]))


@nb.njit(cache=True, parallel=True)
def _compute_features(depth, color, xs, ys, ds, offsets, channels, out):
    n = xs.shape[0]
    f = channels.shape[0]
    for i in nb.prange(n):
        for k in range(f):
            out[i, k] = feature_value(depth, color, xs[i], ys[i], ds[i], offsets[k, 0], offsets[k, 1], channels[k])


def compute_features(color: np.ndarray, depth: np.ndarray, kp: Keypoints, features: FeatureSet) -> np.ndarray:
    """(N, F) float32 feature vectors of the keypoints (depth features in mm, colour in levels)."""
    color, depth = check_rgbd(color, depth)
    out = np.empty((len(kp), features.count), dtype=np.float32)
    if len(kp):
        _compute_features(depth, color, kp.xs, kp.ys, kp.depth, features.offsets, features.channels, out)
    return out


@nb.njit(cache=True, parallel=True)
def route_kernel(depth, color, xs, ys, ds, offsets, channels, feature, threshold, left, leaf, roots, out):
    """Route keypoints through a forest (layout in ``policy.relocaliser.forest``), evaluating features lazily.

    Lives beside ``feature_value`` on purpose: numba's on-disk cache keys on
    the defining file, so a kernel that inlines ``feature_value`` from another
    module would keep a stale copy after ``feature_value`` changes.
    """
    n = xs.shape[0]
    lanes = 8
    n_groups = (n + lanes - 1) // lanes
    # Tree-major, so one tree's nodes stay cache-resident while all keypoints
    # descend it; and 8 keypoints descend together, so their independent
    # chains of dependent loads overlap (about 2x faster than one at a time).
    for t in range(roots.shape[0]):
        for g in nb.prange(n_groups):
            node = np.empty(lanes, dtype=np.int64)
            i0 = g * lanes
            m = min(lanes, n - i0)
            for lane in range(m):
                node[lane] = roots[t]
            active = m
            while active > 0:
                active = 0
                for lane in range(m):
                    nd = node[lane]
                    k = feature[nd]
                    if k >= 0:
                        i = i0 + lane
                        v = feature_value(depth, color, xs[i], ys[i], ds[i], offsets[k, 0], offsets[k, 1], channels[k])
                        node[lane] = left[nd] + (0 if v < threshold[nd] else 1)
                        active += 1
            for lane in range(m):
                out[i0 + lane, t] = leaf[node[lane]]
