"""Texture-free pose check of a posed RGB-D stream: do the frames' depths agree under the given poses?

SIFT-based SfM cannot check streams of plain walls and periodic patterns
(the scenes this toolkit makes on purpose), but depth can: back-project a
frame's depth with its given pose, project the points into another frame
with that frame's pose and compare with the depth it measured there.

For a pair (a, b) and a point of a landing inside b's image in front of b:

* *agree*: b measured the same surface, ``|z_pred - z_b| <= tol``;
* *occluded*: b sees something nearer, ``z_pred > z_b + tol`` (allowed);
* *violation*: b sees through the point, ``z_pred < z_b - tol``. With right
  poses this happens only at depth edges; with a flipped axis, swapped
  rotation or wrong scale it is common.

Per pair: ``overlap`` = agreeing / sampled points of a (how much of a's view b
re-observes: a geometric, texture-free trackability measure for RGB-D
tracking), ``agreement`` = agreeing / projected points and ``violation`` =
violations / projected points. Measured on our scenes: right poses give a
median agreement >= 0.96 and violation 0.000; a flipped camera axis or a
1.3x scale error give agreement <= 0.1 (violation up to 0.47: in a closed box
a flipped camera's points mostly land behind the walls, so agreement is the
stronger test). All pairs whose
camera centres lie within ``max_pair_distance_m`` are checked, in both
directions: the measure is not symmetric. A camera close to a cupboard sees
little of what its neighbours see (their points are occluded in it, so
agreement of neighbour -> camera is low), while its own points are re-observed
by them; a frame is therefore judged by its own points (the pairs it is
``a`` of). Directed pairs with fewer than ``min_projected`` projected points
do not overlap and are skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aclkit.conventions import Intrinsics, invert_pose, transform_points


@dataclass
class DepthPair:
    a: str
    b: str
    projected: int  # points of a landing inside b's image, in front of b, where b has valid depth
    overlap: float  # agreeing points / sampled valid points of a
    violation: float  # violations / projected points (0 when nothing projects)
    agreement: float  # agreeing / projected points


def _sample(depth: np.ndarray, intr: Intrinsics, stride: int) -> np.ndarray:
    """Camera-frame points of every ``stride``-th pixel with valid depth, (N, 3)."""
    pts = intr.backproject(depth)[::stride, ::stride].reshape(-1, 3)
    return pts[pts[:, 2] > 0]


def compare_pair(points_a_cam: np.ndarray, pose_a: np.ndarray, depth_b: np.ndarray, pose_b: np.ndarray,
                 intr: Intrinsics, tolerance_m: float, tolerance_rel: float) -> tuple[int, int, int]:
    """(projected, agree, violations) of a's camera-frame points against b's depth map."""
    if len(points_a_cam) == 0:
        return 0, 0, 0
    in_b = transform_points(invert_pose(pose_b) @ pose_a, points_a_cam)
    front = in_b[:, 2] > 1e-3
    in_b = in_b[front]
    uv = intr.project(in_b)
    u = np.floor(uv[:, 0]).astype(np.int64)
    v = np.floor(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    z_pred = in_b[inside, 2]
    z_b = depth_b[v[inside], u[inside]]
    valid = z_b > 0
    z_pred, z_b = z_pred[valid], z_b[valid]
    tol = np.maximum(tolerance_m, tolerance_rel * z_b)
    agree = np.abs(z_pred - z_b) <= tol
    violation = z_pred < z_b - tol
    return len(z_b), int(agree.sum()), int(violation.sum())


def check_stream(names: list[str], poses: dict[str, np.ndarray], depths: dict[str, np.ndarray], intr: Intrinsics,
                 stride: int = 4, tolerance_m: float = 0.03, tolerance_rel: float = 0.02,
                 max_pair_distance_m: float = 3.0, min_projected: int = 200) -> list[DepthPair]:
    """Every overlapping directed pair (a's points into b, for a != b), ordered by a then b; see the module docstring."""
    samples = {n: _sample(depths[n], intr, stride) for n in names}
    pairs = []
    for a in names:
        for b in names:
            if b == a or np.linalg.norm(poses[a][:3, 3] - poses[b][:3, 3]) > max_pair_distance_m:
                continue
            projected, agree, viol = compare_pair(samples[a], poses[a], depths[b], poses[b], intr,
                                                  tolerance_m, tolerance_rel)
            if projected < min_projected:
                continue
            pairs.append(DepthPair(a, b, projected, agree / max(len(samples[a]), 1), viol / projected, agree / projected))
    return pairs


def own_agreement(names: list[str], pairs: list[DepthPair]) -> dict[str, float | None]:
    """Each frame's best agreement over the frames its own points land in; None where they land in none."""
    best: dict[str, float | None] = {n: None for n in names}
    for pr in pairs:
        best[pr.a] = max(best[pr.a] or 0.0, pr.agreement)
    return best


def consecutive_overlap(names: list[str], poses: dict[str, np.ndarray], depths: dict[str, np.ndarray],
                        intr: Intrinsics, stride: int = 4, tolerance_m: float = 0.03,
                        tolerance_rel: float = 0.02) -> list[float]:
    """Overlap of each consecutive pair (0 where nothing projects): the tracker's view of the stream."""
    out = []
    for a, b in zip(names, names[1:]):
        pts = _sample(depths[a], intr, stride)
        _, agree, _ = compare_pair(pts, poses[a], depths[b], poses[b], intr, tolerance_m, tolerance_rel)
        out.append(agree / max(len(pts), 1))
    return out
