"""Multi-scale coloured ICP: the registration behind camera uncertainty U_cu (paper, "Camera Uncertainty Component").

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

``benchmarks/results/camera_uncertainty.json`` holds the measured cost of each
configuration (one U_cu: render, clouds, ICP; median and p90) and how often
their verdicts agree, on acl-synthetic-test-00 at 640 x 480.

Beyond the paper, ``min_reference_overlap`` (``CHECKED_ICP``) distrusts a
registration when too little of the model at the estimate is seen: in scenes
whose rooms repeat, a wrong estimate can align perfectly with the observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aclkit.conventions import Intrinsics, invert_pose
from policy.camera_uncertainty.clouds import _check_frame, colored_cloud
from policy.camera_uncertainty.icp_kernels import _matched_share, _register_scale, _voxel_down
from policy.camera_uncertainty.uncertainty import ICP_FAILED, CameraUncertainty, uncertainty_from_transform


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


def pixel_stride(intr: Intrinsics, config: ICPConfig) -> int:
    """Pixel stride that brings the focal length to at most ``config.max_focal_px`` (1: every pixel)."""
    if config.max_focal_px is None:
        return 1
    return max(1, math.ceil(max(intr.fx, intr.fy) / config.max_focal_px - 1e-9))


# ------------------------------------------------------------------ ICP drivers


class _RegistrationFailed(Exception):
    """The registration cannot go on (no points, no correspondences, a non-finite step)."""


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
