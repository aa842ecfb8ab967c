"""Optional sensor realism for a rendered basis stream (no bpy): depth noise and holes, pose drift.

Off by default (``SensorParams.enabled``). When on, the stream's depth looks
like a structured-light sensor's and its recorded poses drift like a SLAM
system's, while the true poses are kept beside it, so the difference is known.

Depth model (Kinect-v1-like, after Nguyen, Izadi & Lovell 2012):
* axial noise sigma_z(z) = a + b (z - 0.4)^2 metres, Gaussian;
* disparity quantisation: 1/z is snapped to a uniform grid, so depth steps
  grow as z^2;
* holes: invalid beyond the sensor's range, on the far side of depth
  discontinuities (the projector's shadow), on grazing surfaces (which also
  takes the pixels right at a discontinuity), plus random dropout.

Pose model: the recorded pose is the true pose composed with an accumulated
drift, a random walk in translation and rotation whose step size grows with
the distance travelled and the angle turned between keyframes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial.transform import Rotation

from aclkit.conventions import Intrinsics, invert_pose
from aclkit.recipe import SensorParams


def noisy_depth(depth: np.ndarray, intr: Intrinsics, params: SensorParams, rng: np.random.Generator) -> np.ndarray:
    """Depth (H, W) float32 metres, 0 = invalid -> the same with sensor noise and holes."""
    z = depth.astype(np.float64)
    valid = z > 0
    out = z + rng.normal(0.0, 1.0, z.shape) * (params.noise_a_m + params.noise_b_per_m * (z - 0.4) ** 2)
    if params.quantisation > 0:
        # Disparity (proportional to 1/z) is quantised uniformly, so depth steps grow as z^2.
        inv = np.round(1.0 / np.maximum(out, 1e-6) / params.quantisation) * params.quantisation
        out = np.where(inv > 0, 1.0 / np.maximum(inv, 1e-12), 0.0)

    holes = ~valid | (z < params.min_range_m) | (z > params.max_range_m)
    # Far side of depth discontinuities: the projector's shadow.
    zz = np.where(valid, z, np.inf)
    near_min = ndimage.minimum_filter(zz, size=2 * params.edge_width_px + 1)
    holes |= valid & (z - near_min > params.edge_jump_ratio * z)
    # Grazing angles: the normal from depth gradients against the viewing ray.
    pts = intr.backproject(np.where(valid, z, 0.0).astype(np.float64))
    du = np.gradient(pts, axis=1)
    dv = np.gradient(pts, axis=0)
    normal = np.cross(du, dv)
    norm = np.linalg.norm(normal, axis=2)
    ray = intr.pixel_rays()
    cos = np.abs((normal * ray).sum(axis=2)) / np.maximum(norm * np.linalg.norm(ray, axis=2), 1e-12)
    holes |= valid & (norm > 0) & (cos < math.cos(math.radians(params.grazing_deg)))
    holes |= rng.random(z.shape) < params.dropout
    out[holes] = 0.0
    return np.clip(out, 0.0, None).astype(np.float32)


def drifted_poses(true_poses: list[np.ndarray], params: SensorParams, rng: np.random.Generator) -> list[np.ndarray]:
    """Recorded poses: the true ones with an accumulating random-walk drift.

    The drift is a world-frame offset of the camera centre plus a rotation of
    the camera about its own centre; each keyframe adds a step whose standard
    deviation is proportional to the distance moved and the angle turned since
    the previous one. The first pose is exact (SLAM fixes its origin there).
    """
    offset = np.zeros(3)
    rot = np.eye(3)
    out = [true_poses[0].copy()]
    for prev, cur in zip(true_poses[:-1], true_poses[1:]):
        rel = invert_pose(prev) @ cur
        moved = float(np.linalg.norm(rel[:3, 3]))
        turned = float(Rotation.from_matrix(rel[:3, :3]).magnitude())
        offset = offset + rng.normal(0.0, params.drift_translation_per_m * moved, 3)
        rot = Rotation.from_rotvec(rng.normal(0.0, math.radians(params.drift_rotation_deg_per_rad) * turned, 3)
                                   ).as_matrix() @ rot
        recorded = cur.copy()
        recorded[:3, :3] = rot @ cur[:3, :3]
        recorded[:3, 3] = cur[:3, 3] + offset
        out.append(recorded)
    return out
