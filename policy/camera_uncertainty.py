"""Camera uncertainty U_cu and the stop rule (paper, Sec. "Camera Uncertainty Component").

The observed RGB-D frame (taken at the unknown true pose) is compared with the
scene model rendered at the estimated pose: both are back-projected into
coloured point clouds in their camera frames and registered with multi-scale
coloured ICP (Park et al., ICCV 2017), initialised at identity. The relative
pose it finds, as (rotation degrees, translation centimetres), is U_cu; the
agent stops when both are strictly below lambda_cu = 5. A registration that
fails (no correspondences, no points) gives ``ICP_FAILED`` = 100 / 100: never
an exception.

Frames and units. ICP maps the observed camera frame (source) onto the
reference camera frame (target), so when it succeeds its transform is
``inv(estimate) @ truth`` and its rotation angle and translation length are
exactly the pose error of the estimate (``aclkit.conventions.pose_error``).

Two implementations of the same algorithm, chosen by ``ICPConfig.backend``:

* ``"open3d"``: Open3D's legacy ``registration_colored_icp``, called exactly as
  the original did (voxel down-sampling per scale, normals of both clouds from
  a radius of 2 x voxel with at most 30 neighbours, max correspondence
  distance = voxel, relative fitness / RMSE 1e-6). ``PAPER_ICP`` uses it on
  full-resolution clouds.
* ``"numba"``: our single-threaded re-implementation of the same steps (voxel
  averages, PCA normals, the target's intensity gradients, nearest neighbour
  within the correspondence distance, Gauss-Newton on the joint
  geometric/photometric residual with ``lambda_geometric`` = 0.968, Open3D's
  default). Neighbour searches use one hashed grid per target cloud and scale,
  built once and reused by normals, gradients and every iteration (no KD-tree
  rebuilds). Only the target's normals are computed: coloured ICP never reads
  the source's.

Speed comes from the inputs: ``max_focal_px`` subsamples pixels before
back-projection (a regular stride), so the clouds have about as many points as
the finest voxel grid can hold; the estimator renders the reference only at
those pixels. ``benchmarks/bench_camera_uncertainty.py`` measures both
configurations on the same pairs and how often their verdicts agree. On the
same full-resolution clouds the two backends agree to 1e-6 deg / cm.

Measured (acl-synthetic test scenes, 640x480, shared 2-core machine):
ours 16 ms single-threaded ICP + 11 ms (CPU) reference render per U_cu,
against 180 ms ICP + 35 ms render for the paper's configuration (about 9x);
verdicts agree on 95-97% of pairs (the rest sit in unstable registrations
near the 5 cm boundary), precision within noise of the paper configuration's.

Beyond the paper, ``min_reference_overlap`` (``CHECKED_ICP``) distrusts a
registration when too little of the model at the estimate is seen: in scenes
whose rooms repeat, a wrong estimate can align perfectly with the observation.

The stop rule is ``StopRule`` (end of this module), one definition read by the
environment (``policy.env``, live and cached), the pose lattice and the
analysis: ``PAPER_RULE`` is the paper's (U_cu < lambda_cu); ``CHECKED_RULE``
adds the overlap check; ``AMBIGUITY_RULE`` (ours) adds to that a re-measured
U_cu on finer clouds (``REFINE_ICP``) and refuses a frame that another of the
relocaliser's hypotheses, clearly elsewhere, explains as well. Its extra
renders and registrations run only for stop candidates.
``policy/stop_rule_analysis.py`` measures every rule's precision and recall.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numba as nb
import numpy as np

from aclkit.conventions import Intrinsics, invert_pose, pose_error, rotation_error_deg

# Depths and camera-frame coordinates beyond this are treated as invalid: they
# cannot be indoor geometry, and the hashed grids pack cell indices in 21 bits.
MAX_RANGE_M = 1000.0
LAMBDA_CU = 5.0  # the paper's stop threshold, cm and degrees


# ------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class ICPConfig:
    """Multi-scale coloured ICP. Metres, iterations per scale, pixels.

    voxel_sizes_m: voxel edge per scale, coarse to fine; also the maximum
        correspondence distance at that scale (the original's choice).
    iterations: maximum Gauss-Newton iterations per scale.
    normal_radius_factor, normal_max_nn: target normals from the at most
        ``normal_max_nn`` nearest points within ``factor x voxel``.
    relative_fitness, relative_rmse: a scale stops when both change less than
        this between iterations (Open3D's ``ICPConvergenceCriteria``).
    lambda_geometric: weight of the point-to-plane term against the
        photometric one (Open3D's default; the original kept it).
    backend: "numba" (ours) or "open3d" (Open3D's legacy pipeline).
    max_focal_px: subsample pixels with the smallest integer stride that
        brings the focal length to at most this (None: every pixel). The
        stride is taken from the image's own intrinsics, so 640x480 at
        fx = 480 and 320x240 at fx = 240 get the same angular sampling.
    source_normals: also estimate the source's normals ("open3d" only). The
        original did; coloured ICP ignores them, so it only costs time.
    min_reference_overlap: distrust a registration in which fewer than this
        share of the reference's points (finest voxel grid) have an observed
        point within the finest correspondence distance once aligned: the
        model predicts surfaces at the estimate that the camera does not see.
        0 (the paper's rule) never distrusts; see ``CHECKED_ICP``.
    """

    voxel_sizes_m: tuple[float, ...] = (0.16, 0.08, 0.04)
    iterations: tuple[int, ...] = (30, 20, 10)
    normal_radius_factor: float = 2.0
    normal_max_nn: int = 30
    relative_fitness: float = 1e-6
    relative_rmse: float = 1e-6
    lambda_geometric: float = 0.968
    backend: str = "numba"
    max_focal_px: float | None = 120.0
    source_normals: bool = False
    min_reference_overlap: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "voxel_sizes_m", tuple(float(v) for v in self.voxel_sizes_m))
        object.__setattr__(self, "iterations", tuple(int(i) for i in self.iterations))
        if not self.voxel_sizes_m or len(self.voxel_sizes_m) != len(self.iterations):
            raise ValueError(f"ICPConfig: voxel_sizes_m {self.voxel_sizes_m} and iterations {self.iterations} "
                             "must be non-empty and of the same length")
        if not all(1e-3 <= v <= 10.0 for v in self.voxel_sizes_m):
            raise ValueError(f"ICPConfig.voxel_sizes_m must lie in [0.001, 10] m, got {self.voxel_sizes_m}")
        if not all(i >= 0 for i in self.iterations):
            raise ValueError(f"ICPConfig.iterations must be >= 0, got {self.iterations}")
        if not self.normal_radius_factor > 0 or self.normal_max_nn < 3:
            raise ValueError("ICPConfig: normal_radius_factor must be positive and normal_max_nn >= 3")
        if not (self.relative_fitness >= 0 and self.relative_rmse >= 0):
            raise ValueError("ICPConfig: relative_fitness and relative_rmse must be >= 0")
        if not 0.0 <= self.lambda_geometric <= 1.0:
            raise ValueError(f"ICPConfig.lambda_geometric must lie in [0, 1], got {self.lambda_geometric}")
        if self.backend not in ("numba", "open3d"):
            raise ValueError(f"ICPConfig.backend must be 'numba' or 'open3d', got {self.backend!r}")
        if self.max_focal_px is not None and not self.max_focal_px > 0:
            raise ValueError(f"ICPConfig.max_focal_px must be positive or None, got {self.max_focal_px}")
        if not 0.0 <= self.min_reference_overlap <= 1.0:
            raise ValueError(f"ICPConfig.min_reference_overlap must lie in [0, 1], got {self.min_reference_overlap}")


# The original's configuration: Open3D, every pixel, normals of both clouds.
PAPER_ICP = ICPConfig(backend="open3d", max_focal_px=None, source_normals=True)
# Ours: same algorithm and parameters on pixels subsampled to fx <= 120 (a
# stride of 4 at 640x480), single-threaded. Chosen with
# benchmarks/bench_camera_uncertainty.py (timings and verdict agreement there).
DEFAULT_ICP = ICPConfig()
# Ours plus the reference-overlap check (beyond the paper): a registration in
# which under 80% of the model's points at the estimate are seen is a failure.
# In rooms that repeat (a shared furniture set, symmetric walls) the model at
# a wrong estimate can align with the observation; what differs between the
# twins (doors, walls, other furniture) is then predicted but not observed.
# 0.8 was chosen on two test scenes (precision at 5/5 86.5% -> 94.8%, 5 of
# 439 true positives lost); over 4500 samples in 7 acl-synthetic test scenes
# it raises precision from 85.1% to 90.6% (87.9% on the 5 scenes not used to
# choose it, from 84.3%). Exact 90/180-degree twins with the same furniture
# stay indistinguishable from one frame.
CHECKED_ICP = ICPConfig(min_reference_overlap=0.8)


# ------------------------------------------------------------------ the result


@dataclass(frozen=True)
class CameraUncertainty:
    """U_cu: the relative pose ICP finds between observation and reference.

    rotation_deg: its rotation angle in degrees; translation_cm: its
    translation length in centimetres; converged: False when the registration
    failed (then both are 100).
    """

    rotation_deg: float
    translation_cm: float
    converged: bool

    def confident(self, cm: float = LAMBDA_CU, deg: float = LAMBDA_CU) -> bool:
        """The stop rule: both strictly below the thresholds (a failed registration never is)."""
        return self.converged and self.rotation_deg < deg and self.translation_cm < cm


ICP_FAILED = CameraUncertainty(100.0, 100.0, False)


# ------------------------------------------------------------------ pixels -> clouds


def pixel_stride(intr: Intrinsics, config: ICPConfig) -> int:
    """Pixel stride that brings the focal length to at most ``config.max_focal_px`` (1: every pixel)."""
    if config.max_focal_px is None:
        return 1
    return max(1, math.ceil(max(intr.fx, intr.fy) / config.max_focal_px - 1e-9))


def _offset(stride: int) -> int:
    return stride // 2  # the sample nearest the centre of each stride x stride block


def strided_intrinsics(intr: Intrinsics, stride: int) -> Intrinsics:
    """Intrinsics of the image ``img[o::stride, o::stride]`` (o = stride // 2): the same rays.

    A full-image pixel u = stride * u' + o has its centre at stride * u' + o + 0.5;
    the strided image's pixel u' has its centre at u' + 0.5, so its principal
    point is (c - o - 0.5) / stride + 0.5.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if stride == 1:
        return intr
    o = _offset(stride)
    return Intrinsics(len(range(o, intr.width, stride)), len(range(o, intr.height, stride)),
                      intr.fx / stride, intr.fy / stride,
                      (intr.cx - o - 0.5) / stride + 0.5, (intr.cy - o - 0.5) / stride + 0.5)


def subsample(image: np.ndarray, stride: int) -> np.ndarray:
    """The pixels of ``image`` (H, W[, C]) that ``strided_intrinsics(intr, stride)`` describes."""
    if stride == 1:
        return image
    o = _offset(stride)
    return image[o::stride, o::stride]


@nb.njit(cache=True)
def _backproject(color, depth, stride, offset, fx, fy, cx, cy, max_range):
    h, w = depth.shape
    n = len(range(offset, h, stride)) * len(range(offset, w, stride))
    pts = np.empty((n, 3))
    cols = np.empty((n, 3))
    k = 0
    for v in range(offset, h, stride):
        ry = (v + 0.5 - cy) / fy
        for u in range(offset, w, stride):
            d = float(depth[v, u])
            if not (d > 0.0 and d < max_range):  # also drops NaN and inf
                continue
            x = (u + 0.5 - cx) / fx * d
            y = ry * d
            if abs(x) >= max_range or abs(y) >= max_range:
                continue
            pts[k, 0], pts[k, 1], pts[k, 2] = x, y, d
            for c in range(3):
                cols[k, c] = color[v, u, c] / 255.0
            k += 1
    return pts[:k], cols[:k]


def colored_cloud(color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                  stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project an RGB-D image into camera-frame points (N, 3) and colours (N, 3) in [0, 1], float64.

    Only the pixels ``subsample`` keeps for ``stride`` are used. Pixels with a depth that is not
    finite, not positive or beyond ``MAX_RANGE_M`` are dropped (0 is the format's "no depth").
    """
    _check_frame(color, depth, intr, "RGB-D frame")
    return _backproject(np.asarray(color), np.asarray(depth), stride, _offset(stride), intr.fx, intr.fy, intr.cx,
                        intr.cy, MAX_RANGE_M)


def _check_frame(color: np.ndarray, depth: np.ndarray, intr: Intrinsics, what: str) -> None:
    shape = (intr.height, intr.width)
    if np.shape(depth) != shape or np.shape(color) != shape + (3,):
        raise ValueError(f"{what}: colour {np.shape(color)} / depth {np.shape(depth)} do not match the "
                         f"intrinsics {intr.height}x{intr.width}")


# ------------------------------------------------------------------ hashed grids (numba)
# Cell indices (ix, iy, iz) are packed into one int64 key, 21 bits each after
# an offset; keys live in an open-addressing table (linear probing). Points
# are bounded by MAX_RANGE_M and cells are >= 1 mm, so indices fit.

_KEY_OFFSET = 1 << 20
_EMPTY = -1


@nb.njit(cache=True, inline="always")
def _pack(ix, iy, iz):
    return ((ix + _KEY_OFFSET) << 42) | ((iy + _KEY_OFFSET) << 21) | (iz + _KEY_OFFSET)


@nb.njit(cache=True, inline="always")
def _slot(key, mask):
    # MurmurHash3's 64-bit finaliser (wrapping int64 arithmetic): every key bit reaches the low
    # bits the mask keeps, so cells differing only in x or y do not collide.
    h = key ^ (key >> 33)
    h *= np.int64(-49064778989728563)  # 0xff51afd7ed558ccd
    h ^= h >> 33
    h *= np.int64(-4265267296055464877)  # 0xc4ceb9fe1a85ec53
    h ^= h >> 33
    return h & mask


@nb.njit(cache=True)
def _new_table(n):
    cap = 16
    while cap < 2 * n:
        cap *= 2
    return np.full(cap, _EMPTY, np.int64), np.empty(cap, np.int64)


@nb.njit(cache=True, inline="always")
def _insert(keys, values, key, value):
    """The value stored under ``key``, inserting ``value`` when absent; and whether it was inserted."""
    mask = len(keys) - 1
    s = _slot(key, mask)
    while True:
        k = keys[s]
        if k == key:
            return values[s], False
        if k == _EMPTY:
            keys[s] = key
            values[s] = value
            return value, True
        s = (s + 1) & mask


@nb.njit(cache=True, inline="always")
def _lookup(keys, values, key):
    mask = len(keys) - 1
    s = _slot(key, mask)
    while True:
        k = keys[s]
        if k == key:
            return values[s]
        if k == _EMPTY:
            return -1
        s = (s + 1) & mask


@nb.njit(cache=True)
def _voxel_down(points, colors, voxel):
    """Open3D's ``voxel_down_sample``: mean point and colour per voxel of a grid whose corner is
    half a voxel below the cloud's minimum. Voxels come out in first-seen order."""
    n = len(points)
    lo = np.empty(3)
    for a in range(3):
        lo[a] = points[0, a] if n else 0.0
    for i in range(n):
        for a in range(3):
            lo[a] = min(lo[a], points[i, a])
    for a in range(3):
        lo[a] -= 0.5 * voxel
    keys, values = _new_table(n)
    vid = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        key = _pack(np.int64(math.floor((points[i, 0] - lo[0]) / voxel)),
                    np.int64(math.floor((points[i, 1] - lo[1]) / voxel)),
                    np.int64(math.floor((points[i, 2] - lo[2]) / voxel)))
        v, new = _insert(keys, values, key, m)
        if new:
            m += 1
        vid[i] = v
    psum = np.zeros((m, 3))
    csum = np.zeros((m, 3))
    count = np.zeros(m)
    for i in range(n):
        v = vid[i]
        count[v] += 1.0
        for a in range(3):
            psum[v, a] += points[i, a]
            csum[v, a] += colors[i, a]
    for v in range(m):
        for a in range(3):
            psum[v, a] /= count[v]
            csum[v, a] /= count[v]
    return psum, csum


@nb.njit(cache=True)
def _grid(points, cell):
    """Points bucketed by cell (CSR): hash table key -> cell id, ``start`` (cells + 1,), ``order`` (N,)."""
    n = len(points)
    keys, values = _new_table(n)
    cid = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        key = _pack(np.int64(math.floor(points[i, 0] / cell)), np.int64(math.floor(points[i, 1] / cell)),
                    np.int64(math.floor(points[i, 2] / cell)))
        c, new = _insert(keys, values, key, m)
        if new:
            m += 1
        cid[i] = c
    start = np.zeros(m + 1, np.int64)
    for i in range(n):
        start[cid[i] + 1] += 1
    for c in range(m):
        start[c + 1] += start[c]
    fill = start[:m].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cid[i]]] = i
        fill[cid[i]] += 1
    return keys, values, start, order


@nb.njit(cache=True)
def _neighbours(q0, q1, q2, points, keys, values, start, order, cell, radius, out_idx, out_d2):
    """Points within ``radius`` of q (cell >= 2 radius, so at most 2 cells per axis); returns the count."""
    r2 = radius * radius
    k = 0
    for ix in range(np.int64(math.floor((q0 - radius) / cell)), np.int64(math.floor((q0 + radius) / cell)) + 1):
        for iy in range(np.int64(math.floor((q1 - radius) / cell)), np.int64(math.floor((q1 + radius) / cell)) + 1):
            for iz in range(np.int64(math.floor((q2 - radius) / cell)),
                            np.int64(math.floor((q2 + radius) / cell)) + 1):
                c = _lookup(keys, values, _pack(ix, iy, iz))
                if c < 0:
                    continue
                for j in range(start[c], start[c + 1]):
                    p = order[j]
                    d0 = points[p, 0] - q0
                    d1 = points[p, 1] - q1
                    d2 = points[p, 2] - q2
                    d = d0 * d0 + d1 * d1 + d2 * d2
                    if d < r2:
                        out_idx[k] = p
                        out_d2[k] = d
                        k += 1
    return k


@nb.njit(cache=True, inline="always")
def _nearest(q0, q1, q2, points, keys, values, start, order, cell, radius):
    """Index of the nearest point strictly within ``radius`` of q, or -1; and its squared distance."""
    best = -1
    best_d = radius * radius
    for ix in range(np.int64(math.floor((q0 - radius) / cell)), np.int64(math.floor((q0 + radius) / cell)) + 1):
        for iy in range(np.int64(math.floor((q1 - radius) / cell)), np.int64(math.floor((q1 + radius) / cell)) + 1):
            for iz in range(np.int64(math.floor((q2 - radius) / cell)),
                            np.int64(math.floor((q2 + radius) / cell)) + 1):
                c = _lookup(keys, values, _pack(ix, iy, iz))
                if c < 0:
                    continue
                for j in range(start[c], start[c + 1]):
                    p = order[j]
                    d0 = points[p, 0] - q0
                    d1 = points[p, 1] - q1
                    d2 = points[p, 2] - q2
                    d = d0 * d0 + d1 * d1 + d2 * d2
                    if d < best_d:
                        best_d = d
                        best = p
    return best, best_d


@nb.njit(cache=True)
def _keep_nearest(idx, d2, k, max_nn):
    """Reorder so the ``max_nn`` nearest of the first ``k`` candidates come first; returns the kept count."""
    if k <= max_nn:
        return k
    o = np.argsort(d2[:k])[:max_nn]
    sel = idx[:k][o].copy()
    idx[:max_nn] = sel
    return max_nn


@nb.njit(cache=True, inline="always")
def _cross_norm2(a0, a1, a2, b0, b1, b2):
    x0, x1, x2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    return x0, x1, x2, x0 * x0 + x1 * x1 + x2 * x2


@nb.njit(cache=True)
def _smallest_eigenvector(c00, c01, c02, c11, c12, c22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix; (0, 0, 0) if undefined.

    Eigenvalue in closed form (trigonometric solution of the characteristic
    cubic), eigenvector as the longest cross product of two rows of A - lambda I.
    """
    scale = max(abs(c00), abs(c01), abs(c02), abs(c11), abs(c12), abs(c22))
    if scale <= 0.0:
        return 0.0, 0.0, 0.0
    a00, a01, a02, a11, a12, a22 = c00 / scale, c01 / scale, c02 / scale, c11 / scale, c12 / scale, c22 / scale
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0
    if p2 <= 1e-30:
        return 0.0, 0.0, 0.0  # a multiple of the identity: no preferred direction
    p = math.sqrt(p2)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half = min(1.0, max(-1.0, det / (2.0 * p * p2)))
    lam = q + 2.0 * p * math.cos(math.acos(half) / 3.0 + 2.0 * math.pi / 3.0)  # the smallest root
    r00, r11, r22 = a00 - lam, a11 - lam, a22 - lam
    x0, x1, x2, best = _cross_norm2(r00, a01, a02, a01, r11, a12)
    y0, y1, y2, n2 = _cross_norm2(r00, a01, a02, a02, a12, r22)
    if n2 > best:
        x0, x1, x2, best = y0, y1, y2, n2
    y0, y1, y2, n2 = _cross_norm2(a01, r11, a12, a02, a12, r22)
    if n2 > best:
        x0, x1, x2, best = y0, y1, y2, n2
    if best <= 0.0:
        return 0.0, 0.0, 0.0
    inv = 1.0 / math.sqrt(best)
    return x0 * inv, x1 * inv, x2 * inv


@nb.njit(cache=True)
def _point_features(i, points, intensity, fgrid, normal_radius, normal_nn, ggrid, grad_radius, grad_nn, idx, d2,
                    normals, grads):
    """Normal and intensity gradient of target point i, written into ``normals[i]`` and ``grads[i]``.

    Normal: PCA of the ``normal_nn`` nearest points within ``normal_radius``
    ((0, 0, 1) when fewer than 3), as Open3D's ``EstimateNormals``. Gradient:
    least squares over the ``grad_nn`` nearest within ``grad_radius`` of the
    intensity differences against the neighbours' offsets projected on the
    tangent plane, plus the orthogonality constraint row (k - 1) * normal
    (0 when fewer than 4 neighbours), as Open3D's ``InitializePointCloudForColoredICP``.
    ``fgrid`` / ``ggrid`` are ``_grid`` tables with cells of twice each radius; idx and d2 are scratch.
    """
    fk, fv, fs, fo = fgrid
    q0, q1, q2 = points[i, 0], points[i, 1], points[i, 2]
    k = _neighbours(q0, q1, q2, points, fk, fv, fs, fo, 2.0 * normal_radius, normal_radius, idx, d2)
    k = _keep_nearest(idx, d2, k, normal_nn)
    n0, n1, n2 = 0.0, 0.0, 0.0
    if k >= 3:
        s0 = s1 = s2 = s00 = s01 = s02 = s11 = s12 = s22 = 0.0
        for j in range(k):
            p = idx[j]
            x, y, z = points[p, 0], points[p, 1], points[p, 2]
            s0 += x
            s1 += y
            s2 += z
            s00 += x * x
            s01 += x * y
            s02 += x * z
            s11 += y * y
            s12 += y * z
            s22 += z * z
        m0, m1, m2 = s0 / k, s1 / k, s2 / k
        n0, n1, n2 = _smallest_eigenvector(s00 / k - m0 * m0, s01 / k - m0 * m1, s02 / k - m0 * m2,
                                           s11 / k - m1 * m1, s12 / k - m1 * m2, s22 / k - m2 * m2)
    if n0 == 0.0 and n1 == 0.0 and n2 == 0.0:
        n2 = 1.0
    normals[i, 0], normals[i, 1], normals[i, 2] = n0, n1, n2
    grads[i, 0], grads[i, 1], grads[i, 2] = 0.0, 0.0, 0.0
    if not (normal_radius == grad_radius and normal_nn == grad_nn):
        gk, gv, gs, go = ggrid
        k = _neighbours(q0, q1, q2, points, gk, gv, gs, go, 2.0 * grad_radius, grad_radius, idx, d2)
        k = _keep_nearest(idx, d2, k, grad_nn)
    if k < 4:
        return
    # normal equations A^T A x = A^T b, symmetric: six distinct entries
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0
    v0 = v1 = v2 = 0.0
    for j in range(k):
        p = idx[j]
        if p == i:
            continue
        e0, e1, e2 = points[p, 0] - q0, points[p, 1] - q1, points[p, 2] - q2
        dn = e0 * n0 + e1 * n1 + e2 * n2
        a0, a1, a2 = e0 - dn * n0, e1 - dn * n1, e2 - dn * n2  # neighbour offset in the tangent plane
        b = intensity[p] - intensity[i]
        m00 += a0 * a0
        m01 += a0 * a1
        m02 += a0 * a2
        m11 += a1 * a1
        m12 += a1 * a2
        m22 += a2 * a2
        v0 += a0 * b
        v1 += a1 * b
        v2 += a2 * b
    w2 = float(k - 1) ** 2
    m00 += w2 * n0 * n0
    m01 += w2 * n0 * n1
    m02 += w2 * n0 * n2
    m11 += w2 * n1 * n1
    m12 += w2 * n1 * n2
    m22 += w2 * n2 * n2
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    det = m00 * c00 + m01 * c01 + m02 * c02
    if not abs(det) > 1e-300:
        return  # degenerate neighbourhood: no gradient
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    g0 = (c00 * v0 + c01 * v1 + c02 * v2) / det
    g1 = (c01 * v0 + c11 * v1 + c12 * v2) / det
    g2 = (c02 * v0 + c12 * v1 + c22 * v2) / det
    if math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2):
        grads[i, 0], grads[i, 1], grads[i, 2] = g0, g1, g2


@nb.njit(cache=True)
def _linearise(src, src_int, T, tgt, tgt_int, cgrid, max_dist, features, lambda_geometric):
    """Correspondences of the source moved by T (nearest target point within ``max_dist``) and the
    Gauss-Newton system of the coloured-ICP residuals over them (Park et al. 2017, Open3D's form).

    ``cgrid``: ``_grid`` of the target with cells of 2 x max_dist. ``features`` holds the target's
    normals and gradients, computed on a point's first correspondence (``_point_features``: the
    same values as computing all up front, for the points that are ever matched).
    Returns JTJ (6, 6), JTr (6,), the correspondence count and the sum of their squared distances.
    The unknowns are (rx, ry, rz, tx, ty, tz) of a small motion applied after T.
    """
    keys, values, start, order = cgrid
    cell = 2.0 * max_dist
    (done, tgt_n, tgt_g, fgrid, normal_radius, normal_nn, ggrid, grad_radius, grad_nn, idx, d2) = features
    sg = math.sqrt(lambda_geometric)
    sp = math.sqrt(1.0 - lambda_geometric)
    jtj = np.zeros((6, 6))
    jtr = np.zeros(6)
    j = np.empty(6)
    n_corr = 0
    err2 = 0.0
    for i in range(len(src)):
        x, y, z = src[i, 0], src[i, 1], src[i, 2]
        v0 = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        v1 = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        v2 = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        t, d = _nearest(v0, v1, v2, tgt, keys, values, start, order, cell, max_dist)
        if t < 0:
            continue
        n_corr += 1
        err2 += d
        if not done[t]:
            _point_features(t, tgt, tgt_int, fgrid, normal_radius, normal_nn, ggrid, grad_radius, grad_nn, idx, d2,
                            tgt_n, tgt_g)
            done[t] = True
        n0, n1, n2 = tgt_n[t, 0], tgt_n[t, 1], tgt_n[t, 2]
        e0, e1, e2 = v0 - tgt[t, 0], v1 - tgt[t, 1], v2 - tgt[t, 2]
        dn = e0 * n0 + e1 * n1 + e2 * n2
        # geometric: point-to-plane
        j[0] = sg * (v1 * n2 - v2 * n1)
        j[1] = sg * (v2 * n0 - v0 * n2)
        j[2] = sg * (v0 * n1 - v1 * n0)
        j[3] = sg * n0
        j[4] = sg * n1
        j[5] = sg * n2
        r = sg * dn
        for a in range(6):
            jtr[a] += j[a] * r
            for b in range(a, 6):
                jtj[a, b] += j[a] * j[b]
        # photometric: source intensity against the target's tangent-plane intensity model
        g0, g1, g2 = tgt_g[t, 0], tgt_g[t, 1], tgt_g[t, 2]
        p0, p1, p2 = e0 - dn * n0, e1 - dn * n1, e2 - dn * n2  # (vs projected) - vt
        predicted = g0 * p0 + g1 * p1 + g2 * p2 + tgt_int[t]
        gn = g0 * n0 + g1 * n1 + g2 * n2
        m0, m1, m2 = -(g0 - gn * n0), -(g1 - gn * n1), -(g2 - gn * n2)  # -(I - n n^T) g
        j[0] = sp * (v1 * m2 - v2 * m1)
        j[1] = sp * (v2 * m0 - v0 * m2)
        j[2] = sp * (v0 * m1 - v1 * m0)
        j[3] = sp * m0
        j[4] = sp * m1
        j[5] = sp * m2
        r = sp * (src_int[i] - predicted)
        for a in range(6):
            jtr[a] += j[a] * r
            for b in range(a, 6):
                jtj[a, b] += j[a] * j[b]
    for a in range(6):
        for b in range(a):
            jtj[a, b] = jtj[b, a]
    return jtj, jtr, n_corr, err2


@nb.njit(cache=True)
def _matched_share(query, T, base, radius):
    """Share of the ``query`` points that, moved by T, have a ``base`` point strictly within ``radius``."""
    if len(query) == 0:
        return 0.0
    keys, values, start, order = _grid(base, 2.0 * radius)
    hit = 0
    for i in range(len(query)):
        x, y, z = query[i, 0], query[i, 1], query[i, 2]
        v0 = T[0, 0] * x + T[0, 1] * y + T[0, 2] * z + T[0, 3]
        v1 = T[1, 0] * x + T[1, 1] * y + T[1, 2] * z + T[1, 3]
        v2 = T[2, 0] * x + T[2, 1] * y + T[2, 2] * z + T[2, 3]
        j, _ = _nearest(v0, v1, v2, base, keys, values, start, order, 2.0 * radius, radius)
        if j >= 0:
            hit += 1
    return hit / len(query)


# ------------------------------------------------------------------ ICP drivers


class _RegistrationFailed(Exception):
    """The registration cannot go on (no points, no correspondences, a non-finite step)."""


@nb.njit(cache=True)
def _solve6(a, b):
    """Solve the symmetric 6x6 system a x = b by Gaussian elimination with partial pivoting.

    A pivot below 1e-12 of the largest diagonal entry (a degenerate system, such as a single
    plane) leaves that unknown at 0 instead of blowing the step up.
    """
    m = a.copy()
    x = b.copy()
    n = 6
    tol = 1e-12 * max(1e-300, np.max(np.abs(np.diag(a))))
    perm_ok = np.ones(n, np.bool_)
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(m[r, c]) > abs(m[p, c]):
                p = r
        if p != c:
            for k in range(n):
                m[c, k], m[p, k] = m[p, k], m[c, k]
            x[c], x[p] = x[p], x[c]
        if abs(m[c, c]) <= tol:
            perm_ok[c] = False
            continue
        for r in range(c + 1, n):
            f = m[r, c] / m[c, c]
            if f != 0.0:
                for k in range(c, n):
                    m[r, k] -= f * m[c, k]
                x[r] -= f * x[c]
    out = np.zeros(n)
    for c in range(n - 1, -1, -1):
        if not perm_ok[c]:
            continue
        acc = x[c]
        for k in range(c + 1, n):
            acc -= m[c, k] * out[k]
        out[c] = acc / m[c, c]
    return out


@nb.njit(cache=True)
def _motion(x):
    """(rx, ry, rz, tx, ty, tz) -> 4x4 with R = Rz(rz) Ry(ry) Rx(rx) (Open3D's TransformVector6dToMatrix4d)."""
    cx, sx = math.cos(x[0]), math.sin(x[0])
    cy, sy = math.cos(x[1]), math.sin(x[1])
    cz, sz = math.cos(x[2]), math.sin(x[2])
    out = np.eye(4)
    out[0, 0] = cz * cy
    out[0, 1] = cz * sy * sx - sz * cx
    out[0, 2] = cz * sy * cx + sz * sx
    out[1, 0] = sz * cy
    out[1, 1] = sz * sy * sx + cz * cx
    out[1, 2] = sz * sy * cx - cz * sx
    out[2, 0] = -sy
    out[2, 1] = cy * sx
    out[2, 2] = cy * cx
    out[0, 3], out[1, 3], out[2, 3] = x[3], x[4], x[5]
    return out


@nb.njit(cache=True)
def _register_scale(T, s_pts, s_col, t_pts, t_col, voxel, iterations, normal_radius, normal_nn, lambda_geometric,
                    relative_fitness, relative_rmse):
    """One scale of coloured ICP from T, as Open3D's ``RegistrationColoredICP`` runs it.

    Returns (T, status): status 0 = done, 1 = an empty cloud or no correspondences to
    estimate a step from (Open3D raises there), 2 = a non-finite step.
    """
    if len(s_pts) == 0 or len(t_pts) == 0:
        return T, 1
    s_int = (s_col[:, 0] + s_col[:, 1] + s_col[:, 2]) / 3.0
    t_int = (t_col[:, 0] + t_col[:, 1] + t_col[:, 2]) / 3.0
    n = len(t_pts)
    # Open3D takes the intensity gradients from the 30 nearest within 2 x max correspondence distance.
    grad_radius, grad_nn = 2.0 * voxel, 30
    fgrid = _grid(t_pts, 2.0 * normal_radius)
    ggrid = fgrid if grad_radius == normal_radius else _grid(t_pts, 2.0 * grad_radius)
    features = (np.zeros(n, np.bool_), np.zeros((n, 3)), np.zeros((n, 3)), fgrid, normal_radius, normal_nn, ggrid,
                grad_radius, grad_nn, np.empty(n, np.int64), np.empty(n))
    cgrid = _grid(t_pts, 2.0 * voxel)
    jtj, jtr, n_corr, err2 = _linearise(s_pts, s_int, T, t_pts, t_int, cgrid, voxel, features, lambda_geometric)
    fitness = n_corr / len(s_pts)
    rmse = math.sqrt(err2 / n_corr) if n_corr else 0.0
    for _ in range(iterations):
        if n_corr == 0:
            return T, 1
        step = _solve6(jtj, -jtr)
        for a in range(6):
            if not math.isfinite(step[a]):
                return T, 2
        T = _motion(step) @ T
        jtj, jtr, n_corr, err2 = _linearise(s_pts, s_int, T, t_pts, t_int, cgrid, voxel, features, lambda_geometric)
        new_fitness = n_corr / len(s_pts)
        new_rmse = math.sqrt(err2 / n_corr) if n_corr else 0.0
        done = abs(new_fitness - fitness) < relative_fitness and abs(new_rmse - rmse) < relative_rmse
        fitness, rmse = new_fitness, new_rmse
        if done:
            break
    return T, 0


def _icp_numba(src_pts, src_col, tgt_pts, tgt_col, config: ICPConfig):
    """The transform and the last scale's voxel clouds (source, target)."""
    T = np.eye(4)
    for voxel, iterations in zip(config.voxel_sizes_m, config.iterations):
        s_pts, s_col = _voxel_down(src_pts, src_col, voxel)
        t_pts, t_col = _voxel_down(tgt_pts, tgt_col, voxel)
        T, status = _register_scale(T, s_pts, s_col, t_pts, t_col, voxel, iterations,
                                    config.normal_radius_factor * voxel, config.normal_max_nn,
                                    config.lambda_geometric, config.relative_fitness, config.relative_rmse)
        if status:
            raise _RegistrationFailed("no correspondences" if status == 1 else "non-finite step")
    return T, s_pts, t_pts


def _icp_open3d(src_pts, src_col, tgt_pts, tgt_col, config: ICPConfig) -> np.ndarray:
    """The original's loop over Open3D's legacy pipeline."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def cloud(p, c):
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(p)
        pc.colors = o3d.utility.Vector3dVector(c)
        return pc

    source, target = cloud(src_pts, src_col), cloud(tgt_pts, tgt_col)
    T = np.eye(4)
    for voxel, iterations in zip(config.voxel_sizes_m, config.iterations):
        s = source.voxel_down_sample(voxel)
        t = target.voxel_down_sample(voxel)
        if len(s.points) == 0 or len(t.points) == 0:
            raise _RegistrationFailed("a cloud is empty")
        param = o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_factor * voxel,
                                                     max_nn=config.normal_max_nn)
        if config.source_normals:
            s.estimate_normals(param)
        t.estimate_normals(param)
        try:
            result = reg.registration_colored_icp(
                s, t, voxel, T, reg.TransformationEstimationForColoredICP(lambda_geometric=config.lambda_geometric),
                reg.ICPConvergenceCriteria(relative_fitness=config.relative_fitness,
                                           relative_rmse=config.relative_rmse, max_iteration=iterations))
        except RuntimeError as e:  # Open3D raises on an empty correspondence set
            raise _RegistrationFailed(str(e)) from e
        T = np.asarray(result.transformation)
    voxel = config.voxel_sizes_m[-1]  # Open3D's voxel averages are _voxel_down's
    return T, _voxel_down(src_pts, src_col, voxel)[0], _voxel_down(tgt_pts, tgt_col, voxel)[0]


@dataclass(frozen=True)
class Registration:
    """What ICP found between an observed (source) and a reference (target) cloud.

    transform: 4x4 taking observed camera-frame points onto the reference's
    frame (for a correct model: ``inv(estimate) @ truth``); None when the
    registration failed. reference_overlap: share of the reference's points on
    the finest voxel grid with an aligned observed point within the finest
    correspondence distance (0 when failed). source_overlap: the other way
    round, the share of the observed points with a reference point that close
    once aligned (ICP's fitness on the finest grid): what the camera sees that
    the model at the estimate does not explain (0 when failed).
    """

    transform: np.ndarray | None
    reference_overlap: float
    source_overlap: float = 0.0

    def uncertainty(self, min_reference_overlap: float = 0.0) -> CameraUncertainty:
        """U_cu: ICP_FAILED when the registration failed or its overlap is below the minimum."""
        if self.transform is None or self.reference_overlap < min_reference_overlap:
            return ICP_FAILED
        return uncertainty_from_transform(self.transform)


def register(src_pts: np.ndarray, src_col: np.ndarray, tgt_pts: np.ndarray, tgt_col: np.ndarray,
             config: ICPConfig = DEFAULT_ICP) -> Registration:
    """Multi-scale coloured ICP from identity of a source cloud onto a target cloud.

    Points (N, 3) metres, colours (N, 3) in [0, 1]. Never raises on a failed
    registration: its ``transform`` is None.
    """
    failed = Registration(None, 0.0)
    if len(src_pts) == 0 or len(tgt_pts) == 0:
        return failed
    fn = _icp_numba if config.backend == "numba" else _icp_open3d
    try:
        T, s_pts, t_pts = fn(src_pts, src_col, tgt_pts, tgt_col, config)
    except _RegistrationFailed:
        return failed
    if not np.all(np.isfinite(T)):
        return failed
    voxel = config.voxel_sizes_m[-1]
    overlap = _matched_share(t_pts, invert_pose(T), s_pts, voxel)
    return Registration(T, float(overlap), float(_matched_share(s_pts, T, t_pts, voxel)))


def uncertainty_from_transform(T: np.ndarray | None) -> CameraUncertainty:
    """U_cu of an ICP transform: rotation angle (deg) and translation length (cm); ICP_FAILED for None."""
    if T is None or not np.all(np.isfinite(T)):
        return ICP_FAILED
    return CameraUncertainty(rotation_error_deg(T[:3, :3], np.eye(3)), 100.0 * float(np.linalg.norm(T[:3, 3])), True)


def relative_pose_uncertainty(observed_color: np.ndarray, observed_depth: np.ndarray, reference_color: np.ndarray,
                              reference_depth: np.ndarray, intr: Intrinsics,
                              config: ICPConfig = DEFAULT_ICP) -> CameraUncertainty:
    """U_cu between an observed RGB-D frame and a reference frame taken with the same intrinsics.

    colour (H, W, 3) uint8, depth (H, W) metres with 0 (or NaN / inf) = no depth. Pixels are
    subsampled as ``config.max_focal_px`` asks. A failed registration (e.g. no valid depth,
    no overlap, or less reference overlap than ``config.min_reference_overlap``) gives
    ICP_FAILED; images that do not match ``intr`` raise ValueError.
    """
    _check_frame(observed_color, observed_depth, intr, "observed frame")
    _check_frame(reference_color, reference_depth, intr, "reference frame")
    stride = pixel_stride(intr, config)
    src = colored_cloud(observed_color, observed_depth, intr, stride)
    tgt = colored_cloud(reference_color, reference_depth, intr, stride)
    return register(*src, *tgt, config).uncertainty(config.min_reference_overlap)


# ------------------------------------------------------------------ against the scene model


def model_renderer(mesh_path: Path | str, intr: Intrinsics):
    """A ``MitsubaRenderer`` of the scene model ``<scene>/model/mesh.ply`` at ``intr``.

    The TSDF export is Open3D's PLY layout (double coordinates, normals), which
    the renderer's strict scene-mesh reader refuses, so it is rewritten in the
    scene-mesh format into a temporary file that lives only while Mitsuba loads it.
    Zero-area triangles (marching cubes leaves a few) are dropped: they hide
    nothing, and their barycentric colour interpolation is undefined.
    """
    from aclkit.fileio import write_mesh_ply
    from policy.renderer import MitsubaRenderer
    from policy.scene_model import read_mesh

    mesh = read_mesh(mesh_path)
    vertices = np.asarray(mesh.vertices, dtype=np.float32)
    triangles = np.asarray(mesh.triangles, dtype=np.int32)
    v = vertices.astype(np.float64)
    area2 = np.linalg.norm(np.cross(v[triangles[:, 1]] - v[triangles[:, 0]], v[triangles[:, 2]] - v[triangles[:, 0]]),
                           axis=1)
    triangles = triangles[area2 > 0.0]
    colors = (np.rint(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0) * 255).astype(np.uint8)
              if mesh.has_vertex_colors() else np.full(vertices.shape, 128, np.uint8))
    with tempfile.TemporaryDirectory(prefix="aclkit-model-") as tmp:
        path = Path(tmp) / "model.ply"
        write_mesh_ply(path, vertices, triangles, colors)
        return MitsubaRenderer(path, intr)


class CameraUncertaintyEstimator:
    """U_cu of pose estimates in one scene: renders the scene model at the estimate and registers.

    ``intr`` are the observed frames' intrinsics. The reference is rendered
    only at the pixels the configuration keeps, with one renderer reused for
    every call.
    """

    def __init__(self, scene_dir: Path | str, intr: Intrinsics, config: ICPConfig = DEFAULT_ICP):
        from aclkit.scene_format import SceneLayout
        from policy.scene_model import MESH_NAME

        self.intr, self.config = intr, config
        self.stride = pixel_stride(intr, config)
        self.sub_intr = strided_intrinsics(intr, self.stride)
        self.renderer = model_renderer(SceneLayout(scene_dir).scene_model / MESH_NAME, self.sub_intr)

    def reference(self, estimate_world_from_cam: np.ndarray):
        """The scene model rendered at the estimate, at the kept pixels (``self.sub_intr``)."""
        return self.renderer.render(estimate_world_from_cam)

    def register(self, observed_color: np.ndarray, observed_depth: np.ndarray,
                 estimate_world_from_cam: np.ndarray | None) -> Registration:
        """The registration of the observation onto the model at the estimate (failed without a finite one)."""
        _check_frame(observed_color, observed_depth, self.intr, "observed frame")
        if estimate_world_from_cam is None:
            return Registration(None, 0.0)
        estimate = np.asarray(estimate_world_from_cam, dtype=np.float64)
        if estimate.shape != (4, 4):
            raise ValueError(f"estimate_world_from_cam: expected a 4x4 matrix, got shape {estimate.shape}")
        if not np.all(np.isfinite(estimate)):
            return Registration(None, 0.0)
        ref = self.reference(estimate)
        src = colored_cloud(observed_color, observed_depth, self.intr, self.stride)
        tgt = colored_cloud(ref.color, ref.depth, self.sub_intr)
        return register(*src, *tgt, self.config)

    def __call__(self, observed_color: np.ndarray, observed_depth: np.ndarray,
                 estimate_world_from_cam: np.ndarray | None) -> CameraUncertainty:
        """U_cu of the estimate; ICP_FAILED when there is no (finite) estimate or ICP fails."""
        reg = self.register(observed_color, observed_depth, estimate_world_from_cam)
        return reg.uncertainty(self.config.min_reference_overlap)


# ------------------------------------------------------------------ the stop rule
# The paper stops when U_cu of the estimate is within lambda_cu. Measured over
# acl-synthetic test scenes (policy/stop_rule_analysis.py) that verdict is
# wrong about 15% of the time, for two reasons the rule below addresses:
# * ambiguity: in scenes whose rooms or furniture repeat, the model rendered at
#   a wrong estimate (the twin room, the table turned by 90 or 180 degrees)
#   aligns with the observation: ICP converges with a small U_cu. The
#   relocaliser then usually also proposes the right pose among its other
#   hypotheses, and that one aligns too. Two clearly different poses that both
#   explain the frame mean the frame does not tell which is right.
# * boundary noise: on the default stride-4 clouds U_cu's translation is off by
#   about 1 cm (median), so errors just above 5 cm are called within. A stop
#   candidate is measured again on stride-2 clouds (REFINE_ICP), which halves
#   that error, at a cost paid only by candidates.

# U_cu measured again for a stop candidate: the same algorithm and scales on
# pixels subsampled to fx <= 240 (a stride of 2 at 640x480).
REFINE_ICP = ICPConfig(max_focal_px=240.0)


@dataclass(frozen=True)
class RivalEvidence:
    """The ICP check of another hypothesis of the same frame.

    uncertainty: its U_cu; reference_overlap: of its registration;
    separation_deg, separation_cm: between its ICP-corrected pose and the
    judged estimate's (both ``estimate @ transform``), i.e. how far apart the
    two explanations of the frame are.
    """

    uncertainty: CameraUncertainty
    reference_overlap: float
    separation_deg: float
    separation_cm: float


@dataclass(frozen=True)
class StopEvidence:
    """What the stop rule reads for one estimate of one frame.

    uncertainty, reference_overlap, source_overlap: the estimate's U_cu and
    registration overlaps (the step's ICP configuration). refined: U_cu again
    with the rule's ``refine`` configuration; rivals: the ICP checks of the
    other hypotheses. Both None when not measured (they are measured only for
    stop candidates).
    """

    uncertainty: CameraUncertainty
    reference_overlap: float
    source_overlap: float
    refined: CameraUncertainty | None = None
    rivals: tuple[RivalEvidence, ...] | None = None


@dataclass(frozen=True)
class StopRule:
    """The stop rule: when the camera uncertainty says the estimate is right.

    The paper's rule (``PAPER_RULE``): U_cu strictly below ``cm`` and ``deg``
    (lambda_cu = 5). On top of it, each optional:

    min_reference_overlap, min_source_overlap: the estimate's registration
        must have at least these overlaps (``Registration``); 0 = no check.
    refine: a stop candidate's U_cu is measured again with this ICP
        configuration and that value must also be within the thresholds.
    check_rivals: a candidate is refused when another hypothesis of the frame
        passes the same check (converged, U_cu below ``rival_factor`` x the
        thresholds, the same overlap minimums) and its corrected pose lies more
        than ``rival_separation_cm`` or ``rival_separation_deg`` from the
        estimate's: the frame is ambiguous.
    """

    cm: float = LAMBDA_CU
    deg: float = LAMBDA_CU
    min_reference_overlap: float = 0.0
    min_source_overlap: float = 0.0
    refine: ICPConfig | None = None
    check_rivals: bool = False
    rival_factor: float = 1.0
    rival_separation_cm: float = 20.0
    rival_separation_deg: float = 20.0

    def __post_init__(self) -> None:
        if not (self.cm > 0 and self.deg > 0 and self.rival_factor > 0):
            raise ValueError("StopRule: cm, deg and rival_factor must be positive")
        for name in ("min_reference_overlap", "min_source_overlap"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"StopRule.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not (self.rival_separation_cm > 0 and self.rival_separation_deg > 0):
            raise ValueError("StopRule: rival separations must be positive")

    @property
    def needs_extra(self) -> bool:
        """Whether a candidate needs more than its own registration (a refinement or the rivals' checks)."""
        return self.refine is not None or self.check_rivals

    @property
    def reads_evidence(self) -> bool:
        """Whether the rule reads more than U_cu (overlaps, refinement, rivals): the paper's rule does not."""
        return self.needs_extra or self.min_reference_overlap > 0 or self.min_source_overlap > 0

    def with_thresholds(self, cm: float, deg: float) -> StopRule:
        return dataclasses.replace(self, cm=float(cm), deg=float(deg))

    def _passes(self, u: CameraUncertainty, reference_overlap: float, source_overlap: float | None,
                factor: float = 1.0) -> bool:
        return (u.confident(factor * self.cm, factor * self.deg) and reference_overlap >= self.min_reference_overlap
                and (source_overlap is None or source_overlap >= self.min_source_overlap))

    def candidate(self, e: StopEvidence) -> bool:
        """The estimate's own check (U_cu and overlaps): only candidates need the extra evidence."""
        return self._passes(e.uncertainty, e.reference_overlap, e.source_overlap)

    def fires(self, e: StopEvidence) -> bool:
        """The verdict. Raises ValueError when a candidate lacks evidence the rule needs."""
        if not self.candidate(e):
            return False
        if self.refine is not None:
            if e.refined is None:
                raise ValueError("StopRule.fires: the rule refines candidates but no refined U_cu was measured")
            if not e.refined.confident(self.cm, self.deg):
                return False
        if self.check_rivals:
            if e.rivals is None:
                raise ValueError("StopRule.fires: the rule checks rivals but they were not measured")
            if any(self.refused_by(r) for r in e.rivals):
                return False
        return True

    def refused_by(self, r: RivalEvidence) -> bool:
        """Whether this rival makes the frame ambiguous: far from the estimate and passing the check too."""
        far = r.separation_cm > self.rival_separation_cm or r.separation_deg > self.rival_separation_deg
        # Rivals' source overlap is not recorded: the reference-overlap minimum is the gate they share.
        return far and self._passes(r.uncertainty, r.reference_overlap, None, self.rival_factor)


# The paper's rule on our ICP.
PAPER_RULE = StopRule()
# The rule of CHECKED_ICP (the reference-overlap check alone, its 0.8 read off test scenes).
CHECKED_RULE = StopRule(min_reference_overlap=CHECKED_ICP.min_reference_overlap)
# Ours (beyond the paper): the reference-overlap check, the refined U_cu and the ambiguity check. Every
# setting was chosen on the 15 acl-synthetic train scenes only (policy/stop_rule_analysis.py --split train
# --grid, 3000 samples, seed 0), before any test-scene number of it was computed: of the grid (reference
# overlap 0..0.9 x source overlap 0..0.9 x refine or not x rivals off / at 1x / at 2x the thresholds) the
# rule with the highest recall at 5/5 whose train precision has a 95% Wilson lower bound >= 94% (the
# target). Train: 96.6% (366/379) at recall 65.5%, against the paper's rule 84.2% (416/494) at 74.4%.
# A source-overlap minimum only cost recall there, so it stays 0. Test numbers:
# benchmarks/results/stop_rule_figure4.json.
AMBIGUITY_RULE = StopRule(min_reference_overlap=0.8, refine=REFINE_ICP, check_rivals=True)
# The rules by name (policy.env.EnvConfig.stop_rule).
STOP_RULES = {"paper": PAPER_RULE, "checked": CHECKED_RULE, "ambiguity": AMBIGUITY_RULE}
# Where evidence is stored for later scoring (the analysis's rows, the pose lattice), the refined U_cu and
# the rivals are measured for every estimate with U_cu below this, whatever its overlaps: any rule with
# thresholds up to it can then be decided from what is stored.
STOP_EVIDENCE_BELOW = 20.0


@dataclass(frozen=True)
class StopDecision:
    """The stop rule's verdict with what it read and what the extra evidence cost (ms; 0 when none)."""

    stop: bool
    evidence: StopEvidence
    extra_ms: float


def lattice_stop_evidence(stop, node: int, heading: int, uncertainty: CameraUncertainty) -> StopEvidence:
    """``StopEvidence`` of a pose-lattice frame (``aclkit.uncertainty_format.LatticeStopEvidence``); hypothesis
    0's U_cu as stored. Refined U_cu and rivals are None where they were not measured."""
    refined = None
    if not math.isnan(float(stop.refined_deg[node, heading])):
        d, c = float(stop.refined_deg[node, heading]), float(stop.refined_cm[node, heading])
        refined = CameraUncertainty(d, c, max(d, c) < ICP_FAILED.rotation_deg)
    rivals = None
    if refined is not None:  # measured together
        rivals = []
        for r in range(stop.rival_deg.shape[2]):
            d, c = float(stop.rival_deg[node, heading, r]), float(stop.rival_cm[node, heading, r])
            if math.isnan(d):
                continue  # no such hypothesis
            rivals.append(RivalEvidence(CameraUncertainty(d, c, max(d, c) < ICP_FAILED.rotation_deg),
                                        float(stop.rival_overlap[node, heading, r]),
                                        float(stop.rival_separation_deg[node, heading, r]),
                                        float(stop.rival_separation_cm[node, heading, r])))
        rivals = tuple(rivals)
    return StopEvidence(uncertainty, float(stop.reference_overlap[node, heading]),
                        float(stop.source_overlap[node, heading]), refined, rivals)


def corrected_pose(estimate_world_from_cam: np.ndarray, reg: Registration) -> np.ndarray | None:
    """The pose the registration says the camera is at: ``estimate @ transform`` (None when failed)."""
    if reg.transform is None:
        return None
    return np.asarray(estimate_world_from_cam, np.float64) @ reg.transform


class StopRuleChecker:
    """The stop rule on one scene: the step's estimator, plus a refining one when the rule refines.

    ``estimator`` gives U_cu every step (and the rivals' checks); ``refiner``
    (same scene and intrinsics, ``rule.refine`` configuration) re-measures
    candidates. Extra renders and registrations run only for candidates.
    """

    def __init__(self, rule: StopRule, estimator: CameraUncertaintyEstimator,
                 refiner: CameraUncertaintyEstimator | None = None):
        if rule.refine is not None and (refiner is None or refiner.config != rule.refine):
            raise ValueError("StopRuleChecker: the rule refines candidates; pass an estimator with rule.refine")
        self.rule, self.estimator, self.refiner = rule, estimator, refiner

    @classmethod
    def for_scene(cls, scene_dir: Path | str, intr: Intrinsics, rule: StopRule,
                  icp: ICPConfig = DEFAULT_ICP) -> StopRuleChecker:
        refiner = CameraUncertaintyEstimator(scene_dir, intr, rule.refine) if rule.refine is not None else None
        return cls(rule, CameraUncertaintyEstimator(scene_dir, intr, icp), refiner)

    def primary(self, color: np.ndarray, depth: np.ndarray, estimate: np.ndarray | None) -> tuple[Registration,
                                                                                                 StopEvidence]:
        reg = self.estimator.register(color, depth, estimate)
        return reg, StopEvidence(reg.uncertainty(), reg.reference_overlap, reg.source_overlap)

    def extra(self, color: np.ndarray, depth: np.ndarray, estimate: np.ndarray, primary: Registration,
              alternatives: list[np.ndarray], refine: bool = True, rivals: bool = True,
              all_rivals: bool = True) -> tuple[CameraUncertainty | None, tuple[RivalEvidence, ...] | None]:
        """The refined U_cu and the rivals' checks of a candidate (each None when not asked for).

        ``all_rivals=False`` stops as soon as the verdict is known to be "no": after a refined U_cu outside
        the thresholds (rivals None), or at the first rival that refuses.
        """
        refined = None
        if refine and self.refiner is not None:
            refined = self.refiner(color, depth, estimate)
            if not all_rivals and not refined.confident(self.rule.cm, self.rule.deg):
                return refined, None  # refused already: the rivals cannot change the verdict
        found: list[RivalEvidence] | None = None
        here = corrected_pose(estimate, primary)
        if rivals and here is not None:
            found = []
            for alt in alternatives:
                reg = self.estimator.register(color, depth, alt)
                there = corrected_pose(alt, reg)
                sep = pose_error(here, there) if there is not None else (math.inf, math.inf)
                r = RivalEvidence(reg.uncertainty(), reg.reference_overlap, float(sep[0]), float(sep[1]))
                found.append(r)
                if not all_rivals and self.rule.refused_by(r):
                    break
        return refined, (tuple(found) if found is not None else None)

    def __call__(self, color: np.ndarray, depth: np.ndarray, estimate: np.ndarray | None,
                 alternatives: list[np.ndarray] = ()) -> StopDecision:
        """The verdict on ``estimate`` for the frame; ``alternatives``: the relocaliser's other hypotheses."""
        reg, e = self.primary(color, depth, estimate)
        if not (self.rule.candidate(e) and self.rule.needs_extra):
            return StopDecision(self.rule.fires(e), e, 0.0)
        t0 = time.perf_counter()
        refined, rivals = self.extra(color, depth, estimate, reg, list(alternatives),
                                     refine=self.rule.refine is not None, rivals=self.rule.check_rivals,
                                     all_rivals=False)
        e = dataclasses.replace(e, refined=refined, rivals=rivals)
        return StopDecision(self.rule.fires(e), e, 1e3 * (time.perf_counter() - t0))
